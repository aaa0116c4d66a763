"""Renamed config keys keep working: YAML, ``key=value`` overrides and saved configs migrate with a warning;
the old and the new name of one key together is a one-line error (CLI exit 2) naming both."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest
import yaml

from training.cli import train
from training.config import from_dict, load_config, to_dict
from training.downstream.config import DownstreamConfig
from training.errors import ConfigError
from training.pretext.config import PretextConfig

OLD_DOWNSTREAM_YAML = """\
data:
  path: /data/old
  window_past: 5
model:
  n_frames: 4
  horizon: 12
  encoder: {backbone: small}
run:
  out_dir: /tmp/old-runs
  name: arm
"""


def _warnings(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING and r.name == "training.config"]


def test_old_keys_in_a_yaml_file_are_migrated_with_a_one_line_warning(tmp_path: Path, caplog) -> None:
    path = tmp_path / "old.yaml"
    path.write_text(OLD_DOWNSTREAM_YAML)
    with caplog.at_level(logging.WARNING, logger="training.config"):
        cfg = load_config(DownstreamConfig, path, ["data.goal_horizon=[12,12]"])
    assert (cfg.data.root, cfg.data.n_past, cfg.data.n_future) == ("/data/old", 5, 12)
    assert cfg.run.run_dir == Path("/tmp/old-runs/arm")  # downstream's out_dir held the runs
    msgs = _warnings(caplog)
    for old, new in [("data.path", "data.root"), ("data.window_past", "data.n_past"),
                     ("model.horizon", "data.n_future"), ("run.out_dir", "run.runs_dir")]:  # fmt: skip
        hits = [m for m in msgs if f"{old} is renamed {new}" in m]
        assert len(hits) == 1 and "\n" not in hits[0] and str(path) in hits[0], msgs
    assert "path" not in to_dict(cfg)["data"] and "horizon" not in to_dict(cfg)["model"]


def test_pretext_out_dir_named_the_run_directory_itself(tmp_path: Path, caplog) -> None:
    with caplog.at_level(logging.WARNING, logger="training.config"):
        cfg = load_config(PretextConfig, "pretext-tiny", [f"run.out_dir={tmp_path / 'exact'}"])
    assert cfg.run.run_dir == tmp_path / "exact" and cfg.run.dir == str(tmp_path / "exact")
    assert any("run.out_dir is renamed run.dir (overrides)" in m for m in _warnings(caplog))
    # Unset, both trainings use one rule: <run.runs_dir>/<run.name>.
    assert load_config(PretextConfig, "pretext-tiny").run.run_dir == Path("runs") / "pretext-tiny"
    assert load_config(DownstreamConfig, "downstream-cpu").run.run_dir == Path("runs") / "downstream-cpu"


@pytest.mark.parametrize(("command", "old", "new"), [("downstream", "data.path", "data.root"),
                                                    ("pretext", "run.out_dir", "run.dir")])  # fmt: skip
def test_an_old_key_on_the_command_line_works_and_warns(command: str, old: str, new: str, capsys, caplog) -> None:
    with caplog.at_level(logging.WARNING, logger="training.config"):
        assert train([command, "--config", f"{command}-cpu", "--print-config", f"{old}=/somewhere"]) == 0
    printed = yaml.safe_load(capsys.readouterr().out)
    section, name = new.split(".")
    assert printed[section][name] == "/somewhere" and old.split(".")[1] not in printed[section]
    assert any(f"{old} is renamed {new}" in m for m in _warnings(caplog))


@pytest.mark.parametrize(("command", "old", "new"), [("downstream", "data.path", "data.root"),
                                                    ("downstream", "model.horizon", "data.n_future"),
                                                    ("pretext", "run.out_dir", "run.dir")])  # fmt: skip
def test_old_and_new_key_together_exit_2_naming_both(command: str, old: str, new: str, capsys) -> None:
    rc = train([command, "--config", f"{command}-cpu", "--print-config", f"{old}=1", f"{new}=2"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and old in err[0] and new in err[0], err


def test_old_and_new_key_in_one_file_is_an_error(tmp_path: Path) -> None:
    path = tmp_path / "both.yaml"
    path.write_text("data:\n  path: /a\n  root: /b\n")
    with pytest.raises(ConfigError, match=r"'data\.path'.*'data\.root'"):
        load_config(DownstreamConfig, path)


def test_a_saved_config_of_an_old_run_still_loads(caplog) -> None:
    """A checkpoint's / run directory's config.json written before the rename (from_dict migrates)."""
    saved = to_dict(DownstreamConfig())
    saved["data"]["path"] = saved["data"].pop("root")
    saved["data"]["window_past"] = saved["data"].pop("n_past")
    saved["model"]["horizon"] = saved["data"].pop("n_future")
    saved["run"]["out_dir"] = saved["run"].pop("runs_dir")
    del saved["run"]["dir"]
    with caplog.at_level(logging.WARNING, logger="training.config"):
        assert from_dict(DownstreamConfig, saved) == DownstreamConfig()
    assert len(_warnings(caplog)) == 4
    assert saved["data"]["path"] == "data/sim"  # the caller's dict is left as it was


def test_a_resume_state_written_under_the_old_names_still_resumes(caplog) -> None:
    """``--resume`` of a downstream run started before the rename: its saved identity migrates."""
    from training.downstream.loop import _resume_identity, identity_diff

    cfg = load_config(DownstreamConfig, "downstream-cpu", ["data.root=/d"])
    old = _resume_identity(cfg)
    old["data"]["path"] = old["data"].pop("root")
    old["data"]["window_past"] = old["data"].pop("n_past")
    old["model"]["horizon"] = old["data"].pop("n_future")
    assert identity_diff(old, cfg, "resume state x") == []
    old["model"]["horizon"] = 12  # a changed setting is still refused, under its new name
    assert identity_diff(old, cfg, "resume state x") == ["data.n_future: 12 (checkpoint) vs 20 (now)"]
