"""``export.atomic`` (the one atomic-write module) and the Triton writer import without torch and without
``training``: Triton's side of ``export/`` and the service's neighbours may use them."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

# Block torch and every training module, then write a file and publish a directory with export.atomic.
SCRIPT = r"""
import importlib.abc, sys
from pathlib import Path

class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.split(".")[0] == "training":
            raise ImportError(f"blocked import of {name}")
        return None

sys.meta_path.insert(0, Block())
import export.atomic as atomic, export.errors, export.faults, export.triton  # noqa: E401

out = Path(sys.argv[1])
atomic.atomic_write_json(out / "a.json", {"k": 1})
with atomic.staged(out / "repo") as tmp:
    (tmp / "x").write_text("1")
with atomic.staged(out / "repo") as tmp:  # replaces the published directory in one step
    (tmp / "y").write_text("2")
print(sorted(p.name for p in out.iterdir()), sorted(p.name for p in (out / "repo").iterdir()))
print(issubclass(export.triton.TritonExportError, export.errors.ExportError))
"""


def test_atomic_writes_need_neither_torch_nor_training(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path)], cwd=ROOT, capture_output=True, text=True,
                       timeout=120, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert r.stdout.split("\n")[:2] == ["['a.json', 'repo'] ['y']", "True"], r.stdout
