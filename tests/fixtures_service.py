"""Session fixtures of the service room: a served artifact (+ its PyTorch checkpoint), a real uvicorn server.

``served_model`` is the export room's ``tiny_artifact`` with its checkpoint and dataset; ``engine`` it loaded
in-process (module scope); ``http_server``
a real ``vanp-serve`` process on a free port; ``serve_only_venv`` a fresh venv with ``.[serve]`` alone.
"""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class ServedModel:
    """An artifact directory the service loads, the PyTorch checkpoint it was exported from, its dataset."""

    artifact: Path
    checkpoint: Path
    data: Path


@dataclass(frozen=True)
class WindowRequest:
    """One dataset window as a client sends it: the dataset's own JPEG bytes (oldest first) and the goal."""

    body: dict[str, Any]  # the /predict JSON body (base64 frames)
    jpegs: list[bytes]
    goal: np.ndarray  # (2,) float32


@pytest.fixture(scope="session")
def served_model(tiny_artifact: Path, tiny_policy_checkpoint: Path, tiny_artifact_data: Path) -> ServedModel:
    """The export room's tiny artifact (trained on world frames when the world exists) and its checkpoint."""
    return ServedModel(artifact=Path(tiny_artifact), checkpoint=Path(tiny_policy_checkpoint),
                       data=Path(tiny_artifact_data))


@pytest.fixture(scope="module")
def engine(served_model: ServedModel) -> Any:
    """The served model in a one-thread :class:`service.engine.Engine`, warmed for batches 1 and 2 (per module:
    a test module may leave it in any state). Modules that need another warm-up define their own."""
    from service.engine import Engine
    from service.settings import Settings

    eng = Engine.load(served_model.artifact, Settings(intra_op_threads=1))
    eng.warmup((1, 2))
    return eng


def window_requests(dataset: Path, n: int) -> list[WindowRequest]:
    """``n`` different windows (test split first), made by ``vanp-data request``'s library function."""
    from training.dataset.format import Dataset
    from training.dataset.request import build_request

    ds = Dataset.open(dataset)
    ids = ds.split_ids("test") + [t for t in ds.ids if t not in ds.split_ids("test")]
    lengths = {tid: len(ds.trajectory(tid)) for tid in ids}
    out: list[WindowRequest] = []
    for k in range(200):
        for tid, length in lengths.items():
            step = 5 + 3 * k
            if len(out) < n and step <= length - 21:
                body, jpegs = build_request(dataset, split="all", trajectory=tid, step=step)
                goal = np.asarray([body["goal"]["distance"], body["goal"]["bearing"]], np.float32)  # type: ignore[index]
                out.append(WindowRequest(body=body, jpegs=jpegs, goal=goal))
        if len(out) == n:
            return out
    raise RuntimeError(f"{dataset}: fewer than {n} windows")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with contextlib.closing(socket.socket(socket.AF_INET, socket.SOCK_STREAM)) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class ServerProcess:
    """A running ``vanp-serve`` subprocess."""

    proc: subprocess.Popen[bytes]
    url: str
    log_path: Path

    def log(self) -> str:
        """What the server wrote so far."""
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""


def pile_up(url: str, body: bytes, n: int, headers: dict[str, str] | None = None) -> list[tuple[int, bytes]]:
    """``n`` POST /predict requests that are in flight at the server together -> [(status, body)].

    Every connection is opened and used once (``GET /healthz``: the server has accepted it, as a robot's
    keep-alive connection; a busy server accepts new connections one per event-loop turn, and can answer a fast
    request inline before it accepts the next), then every request written but for its body's last byte, then
    the last bytes, then the answers read: no request can be answered before all have arrived at the route,
    whatever the machine's load. Client threads sending one request each do not guarantee that: on a busy CI
    machine they can send so slowly that a fast model answers each before the next arrives, and the server
    rightly serves them one by one.
    """
    import http.client
    from urllib.parse import urlsplit

    u = urlsplit(url)
    conns = [http.client.HTTPConnection(u.hostname or "127.0.0.1", u.port, timeout=60) for _ in range(n)]
    try:
        for c in conns:
            c.connect()
            c.request("GET", "/healthz")
            c.getresponse().read()
        hdrs = {"Content-Type": "application/json", "Content-Length": str(len(body)), **(headers or {})}
        for c in conns:
            c.putrequest("POST", "/predict")
            for k, v in hdrs.items():
                c.putheader(k, v)
            c.endheaders(message_body=body[:-1])
        for c in conns:
            c.send(body[-1:])
        out = []
        for c in conns:
            r = c.getresponse()
            out.append((r.status, r.read()))
        return out
    finally:
        for c in conns:
            c.close()


def wait_ready(url: str, timeout: float = 60.0, path: str = "/readyz", proc: subprocess.Popen[bytes] | None = None) -> None:
    """Poll ``url + path`` until it answers 200 (raises with the reason on timeout or process exit)."""
    import httpx

    deadline = time.monotonic() + timeout
    last = "no answer"
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"server exited with rc {proc.returncode} before {path} was 200")
        try:
            r = httpx.get(url + path, timeout=2.0)
            if r.status_code == 200:
                return
            last = f"{r.status_code} {r.text[:200]}"
        except httpx.HTTPError as exc:
            last = repr(exc)
        time.sleep(0.1)
    raise TimeoutError(f"{url}{path} not 200 after {timeout} s: {last}")


