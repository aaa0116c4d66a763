"""Fault drills, training side: real ``vanp-train`` / ``vanp-data`` processes SIGKILLed mid-run or out of disk.

Each kill is deterministic: the child kills itself with SIGKILL at a named point (``VANP_FAULT_KILL``,
:mod:`export.faults`), so nothing depends on timing. After each kill the test checks what is on disk
(the last checkpoint loads; no directory looks complete), then ``--resume`` / a rerun must finish with
weights bit-identical (``torch.equal`` on every tensor) to an uninterrupted run with the same seed.
docs/reliability.md lists these drills and their last results.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from export.atomic import EXIT_DISK_FULL
from tests.synthetic import make_dataset
from tests.training.drill import (
    ROOT,
    assert_bit_equal,
    assert_killed,
    assert_ok,
    cli,
    finish,
    leftovers,
    start,
)
from tests.training.test_downstream import TINY as DOWNSTREAM_TINY
from training.checkpoint import load_checkpoint
from training.dataset.format import Dataset

PRETEXT_TINY = str(ROOT / "training" / "configs" / "pretext-tiny.yaml")
# Dropout on, augmentation on (pretext-tiny), 15 steps per epoch: 18 steps cross an epoch boundary.
PRETEXT_ARGS = ("model.encoder.dropout=0.1", "model.action.dropout=0.1", "run.max_steps=18", "run.save_every=4")


def _pretext(data: Path, out: Path, *extra: str) -> tuple[str, ...]:
    return ("pretext", "--config", PRETEXT_TINY, f"data.root={data}", f"run.dir={out}", *PRETEXT_ARGS, *extra)


def _position(ckpt: Path) -> dict:
    return load_checkpoint(ckpt).extra["position"]


@pytest.fixture(scope="module")
def pretext_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("drill-pretext") / "data", n_traj=6, length=40, seed=0)


def test_pretext_sigkilled_inside_a_mid_epoch_checkpoint_write_resumes_bit_exactly(pretext_data: Path, tmp_path: Path) -> None:
    ref, run = tmp_path / "ref", tmp_path / "run"
    ckpts = run / "checkpoints"
    # The reference and the victim side by side. The victim's checkpoint writes: encoder-init, last@4,
    # encoder@4, last@8: it dies in the 4th, mid-epoch (step 8 of 15), half-written (its temporary file cut
    # to half its size, then SIGKILL).
    reference = start("vanp-train", *_pretext(pretext_data, ref))
    killed = finish(start("vanp-train", *_pretext(pretext_data, run), kill_at="checkpoint.partial:4"))
    assert_killed(killed, "checkpoint.partial:4")
    assert _position(ckpts / "last.safetensors") == {"step": 4, "epoch": 0, "step_in_epoch": 4}  # intact
    torn = [p for p in ckpts.iterdir() if p.name.startswith(".last.safetensors.tmp-")]
    assert len(torn) == 1  # the torn write is a hidden temporary file, never last.safetensors
    assert_ok(finish(reference))

    # Resumed from step 4: steps 5-8 again, across the epoch boundary (step 15), to the budget (18).
    done = cli("vanp-train", *_pretext(pretext_data, run), "--resume")
    assert_ok(done)
    assert "at step 4 (epoch 0, batch 4)" in done.stderr
    assert _position(ckpts / "last.safetensors")["step"] == 18
    assert_bit_equal(ref / "checkpoints" / "last.safetensors", ckpts / "last.safetensors", "model.")
    assert_bit_equal(ref / "checkpoints" / "last.safetensors", ckpts / "last.safetensors", "optim.")
    assert_bit_equal(ref / "checkpoints" / "encoder.safetensors", ckpts / "encoder.safetensors")
    losses = lambda d: [(m["step"], m["loss"]) for m in map(json.loads, (d / "metrics.jsonl").read_text().splitlines()) if "loss" in m]  # noqa: E731
    assert losses(run) == losses(ref)  # every step once: entries logged after the last checkpoint were dropped
    assert not leftovers(ckpts)  # the dead writer's torn temporary file was removed by the next write


def test_pretext_sigkilled_after_a_step_resumes_bit_exactly(pretext_data: Path, tmp_path: Path) -> None:
    """The plain kill: SIGKILL after step 10, between checkpoints (the last at step 8)."""
    ref, run = tmp_path / "ref", tmp_path / "run"
    reference = start("vanp-train", *_pretext(pretext_data, ref, "run.max_steps=12"))
    killed = finish(start("vanp-train", *_pretext(pretext_data, run, "run.max_steps=12"), kill_at="pretext.step:10"))
    assert_killed(killed, "pretext.step:10")
    assert _position(run / "checkpoints" / "last.safetensors")["step"] == 8
    assert_ok(finish(reference))
    assert_ok(cli("vanp-train", *_pretext(pretext_data, run, "run.max_steps=12"), "--resume"))
    assert_bit_equal(ref / "checkpoints" / "last.safetensors", run / "checkpoints" / "last.safetensors", "model.")


def test_pretext_out_of_disk_at_a_checkpoint_is_one_line_and_keeps_the_last_one(pretext_data: Path, tmp_path: Path) -> None:
    """A checkpoint that does not fit: exit 74, one line, no traceback; the previous checkpoint still loads."""
    run = tmp_path / "run"
    assert_ok(cli("vanp-train", *_pretext(pretext_data, run, "run.max_steps=4")))
    last = run / "checkpoints" / "last.safetensors"
    size = last.stat().st_size
    # Resumed to step 8 with a file size limit of half a checkpoint: the logs and JSON files still fit,
    # last@8 does not (EFBIG, as ENOSPC on a full disk).
    full = cli("vanp-train", *_pretext(pretext_data, run, "run.max_steps=8"), "--resume", fsize=size // 2)
    assert full.returncode == EXIT_DISK_FULL, (full.returncode, full.stderr[-3000:])
    errors = [ln for ln in full.stderr.splitlines() if "error:" in ln]
    assert len(errors) == 1 and errors[0].startswith("vanp-train pretext: error: out of disk space"), full.stderr[-3000:]
    assert "Traceback" not in full.stderr
    assert _position(last)["step"] == 4 and not leftovers(last.parent)


@pytest.fixture(scope="module")
def downstream_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("drill-downstream") / "data", n_traj=6, length=34, seed=3)


# 36 windows / batch 8 = 4 steps per epoch, 3 epochs; a resume state after every epoch and every 3 steps
# within one: at steps 3, 4, 6, 8, 9, 12 (mid-epoch at 3, 6, 9).
def _downstream(data: Path, out: Path, name: str, arm: tuple[str, ...]) -> tuple[str, ...]:
    return ("downstream", f"data.root={data}", f"run.runs_dir={out}", *DOWNSTREAM_TINY, *arm, "optim.epochs=3",
            "run.seed=4", "run.save_every=3", f"run.name={name}")


def _state(run: Path) -> dict:
    return load_checkpoint(run / "checkpoints" / "last.safetensors").extra


ARMS = {
    # pixels through the encoder (the DataLoader path; a resumed epoch draws the same order and skips batches)
    "finetune-pixels": ("model.init=random", "model.mode=finetune", "model.encoder.dropout=0.2"),
    # frozen p_φ: embeddings computed once, batches without pixels (the light path)
    "frozen-cached": ("model.init=random", "model.mode=frozen", "model.encoder.dropout=0.2"),
}


@pytest.mark.parametrize(("arm", "kill_at"), [
    # SIGKILL after step 7 (epoch 1, batch 3)
    ("finetune-pixels", "downstream.step:7"),
    # SIGKILL inside the 4th state write (epoch 1's end, step 8): complete temporary file, not yet renamed
    ("frozen-cached", "checkpoint.before-rename:4"),
])  # fmt: skip
def test_downstream_sigkilled_mid_epoch_resumes_bit_exactly(downstream_data: Path, tmp_path: Path, arm: str,
                                                            kill_at: str) -> None:
    args = ARMS[arm]
    reference = start("vanp-train", *_downstream(downstream_data, tmp_path, "ref", args))
    killed = finish(start("vanp-train", *_downstream(downstream_data, tmp_path, "run", args), kill_at=kill_at))
    assert_killed(killed, kill_at)
    st = _state(tmp_path / "run")  # either way the state on disk is step 6's (epoch 1, batch 2), and it loads
    assert (st["step"], st["next_epoch"], st["step_in_epoch"]) == (6, 1, 2)
    assert not (tmp_path / "run" / "checkpoints" / "policy.safetensors").exists()
    assert_ok(finish(reference))
    done = cli("vanp-train", *_downstream(downstream_data, tmp_path, "run", args), "--resume")
    assert_ok(done)
    assert "at epoch 1, batch 2 (step 6)" in done.stderr
    n = assert_bit_equal(tmp_path / "ref" / "checkpoints" / "policy.safetensors",
                         tmp_path / "run" / "checkpoints" / "policy.safetensors")
    assert n > 10
    ma, mb = (json.loads((tmp_path / r / "metrics.json").read_text()) for r in ("ref", "run"))
    assert ma["history"] == mb["history"] and ma["steps"] == mb["steps"] == 12
    assert not leftovers(tmp_path / "run" / "checkpoints")


@pytest.mark.slow
def test_default_model_sigkilled_in_pretext_and_downstream_resumes_bit_exactly(tmp_path: Path) -> None:
    """``vanp-train default-model --quick --no-export`` (pretext and downstream: 2 epochs of 3 steps, a
    checkpoint every 2 steps), SIGKILLed mid-epoch in each training stage and ``--resume``d: the same encoder
    and policy, bit for bit."""
    ref, run = tmp_path / "ref" / "default", tmp_path / "run" / "default"
    assert_ok(cli("vanp-train", "default-model", "--out", str(ref), "--quick", "--no-export"))
    ref_work, work = ref.parent / "default.work", run.parent / "default.work"
    # The world stage is not a training loop: reuse its output (and its stamp) instead of rendering it again.
    shutil.copytree(ref_work / "data", work / "data")
    (work / "stamps").mkdir(parents=True)
    shutil.copy(ref_work / "stamps" / "world.json", work / "stamps" / "world.json")
    argv = ("default-model", "--out", str(run), "--quick", "--no-export")

    killed = cli("vanp-train", *argv, kill_at="pretext.step:5")  # epoch 1, batch 2; the last checkpoint: step 4
    assert_killed(killed, "pretext.step:5")
    assert "world: up to date" in killed.stderr
    assert _position(work / "runs" / "pretext" / "checkpoints" / "last.safetensors") == {
        "step": 4, "epoch": 1, "step_in_epoch": 1}
    killed = cli("vanp-train", *argv, "--resume", kill_at="downstream.step:5")  # the same place in downstream
    assert_killed(killed, "downstream.step:5")
    assert "pretext: resuming" in killed.stderr
    st = _state(work / "runs" / "policy")
    assert (st["step"], st["next_epoch"], st["step_in_epoch"]) == (4, 1, 1)
    done = cli("vanp-train", *argv, "--resume")
    assert_ok(done)
    assert "policy: resuming" in done.stderr and "pretext: up to date" in done.stderr
    rel = Path("runs") / "policy" / "checkpoints" / "policy.safetensors"
    assert_bit_equal(ref_work / rel, work / rel)
    rel = Path("runs") / "pretext" / "checkpoints" / "encoder.safetensors"
    assert_bit_equal(ref_work / rel, work / rel)
    assert not run.exists()  # --no-export: no artifact directory, complete or not


# --------------------------------------------------------------------------------------------
# Checkpoint writes killed at arbitrary moments
# --------------------------------------------------------------------------------------------

WRITER = textwrap.dedent("""
    import sys, torch
    from training.checkpoint import Checkpoint, save_checkpoint
    path, i = sys.argv[1], int(sys.argv[2])
    w = torch.arange(2_000_000, dtype=torch.float32)  # 8 MB: a write takes long enough to be interrupted
    while True:
        i += 1
        save_checkpoint(path, Checkpoint(kind="drill", state={"w": w + i, "i": torch.tensor(i)}, extra={"i": i}))
        print(i, flush=True)
