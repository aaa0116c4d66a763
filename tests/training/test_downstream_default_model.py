"""``vanp-train default-model --quick``: the real command (world -> pretext -> downstream), cached and idempotent.

The export stage is the export room's ``export_artifact`` (tested there, ~1-2 min on 2 loaded cores), so this
test stops after the policy checkpoint with ``--no-export``; ``make serve`` runs the full command.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from training.cli import train as train_cli
from training.policy_checkpoint import load_policy


@pytest.mark.slow
def test_default_model_quick_builds_a_policy_and_is_cached(tmp_path: Path, capsys) -> None:
    out = tmp_path / "artifacts" / "default"
    assert train_cli(["default-model", "--out", str(out), "--quick", "--no-export"]) == 0
    printed = capsys.readouterr().out
    work = tmp_path / "artifacts" / "default.work"
    policy = work / "runs" / "policy" / "checkpoints" / "policy.safetensors"
    assert str(policy) in printed and "--no-export" in printed
    assert (work / "runs" / "pretext" / "checkpoints" / "encoder.safetensors").is_file()
    model, contract, ckpt = load_policy(policy)
    assert contract.input.n_frames == 6 and contract.actions.horizon == 20 and model.use_images
    # The default model is trained on, and tells robots to send, the planner local goal (docs/api.md).
    assert contract.goal.definition == "planner" and contract.goal.lookahead_m == 5.0
    # ... and the robot's odometry velocity as a third input (contract version 3; docs/api.md).
    assert model.cfg.velocity_input and contract.io.velocity_name == "velocity" and contract.version == 3
    assert ckpt.config["downstream"]["model"]["init"].startswith("vanp:")
    assert ckpt.config["downstream"]["model"]["mode"] == "frozen"
    stamps = {p.stem: json.loads(p.read_text()) for p in (work / "stamps").glob("*.json")}
    assert set(stamps) == {"world", "pretext", "downstream"}
    assert not out.exists()  # nothing exported, nothing half-written
    # Second call: every stage is up to date, nothing is rebuilt.
    mtimes = {p: p.stat().st_mtime_ns for p in (policy, work / "data" / "manifest.json")}
    t0 = time.perf_counter()
    assert train_cli(["default-model", "--out", str(out), "--quick", "--no-export"]) == 0
    assert time.perf_counter() - t0 < 15
    assert all(p.stat().st_mtime_ns == m for p, m in mtimes.items())


class _KilledError(Exception):
    """Stands for SIGKILL right after a checkpoint was written."""


@pytest.mark.slow
def test_default_model_resume_continues_an_interrupted_downstream_exactly(tmp_path: Path, monkeypatch) -> None:
    import torch
    from safetensors.torch import load_file

    import training.downstream.loop as loop

    whole = tmp_path / "a" / "default"
    assert train_cli(["default-model", "--out", str(whole), "--quick", "--no-export"]) == 0
    real, calls = loop._save_state, {"n": 0}

    def save_then_die(*a, **kw):  # noqa: ANN002, ANN003
        real(*a, **kw)
        calls["n"] += 1
        if calls["n"] == 1:  # the downstream stage dies after its first epoch
            raise _KilledError

    out = tmp_path / "b" / "default"
    monkeypatch.setattr(loop, "_save_state", save_then_die)
    with pytest.raises(_KilledError):
        train_cli(["default-model", "--out", str(out), "--quick", "--no-export"])
    monkeypatch.setattr(loop, "_save_state", real)
    assert train_cli(["default-model", "--out", str(out), "--quick", "--no-export", "--resume"]) == 0
    rel = Path("runs") / "policy" / "checkpoints" / "policy.safetensors"
    a = load_file(str(whole.parent / "default.work" / rel))
    b = load_file(str(out.parent / "default.work" / rel))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_default_model_recipe_digests_cover_the_dagger_rounds(tmp_path: Path) -> None:
    """The DAgger rounds are part of the recipe: their stage digests are in ``build.json`` (so the committed
    artifact's test sees a changed round), and the recorded command names only flags off the plan's defaults."""
    from training.default_model import FULL, recipe, write_build_record

    out = tmp_path / "default"
    plain = recipe(out, dagger_rounds=0).digests()
    assert set(plain) == {"world", "pretext", "downstream"}
    two = recipe(out, dagger_rounds=2).digests()
    assert set(two) == {*plain, "dagger1-data", "dagger1-downstream", "dagger2-data", "dagger2-downstream"}
    assert {k: two[k] for k in plain} == plain  # rounds come after behaviour cloning and do not touch it
    other_beta = recipe(out, dagger_rounds=2, dagger_beta=0.25).digests()
    assert other_beta["dagger1-data"] != two["dagger1-data"] and other_beta["downstream"] == two["downstream"]
    more_worlds = recipe(out, dagger_rounds=1, dagger_worlds=FULL.dagger_worlds + 1).digests()
    assert more_worlds["dagger1-data"] != two["dagger1-data"]
    rec = recipe(out, dagger_rounds=2)
    assert [r.beta for r in rec.dagger] == [FULL.dagger_beta, FULL.dagger_beta**2]
    assert len({r.seed for r in rec.dagger}) == 2  # every round drives new worlds

    def command(**kw: object) -> str:
        r = recipe(out, **kw)
        out.mkdir(exist_ok=True)
        build = json.loads(write_build_record(r, [{"round": d.round, "beta": d.beta, "worlds": d.worlds}
                                                  for d in r.dagger]).read_text())
        assert build["digests"] == r.digests() and build["dagger_rounds"] == len(r.dagger)
        return build["command"]

    assert command() == f"vanp-train default-model --out {out}"  # the plan's rounds: the plain command
    assert command(dagger_rounds=FULL.dagger_rounds + 1).endswith(f"--dagger-rounds {FULL.dagger_rounds + 1}")
    assert command(dagger_rounds=1, dagger_worlds=7).endswith("--dagger-worlds 7")


def test_build_record_keeps_the_revision_that_built_the_artifact(tmp_path: Path, monkeypatch) -> None:
    """A call that finds every stage up to date rewrites nothing: ``build.json`` keeps the git revision of the code
    that built the artifact. A changed recipe is a new record, with the new revision."""
    import training.checkpoint
    from training.default_model import recipe, write_build_record

    out = tmp_path / "default"
    out.mkdir()
    monkeypatch.setattr(training.checkpoint, "git_revision", lambda: "aaaa")
    path = write_build_record(recipe(out), [])
    first = path.read_bytes()
    monkeypatch.setattr(training.checkpoint, "git_revision", lambda: "bbbb")
    assert write_build_record(recipe(out), []).read_bytes() == first  # nothing rebuilt: the old revision stays
    changed = json.loads(write_build_record(recipe(out, downstream_set=["optim.epochs=3"]), []).read_text())
    assert changed["git"] == "bbbb" and changed["command"].endswith("--downstream-set optim.epochs=3")


def test_default_model_config_overrides_reach_their_stages_digests_and_command(tmp_path: Path, capsys) -> None:
    """``--pretext-set`` / ``--downstream-set`` (recipe experiments) land in the stage configs after the plan's
    overrides, rebuild what they touch (and only that), and are written into ``build.json``'s command."""
    from training.default_model import FULL, recipe, write_build_record

    out = tmp_path / "default"
    plain = recipe(out)
    over = recipe(out, pretext_set=["model.encoder.small_width=16"], downstream_set=["model.mode=finetune"])
    assert plain.pre_cfg.model.encoder.small_width == 8 and over.pre_cfg.model.encoder.small_width == 16
    assert plain.ds_cfg.model.mode == "frozen" and over.ds_cfg.model.mode == "finetune"
    assert all(r.ds_cfg.model.mode == "finetune" for r in over.dagger)  # every DAgger round retrains the same way
    a, b = plain.digests(), over.digests()
    assert a["world"] == b["world"] and all(a[k] != b[k] for k in a if k != "world")
    only_ds = recipe(out, downstream_set=["optim.epochs=3"]).digests()
    assert only_ds["pretext"] == a["pretext"] and only_ds["downstream"] != a["downstream"]
    assert plain.plan is FULL  # no override: the committed default's plan, untouched
    out.mkdir()
    build = json.loads(write_build_record(over, []).read_text())
    assert build["command"].endswith("--pretext-set model.encoder.small_width=16 --downstream-set model.mode=finetune")
    assert build["plan"]["downstream_overrides"][-1] == "model.mode=finetune"
    assert train_cli(["default-model", "--out", str(tmp_path / "x"), "--quick", "--no-export",
                      "--downstream-set", "model.no_such_key=1"]) == 2
    assert "no_such_key" in capsys.readouterr().err


def test_default_model_refuses_bad_dagger_settings(tmp_path: Path) -> None:
    from training.default_model import recipe
    from training.errors import UserError

    for kw in ({"dagger_rounds": -1}, {"dagger_beta": 1.5}, {"dagger_worlds": 0}):
        with pytest.raises(UserError, match="--dagger"):
            recipe(tmp_path / "default", **kw)


def test_default_model_worlds_flag_rebuilds_from_the_world_and_is_recorded(tmp_path: Path, capsys) -> None:
    """``--worlds N``: more (or fewer) behaviour-cloning worlds; every stage's digest changes, the command says so,
    and a count too small for the train / val / test split exits 2 naming the flag."""
    from training.default_model import FULL, recipe, write_build_record

    out = tmp_path / "default"
    plain, more = recipe(out).digests(), recipe(out, worlds=FULL.worlds * 3)
    assert more.plan.worlds == FULL.worlds * 3 and more.plan.dagger_worlds == FULL.dagger_worlds
    assert all(plain[k] != v for k, v in more.digests().items())  # the world changed: everything after it too
    assert recipe(out, worlds=FULL.worlds).digests() == plain  # the plan's own count is the plain recipe
    out.mkdir()
    build = json.loads(write_build_record(more, []).read_text())
    assert build["command"] == f"vanp-train default-model --out {out} --worlds {FULL.worlds * 3}"
    assert build["plan"]["worlds"] == FULL.worlds * 3
    assert train_cli(["default-model", "--out", str(tmp_path / "x"), "--quick", "--no-export", "--worlds", "2"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--worlds" in err and len(err.splitlines()) == 1, err
    # As a user runs it: the quick build on 5 worlds instead of its 4, and the policy trains on them.
    assert train_cli(["default-model", "--out", str(tmp_path / "q"), "--quick", "--no-export", "--worlds", "5"]) == 0
    manifest = json.loads((tmp_path / "q.work" / "data" / "manifest.json").read_text())
    assert len(manifest["trajectories"]) == 5
    assert (tmp_path / "q.work" / "runs" / "policy" / "checkpoints" / "policy.safetensors").is_file()
