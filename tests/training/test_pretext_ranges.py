"""The pretext's auxiliary range term: rays on the static map, targets that follow crops and flips, learning."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from export.contract import ActionSpec
from training import cli
from training.dataset.format import Dataset
from training.dataset.windows import FrameCache
from training.errors import DatasetError
from training.pretext.augment import Augmenter
from training.pretext.config import AugmentConfig
from training.pretext.loop import load_encoder
from training.pretext.ranges import DENSE_COLUMNS, MAX_RANGE, TARGET_COLUMNS, frame_ranges, range_targets
from training.world.rays import column_bearings, frame_half_tan, ray_cast
from training.world.scene import StaticMap

TINY = Path(__file__).resolve().parents[2] / "training" / "configs" / "pretext-tiny.yaml"


def test_ray_cast_hits_what_is_there_and_batches() -> None:
    m = StaticMap(np.array([[2.0, 0.0, 0.5, 1.0]]), np.zeros((0, 6)), arena_half=12.0)
    one = ray_cast(m.sdf, np.zeros(2), np.array([0.0, math.pi / 2, math.pi]), 20.0)
    # the cylinder's near face at 1.5 m ahead, the walls 12 m to the left and behind (within the hit tolerance)
    np.testing.assert_allclose(one, [1.5, 12.0, 12.0], atol=0.021)
    assert ray_cast(m.sdf, np.zeros(2), np.array([math.pi / 2]), 5.0)[0] == 5.0  # capped
    origins = np.array([[0.0, 0.0], [-3.0, 4.0]])
    bearings = np.array([[0.0, math.pi / 2, math.pi], [0.3, -0.4, 2.0]])
    batched = ray_cast(m.sdf, origins, bearings, 20.0)
    for i in range(2):
        np.testing.assert_allclose(batched[i], ray_cast(m.sdf, origins[i], bearings[i], 20.0))


def test_column_bearings_span_the_cropped_frames_field_of_view() -> None:
    h = frame_half_tan(98, 126)
    # the native 160 x 120 image at 90 degrees, centre-cropped to 126:98 keeps 154 of its 160 columns
    assert h == pytest.approx(154 / 160)
    np.testing.assert_allclose(column_bearings(np.array([-1.0, 0.0, 1.0]), h), [math.atan(h), 0.0, -math.atan(h)])


def test_range_targets_read_the_columns_a_crop_and_flip_show() -> None:
    ramp = torch.linspace(0.0, 1.0, DENSE_COLUMNS).expand(2, 3, -1)  # value = (u + 1) / 2 at position u
    u = (torch.arange(TARGET_COLUMNS) + 0.5) / TARGET_COLUMNS * 2 - 1
    torch.testing.assert_close(range_targets(ramp), ((u + 1) / 2).expand(2, 3, -1))
    scale, centre = torch.full((2, 3), 0.5), torch.full((2, 3), 0.5)
    flip = torch.tensor([False, True])
    out = range_targets(ramp, scale, centre, flip)
    torch.testing.assert_close(out[0], ((0.5 + 0.5 * u + 1) / 2).expand(3, -1))  # the right half, in order
    torch.testing.assert_close(out[1], ((0.5 - 0.5 * u + 1) / 2).expand(3, -1))  # the same half, mirrored


def test_range_targets_describe_the_pixels_the_augmenter_shows() -> None:
    """Paint every image column with its own range; after crop + flip each target equals its column's paint."""
    b, t, h, w = 16, 3, 98, 126
    rng = np.random.default_rng(0)
    pos = np.linspace(-1, 1, DENSE_COLUMNS)
    # smooth profiles (two low harmonics), so a column slice's mean equals its centre's value
    a, p = rng.uniform(0.1, 0.3, (b, 2)), rng.uniform(0, 2 * np.pi, (b, 2))
    dense = 0.5 + a[:, :1] * np.sin(np.pi * pos + p[:, :1]) + a[:, 1:] * np.sin(0.5 * np.pi * pos + p[:, 1:])
    dense = np.repeat(dense[:, None], t, axis=1).astype(np.float32)  # (B, τP, C)
    cols = (np.arange(w) + 0.5) / w * 2 - 1  # pixel-centre positions in [-1, 1]
    paint = np.stack([np.interp(cols, pos, d) for d in dense[:, 0]])  # (B, W)
    img = np.repeat(np.round(255 * paint)[:, None, None, :, None], h, axis=2).repeat(3, axis=4)
    frames = torch.from_numpy(np.repeat(img, t, axis=1).astype(np.uint8))  # (B, τP, H, W, 3)
    batch = {"frames": frames, "goal_image": frames[:, 0].clone(), "actions": torch.zeros(b, 8, 2),
             "goal": torch.ones(b, 2), "ranges": torch.from_numpy(dense)}
    geo = AugmentConfig(jitter_p=0, grayscale_p=0, blur_p=0, solarize_p=0, flip_p=0.5, crop_scale=(0.3, 0.6))
    x = Augmenter(geo, ActionSpec(), torch.device("cpu"))(batch, seed=4)
    shown = x["frames"][:, :, 0].mean(dim=2)  # (B, τP, W): the paint each output column now shows
    edges = np.linspace(0, w, TARGET_COLUMNS + 1).round().astype(int)  # the 16 target columns' pixel slices
    per_col = torch.stack([shown[..., lo:hi].mean(-1) for lo, hi in zip(edges[:-1], edges[1:], strict=True)], -1)
    torch.testing.assert_close(x["ranges"], per_col, atol=0.01, rtol=0)
    # and a target made without the sample's own crop and flip does not describe them
    assert (range_targets(batch["ranges"]) - per_col).abs().max() > 0.1


