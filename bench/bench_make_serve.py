"""``make serve`` on a fresh clone, as a new user runs it: seconds to the first answered ``POST /predict``
and the size of what it installed (issue 20's targets: <= 90 s, <= 500 MB).

The clone is ``git clone`` of this repository's HEAD (so the committed ``artifacts/default/`` is what
serves); pip runs with ``PIP_NO_CACHE_DIR=1`` so every wheel comes from the registry as on a fresh
machine (``--quick`` keeps pip's cache: a second-install figure). HTTP on a free 127.0.0.1 port, the
Zenoh node on a free loopback port with multicast scouting off. ``python bench/run.py make_serve``.
"""

from __future__ import annotations

import base64
import io
import json
import os
import signal
import socket
import subprocess
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import table

ROOT = Path(__file__).resolve().parent.parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _request_body(contract: dict[str, Any]) -> bytes:
    """6 PNG frames of the contract's size (random pixels: any valid frames get an answer) and a goal."""
    from PIL import Image

    spec = contract["input"]
    rng = np.random.default_rng(0)
    frames = []
    for _ in range(spec["n_frames"]):
        buf = io.BytesIO()
        Image.fromarray(rng.integers(0, 256, (spec["height"], spec["width"], 3), dtype=np.uint8)).save(buf, "PNG")
        frames.append(base64.b64encode(buf.getvalue()).decode())
    body: dict[str, object] = {"frames": frames, "goal": {"distance": 5.0, "bearing": 0.2}}
    if contract["io"].get("velocity_name"):  # the default model also takes the robot's odometry: at rest
        body["velocity"] = [[0.0, 0.0]] * spec["n_frames"]
    return json.dumps(body).encode()


def _size_bytes(root: Path) -> int:
    return sum(f.stat().st_size for f in root.rglob("*") if f.is_file() and not f.is_symlink())


def _first_answer(url: str, body: bytes, proc: subprocess.Popen[bytes], timeout: float) -> float | None:
    """Poll ``POST /predict`` until a 200; monotonic time of it, or None (process died / timeout)."""
    deadline = time.monotonic() + timeout
    req = urllib.request.Request(url + "/predict", data=body, headers={"Content-Type": "application/json"})
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            with urllib.request.urlopen(req, timeout=10) as resp:
                if resp.status == 200 and "linear" in json.load(resp):
                    return time.monotonic()
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            pass
        time.sleep(0.5)
    return None


def run(quick: bool = False) -> dict[str, Any]:
    """Clone, ``make serve``, time the first answer, measure the install; stop the server."""
    contract = json.loads((ROOT / "artifacts" / "default" / "report.json").read_text())["contract"]
    body = _request_body(contract)
    with tempfile.TemporaryDirectory(prefix="vanp-make-serve-") as tmp:
        clone = Path(tmp) / "vanp"
        subprocess.run(["git", "clone", "--quiet", str(ROOT), str(clone)], check=True)
        port = _free_port()
        env = {k: v for k, v in os.environ.items() if not k.startswith(("VANP_", "PIP_"))}
        env.update({"VANP_ZENOH_LISTEN": f"tcp/127.0.0.1:{_free_port()}", "VANP_ZENOH_MULTICAST_SCOUTING": "false"})
        if not quick:
            env["PIP_NO_CACHE_DIR"] = "1"  # every wheel from the registry, as on a fresh machine
        log = Path(tmp) / "make-serve.log"
        t0 = time.monotonic()
        with open(log, "wb") as out:
            proc = subprocess.Popen(["make", "--no-print-directory", "serve", f"PORT={port}"], cwd=clone, env=env,
                                    stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            answered = _first_answer(f"http://127.0.0.1:{port}", body, proc, timeout=900)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
                proc.wait(30)
        if answered is None:
            raise RuntimeError(f"make serve gave no answer; its log:\n{log.read_text()[-3000:]}")
        venv = clone / ".venv-serve"
        pip_list = subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "list", "--format=json"],
                                  capture_output=True, text=True, check=True)
        packages = sorted(p["name"].lower() for p in json.loads(pip_list.stdout))
        result = {
            "seconds_to_first_answer": round(answered - t0, 1),
            "installed_mb": round(_size_bytes(venv) / 1e6, 1),
            "packages": len(packages),
            "torch_installed": "torch" in packages,
            "trained": "vanp-train default-model" in log.read_text(),
            "pip_cache": quick,
        }
    print(table([result], ["seconds_to_first_answer", "installed_mb", "packages", "torch_installed", "trained",
                           "pip_cache"]))
    result["package_names"] = packages
    return result