""")


def test_checkpoint_killed_at_arbitrary_moments_is_always_readable(tmp_path: Path) -> None:
    """A process rewriting one checkpoint in a loop is SIGKILLed 4 times wherever it happens to be; each time
    the file on disk loads (safetensors, no pickle), is whole (its tensors agree with its metadata) and is the
    newest save the process reported. The kill moment varies; the property checked holds for every moment."""
    import signal

    import torch

    path = tmp_path / "last.safetensors"
    last = 0
    for _round in range(4):
        proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path), str(last)], stdout=subprocess.PIPE,
                                text=True, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"})
        try:
            reported = [int(proc.stdout.readline()) for _ in range(3)]  # 3 saves done, the 4th under way
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=60)
            proc.stdout.close()
        assert proc.returncode == -signal.SIGKILL
        ck = load_checkpoint(path, kind="drill")
        i = int(ck.extra["i"])
        assert i >= reported[-1] and int(ck.state["i"]) == i
        assert torch.equal(ck.state["w"], torch.arange(2_000_000, dtype=torch.float32) + i)
        last = i
    assert len(leftovers(tmp_path)) <= 1  # at most the last victim's torn temporary file, never more


# --------------------------------------------------------------------------------------------
# vanp-data synth: killed, or out of disk
# --------------------------------------------------------------------------------------------

SYNTH = ("synth", "--worlds", "2", "--ticks", "26", "--workers", "1", "--no-progress")


def test_synth_sigkilled_leaves_nothing_that_looks_like_a_dataset_and_a_rerun_works(tmp_path: Path) -> None:
    out = tmp_path / "world"
    for point in ("synth.trajectory:1", "synth.before-publish:1"):  # mid-dataset; complete but not renamed
        killed = cli("vanp-data", *SYNTH, "--out", str(out), kill_at=point)
        assert_killed(killed, point)
        assert not out.exists()
        assert len(leftovers(tmp_path)) == 1  # the victim's hidden staging directory
    done = cli("vanp-data", *SYNTH, "--out", str(out))
    assert_ok(done)
    assert len(Dataset.open(out).ids) == 2
    assert not leftovers(tmp_path)  # the dead writers' staging directories are gone


def test_synth_out_of_disk_is_one_line_and_leaves_nothing(tmp_path: Path) -> None:
    out = tmp_path / "world"
    # RLIMIT_FSIZE 4 KiB with SIGXFSZ ignored: the first frame or array written fails with EFBIG, as ENOSPC would.
    proc = cli("vanp-data", *SYNTH, "--out", str(out), fsize=4096)
    assert proc.returncode == EXIT_DISK_FULL, (proc.returncode, proc.stderr[-2000:])
    err = [ln for ln in proc.stderr.splitlines() if "error:" in ln]
    assert len(err) == 1 and err[0].startswith("vanp-data synth: error: out of disk space"), proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    assert not out.exists() and not leftovers(tmp_path)
