"""`vanp-eval explain` on the built-in world: segmentation labels line up with the frames it explains,
and the picture and the measured-attention table are written for every encoder column."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from training.cli import evaluate as eval_cli
from training.dataset.format import Dataset
from training.dataset.windows import FrameCache, WindowConfig, WindowIndex
from training.downstream.loop import dataset_contract
from training.evaluation.explain import load_windows
from training.evaluation.protocol import resplit
from training.models import EncoderConfig, PolicyConfig, PolicyModel
from training.policy_checkpoint import policy_contract, save_policy
from training.world.scene import SEGMENT_LABELS

SKY, FLOOR = SEGMENT_LABELS.index("sky"), SEGMENT_LABELS.index("floor")


@pytest.fixture(scope="module")
def seg_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two rendered worlds of 34 ticks with per-pixel segmentation, all in the test split."""
    from training.world.synth import synthesize

    out = tmp_path_factory.mktemp("seg") / "data"
    synthesize(out, 2, 34, 7, workers=1, save_segmentation=True, progress=False)
    resplit(out, 0, test=True)
    return out


def _interior(labels: np.ndarray, value: int) -> np.ndarray:
    m = labels == value
    core = m.copy()
    core[:, 1:-1, 1:-1] &= m[:, :-2, 1:-1] & m[:, 2:, 1:-1] & m[:, 1:-1, :-2] & m[:, 1:-1, 2:]
    core[:, 0], core[:, -1], core[:, :, 0], core[:, :, -1] = False, False, False, False
    return core


def test_window_labels_line_up_with_the_window_frames(seg_world: Path) -> None:
    ds = Dataset.open(seg_world)
    contract = dataset_contract(ds)
    index = WindowIndex(ds, "test", WindowConfig(n_past=2, n_future=20, curate=False), contract.actions, cache=FrameCache(ds))
    win = load_windows(ds, index, np.arange(len(index)))
    assert win.labels is not None and win.labels.shape == win.frames[:, -1].shape[:3]
    assert win.label_names == SEGMENT_LABELS and win.vision_needed is not None and win.vision_needed.dtype == bool
    px = win.frames[:, -1].astype(int)  # the newest frame, which the labels must describe
    sky, floor = px[_interior(win.labels, SKY)], px[_interior(win.labels, FLOOR)]
    assert len(sky) > 1000 and len(floor) > 1000
    assert np.mean(sky[:, 2] - sky[:, 0] > 30) > 0.97  # the blue skybox
    assert np.mean(floor[:, 2] - floor[:, 0] > 30) < 0.05  # the grey floor is never sky-blue
    assert len(np.unique(win.centers)) == len(win.centers)  # one window per t, each with its own labels


def _policy(path: Path, data: Path, seed: int) -> Path:
    contract0 = dataset_contract(Dataset.open(data))
    enc = EncoderConfig(backbone="small", small_width=4, embed_dim=16, n_layers=1, n_heads=2, ff_dim=16, dropout=0.0)
    cfg = PolicyConfig(encoder=enc, n_frames=2, horizon=20, goal_dim=8, head_hidden=8, init_seed=seed)
    torch.manual_seed(seed)
    model = PolicyModel(cfg, contract0.input)
    return save_policy(path, model, policy_contract(cfg, contract0), config={"downstream": {"data": {"curate": False}}})


def test_explain_cli_writes_picture_and_attention_for_each_encoder(seg_world: Path, tmp_path: Path, capsys) -> None:
    r, v = _policy(tmp_path / "r.safetensors", seg_world, 0), _policy(tmp_path / "v.safetensors", seg_world, 1)
    out = tmp_path / "explain"
    rc = eval_cli(["explain", "--checkpoint", f"random={r}", "--checkpoint", f"vanp={v}", "--data", str(seg_world),
                   "--out", str(out), "--windows", "12", "--rows", "2", "--n-boot", "200"])  # fmt: skip
    assert rc == 0
    rep = json.loads((out / "attention.json").read_text())
    att = rep["attention"]
    assert att["classes"] == list(SEGMENT_LABELS) and set(att["encoders"]) == {"random", "vanp"}
    assert rep["not_available"] == {"imagenet": "n/a: no weights"}
    shares = att["encoders"]["vanp"]["omega"]["all"]
    assert sum(shares[c]["pixels"]["mean"] for c in SEGMENT_LABELS) == pytest.approx(1.0)
    assert set(att["windows"]) >= {"all"} and att["windows"]["all"] == rep["windows_explained"]
    # the derived row is the share of the three classes together, per window (so its mean is the sum of theirs)
    both = shares["pedestrians + obstacles"]["attention"]
    parts = [shares[c]["attention"]["mean"] for c in ("pedestrian", "obstacle", "unmapped")]
    assert both["mean"] == pytest.approx(sum(parts)) and both["lower"] <= both["mean"] <= both["upper"]
    md = (out / "attention.md").read_text()
    assert "n/a: no weights" in md and "| pedestrian |" in md and "| pedestrians + obstacles |" in md
    assert (out / "explain.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "attention" in capsys.readouterr().out


def test_explain_cli_bad_checkpoint_flag_exits_2(tmp_path: Path, capsys) -> None:
    rc = eval_cli(["explain", "--checkpoint", "no-equals-sign", "--data", str(tmp_path), "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "--checkpoint" in err and len(err.splitlines()) == 1