def start_server(
    model: Path | str,
    log_path: Path,
    *,
    env: dict[str, str] | None = None,
    python: str = sys.executable,
    command: list[str] | None = None,
    ready: bool = True,
    timeout: float = 90.0,
    cwd: Path = REPO,
) -> ServerProcess:
    """Start ``python -m service.cli --model ... --port <free>`` (or ``command``) and wait for /readyz."""
    port = free_port()
    full_env = {**os.environ, "VANP_LOG_LEVEL": "info", **(env or {})}
    argv = command or [python, "-m", "service.cli"]
    argv = [*argv, "--model", str(model), "--host", "127.0.0.1", "--port", str(port)]
    log_file = open(log_path, "wb")  # noqa: SIM115 - kept open for the process's lifetime
    proc = subprocess.Popen(argv, stdout=log_file, stderr=subprocess.STDOUT, env=full_env, cwd=str(cwd))
    server = ServerProcess(proc=proc, url=f"http://127.0.0.1:{port}", log_path=log_path)
    try:
        wait_ready(server.url, timeout=timeout, path="/readyz" if ready else "/healthz", proc=proc)
    except Exception:
        stop_server(server)
        raise RuntimeError(f"server did not come up:\n{server.log()[-4000:]}") from None
    return server


def stop_server(server: ServerProcess, timeout: float = 15.0) -> int:
    """SIGTERM, wait, SIGKILL as a last resort; returns the exit code."""
    if server.proc.poll() is None:
        server.proc.terminate()
        try:
            server.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            server.proc.kill()
            server.proc.wait(timeout=timeout)
    return int(server.proc.returncode)


#: The shared test server requires this bearer token and a 4 MiB body limit (so both refusals are testable).
TEST_TOKEN = "test-token-0123456789"
TEST_MAX_BODY = 4 * 1024 * 1024


@pytest.fixture(scope="session")
def http_server(served_model: ServedModel, tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    """A real uvicorn process serving ``served_model`` on a free port (shared by the HTTP tests)."""
    log_path = tmp_path_factory.mktemp("http_server") / "server.log"
    # Autotuning off: the tests exercise coalescing itself, whatever this machine's best batch size is.
    # Inline answering whatever this machine's speed (its 5 ms default could go either way on a slow CI machine):
    # lone requests take the event-loop path, bursts the threads (tests/service/test_inline.py).
    env = {"VANP_MAX_BATCH": "8", "VANP_MAX_WAIT_MS": "2", "VANP_BATCH_AUTOTUNE": "false", "VANP_TOKEN": TEST_TOKEN,
           "VANP_MAX_BODY_BYTES": str(TEST_MAX_BODY), "VANP_INTRA_OP_THREADS": "1", "VANP_INLINE_MAX_MS": "100"}
    server = start_server(served_model.artifact, log_path, env=env)
    yield server
    rc = stop_server(server)
    # uvicorn exits 0 after a clean shutdown on SIGTERM (some versions report 143).
    assert rc in (0, -15, 143), f"server exited with {rc}:\n{server.log()[-4000:]}"


#: Third-party wheels of the serve extra, kept between sessions so the fresh venv installs offline.
WHEELHOUSE = Path(os.environ.get("VANP_WHEELHOUSE", Path.home() / ".cache" / "vanp" / "serve-wheels"))


@pytest.fixture(scope="session")
def serve_only_venv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh venv with ``vanp[serve]`` only (no torch, no training extras); returns the venv dir.

    vanp's wheel is built from a copy of the sources (the working tree gets no build/ or egg-info);
    its dependencies come from a local wheelhouse (``VANP_WHEELHOUSE``), filled from the registry with
    ``pip wheel`` the first time, so later sessions install offline in seconds.
    """
    import shutil

    root = tmp_path_factory.mktemp("serve_only")
    src, dist = root / "src", root / "dist"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for pkg in ("service", "export", "training"):
        shutil.copytree(REPO / pkg, src / pkg, ignore=ignore)
    quiet = ["--quiet", "--disable-pip-version-check"]
    _run([sys.executable, "-m", "pip", "wheel", *quiet, "--no-deps", "--no-build-isolation", "-w", str(dist), str(src)],
         "building the vanp wheel")
    wheel = next(dist.glob("vanp-*.whl"))
    venv = root / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    pip = [str(venv / "bin" / "python"), "-m", "pip"]
    offline = [*pip, "install", *quiet, "--no-index", "--find-links", str(WHEELHOUSE), f"{wheel}[serve]"]
    if subprocess.run(offline, capture_output=True, text=True, timeout=600).returncode != 0:
        WHEELHOUSE.mkdir(parents=True, exist_ok=True)
        _run([*pip, "wheel", *quiet, "--prefer-binary", "--find-links", str(WHEELHOUSE), "-w", str(WHEELHOUSE),
              f"{wheel}[serve]"], "downloading the serve extra's wheels")
        (WHEELHOUSE / wheel.name).unlink(missing_ok=True)  # vanp itself is rebuilt every session
        _run(offline, "pip install vanp[serve]")
    return venv


def _run(cmd: list[str], what: str) -> None:
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    if proc.returncode != 0:
        raise RuntimeError(f"{what} failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}")