def test_frame_ranges_are_the_rebuilt_worlds_depths(world_dataset: Path) -> None:
    from training.world.env import World

    ds = Dataset.open(world_dataset)
    cache = FrameCache(ds)
    ids = ds.split_ids("train")
    r = frame_ranges(ds, cache.offsets, cache.frames.shape[0], ids, 98, 126)
    assert r.shape == (cache.frames.shape[0], DENSE_COLUMNS) and r.min() >= 0 and r.max() <= 1
    tid = ids[0]
    world = World()
    world.reset(int(ds.record(tid).meta["world_seed"]))
    gt = ds.trajectory(tid).gt
    o = cache.offsets[tid]
    for k in (0, 17, 41):  # the centre column looks straight ahead
        ahead = ray_cast(world.layout.static.sdf, gt[k, :2], np.array([gt[k, 2]]), MAX_RANGE)[0]
        assert r[o + k, DENSE_COLUMNS // 2] * MAX_RANGE == pytest.approx(ahead, abs=1e-5)
    assert (r[o : o + len(gt)] < 1).mean() > 0.2  # something within 5 m in a good share of columns

    # Another world's layout under the same poses puts some of them inside an obstacle: refused, named.
    rec = ds.record(tid)
    refused = 0
    for other in range(900, 905):
        rec.meta = {**rec.meta, "world_seed": other}
        try:
            frame_ranges(ds, cache.offsets, cache.frames.shape[0], [tid], 98, 126)
        except DatasetError as exc:
            assert "inside an obstacle" in str(exc) and tid in str(exc)
            refused += 1
    assert refused >= 3, refused


def test_pretext_range_term_trains_is_logged_and_stays_out_of_the_encoder(world_dataset: Path, tmp_path: Path) -> None:
    """The range term trains on the world's own targets: its validation error falls from the untrained head's, and
    the run logs it with its R² against each column's mean over the same validation frames. (At this size the R²
    ends near 0: the tiny encoder learns the mean profile, not the held-out world's ranges; docs/drive.md.)"""
    argv = [f"data.root={world_dataset}", f"run.dir={tmp_path / 'run'}", "data.n_past=2", "data.n_future=20",
            "model.encoder.pool=grid", "loss.range_weight=25", "optim.epochs=4", "optim.batch_size=16",
            "run.max_steps=60"]
    out = tmp_path / "run"
    assert cli.train(["pretext", "--config", str(TINY), *argv]) == 0  # as a user runs it
    lines = [json.loads(s) for s in (out / "metrics.jsonl").read_text().splitlines()]
    val = [m["val/range/mse"] for m in lines if "val/range/mse" in m]
    r2 = [m["val/range/r2"] for m in lines if "val/range/r2" in m]
    train = [m["range/mse"] for m in lines if "range/mse" in m]
    assert len(val) == len(r2) >= 2 and train
    assert val[-1] < 0.2 * val[0], val  # the untrained head is far off; the trained one is not
    assert r2[0] < -5 and -1 < r2[-1] < 1, r2  # R² = 1 - MSE / spread: the same ordering, on a common scale
    np.testing.assert_allclose((1 - np.asarray(r2)) * val[-1] / (1 - r2[-1]), val, rtol=1e-6)  # one spread
    # The exported encoder is the policy's frame encoder + history only: the range head stays behind.
    state, _, _ = load_encoder(out)
    assert state and not any(k.startswith("range_head") for k in state)
