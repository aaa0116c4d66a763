"""Pretext training speed on CPU: step time per sample per backbone, and how long steps wait on the loader.

Variants (batch 16, τP 6, τF 20, 98x126 frames from ``tests/synthetic.make_dataset``), run interleaved:

- ``small`` / ``resnet18`` / ``resnet50``: one full optimizer step (loader + augmentation + forward +
  gathered VANP loss + backward + clip + AdamW), augmentation on. ``small`` uses the sizes of
  ``training/configs/pretext-cpu.yaml``; the ResNets the paper's (d 512, 4+4 layers, projector 1024).
- ``small-aug-off``: the small model with augmentation off.

Reported per variant: seconds per step and per sample (medians over rounds), the fraction of step time
spent waiting for the DataLoader's next batch (target < 5 % with augmentation off), and the fraction
spent in the on-device augmentation (which runs in the step, not in the loader).

``python -m bench.bench_pretext [--quick]``
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from bench.common import interleave, matmul_gflops, median, table

BATCH = 16
SMALL = [
    "model.encoder.backbone=small",
    "model.encoder.small_width=16",
    "model.encoder.embed_dim=128",
    "model.encoder.n_layers=2",
    "model.encoder.ff_dim=256",
    "model.action.width=64",
    "model.action.n_layers=2",
    "model.action.ff_dim=128",
    "model.projector=[256,256,256]",
]


def _variant(root: Path, out: Path, overrides: list[str]) -> tuple[Callable[[], None], dict[str, list[float]]]:
    """A callable doing one training step, and the lists where it records its data/augment/total time."""
    from training.config import load_config
    from training.pretext.config import PretextConfig
    from training.pretext.loop import build_run, make_epoch_loader, train_step

    cfg = load_config(
        PretextConfig,
        None,
        [
            f"data.root={root}",
            f"run.dir={out}",
            "run.device=cpu",
            "data.val_split=null",
            f"optim.batch_size={BATCH}",
            "optim.epochs=1000",
            *overrides,
        ],
    )
    run = build_run(cfg)
    times: dict[str, list[float]] = {"data": [], "augment": [], "total": []}
    aug = run.augmenter

    class TimedAugmenter:  # the step's augmentation, timed
        def __call__(self, *a: Any, **kw: Any) -> Any:
            t = time.perf_counter()
            y = aug(*a, **kw)
            times["augment"].append(time.perf_counter() - t)
            return y

    run.augmenter = TimedAugmenter()  # type: ignore[assignment]
    state = {"epoch": 0, "it": iter(make_epoch_loader(run, 0)), "step": 0}

    def step() -> None:
        t0 = time.perf_counter()
        try:
            batch = next(state["it"])
        except StopIteration:
            state["epoch"] += 1
            state["it"] = iter(make_epoch_loader(run, state["epoch"]))
            batch = next(state["it"])
        t1 = time.perf_counter()
        train_step(run, batch, state["step"])
        state["step"] += 1
        times["data"].append(t1 - t0)
        times["total"].append(time.perf_counter() - t0)

    return step, times


def run(quick: bool) -> dict[str, Any]:
    """Interleave the variants; return per-variant medians and fractions."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from tests.synthetic import make_dataset

    logging.getLogger("training").setLevel(logging.WARNING)
    # One thread: the development machines' 2 cores are shared, and 2 threads there run slower, not faster.
    torch.set_num_threads(1)
    rounds = 3 if quick else 10
    with tempfile.TemporaryDirectory() as tmp:
        root = make_dataset(Path(tmp) / "ds", n_traj=6, length=60, seed=0)
        specs = {
            "small": SMALL,
            "small-aug-off": [*SMALL, "augment.enabled=false"],
            "resnet18": ["model.encoder.backbone=resnet18"],
            "resnet50": ["model.encoder.backbone=resnet50"],
        }
        fns, recs = {}, {}
        for name, ov in specs.items():
            fns[name], recs[name] = _variant(root, Path(tmp) / name, ov)
        gflops_before = matmul_gflops()
        raw = interleave(fns, rounds=rounds, warmup=1)
        gflops_after = matmul_gflops()
    rows = []
    for name, rec in recs.items():
        n_warm = len(rec["total"]) - rounds  # drop warm-up steps
        tot, data = rec["total"][n_warm:], rec["data"][n_warm:]
        aug = rec["augment"][n_warm:] if rec["augment"] else [0.0] * len(tot)
        rows.append(
            {
                "variant": name,
                "step_s": median(raw[name]),
                "ms_per_sample": 1000 * median(raw[name]) / BATCH,
                "loader_wait_pct": 100 * sum(data) / sum(tot),
                "augment_pct": 100 * sum(aug) / sum(tot),
            }
        )
    cols = ["variant", "step_s", "ms_per_sample", "loader_wait_pct", "augment_pct"]
    print(table(rows, cols))
    print(
        f"batch {BATCH}, {rounds} rounds, torch threads {torch.get_num_threads()}, "
        f"matmul {gflops_before:.1f} -> {gflops_after:.1f} GFLOP/s, median matmul round {median(raw['matmul']):.3f} s"
    )
    return {
        "batch": BATCH,
        "rounds": rounds,
        "threads": torch.get_num_threads(),
        "matmul_gflops": [gflops_before, gflops_after],
        "rows": rows,
        "raw": raw,
    }


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    result = run(ap.parse_args().quick)
    from bench.common import save_result

    print(json.dumps({"saved": str(save_result("pretext", result))}))
