"""Fault drills and hot reload of the Zenoh node: ``vanp-zenoh`` and ``vanp-serve --zenoh`` (issue 18.4).

- A missing, truncated, garbage or too-new-contract model: ``vanp-zenoh`` exits 2 with one line
  saying why (a supervisor restarts or shows it; robots never see a node that cannot answer).
- SIGHUP reloads ``vanp-zenoh`` A -> B while four threads send ``predict`` queries; the same through
  ``POST /admin/reload`` for the node inside ``vanp-serve --zenoh`` (which follows the app's model),
  with HTTP clients hammering too. What the answers must show is :func:`check_swap`'s. A SIGHUP to a
  broken model keeps the old one serving and the health reply's ``last_reload`` says why.
- The stream's windows restart on a swap: no decision mixes the old encoder's embeddings with the
  new model, and a step already running finishes with (and names) the model it started with.

Real peers on loopback, multicast scouting off; no timing assertion (bounded loops, deadlock guards).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from service.errors import InputError
from service.stream import HEADER, CameraEvent, GoalEvent, StreamProcessor
from tests.fixtures_service import REPO, free_port, start_server, stop_server
from tests.service.drill_models import (
    BROKEN,
    REASONS,
    broken,
    check_swap,
    copy,
    hammer,
    reference,
    request_body,
    until,
    variant,
)

pytest.importorskip("onnx")
zenoh = pytest.importorskip("zenoh")
pytestmark = [pytest.mark.timeout(300)]
PREFIX = "drill"


@pytest.mark.parametrize("how", BROKEN)
def test_vanp_zenoh_exits_2_with_one_line_on_a_broken_model(how: str, committed_tiny_artifact: Path,
                                                             tmp_path: Path) -> None:
    model = broken(committed_tiny_artifact, tmp_path / how, how)
    cmd = [sys.executable, "-m", "service.zenoh_cli", "--model", str(model), "--no-multicast-scouting",
           "--listen", f"tcp/127.0.0.1:{free_port()}", "--log-level", "warning"]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120, env=_env())
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vanp-zenoh: ") and REASONS[how] in lines[0], proc.stderr


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("VANP_")}
    return {**env, "VANP_INTRA_OP_THREADS": "1", "VANP_BATCH_AUTOTUNE": "false", "VANP_MAX_BATCH": "4", **extra}


# ---- hot reload over Zenoh ------------------------------------------------------------------------


def _session(endpoint: str) -> Any:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))

    def try_open() -> Any:
        try:
            return zenoh.open(conf)
        except zenoh.ZError:  # the node is not listening yet
            return None

    return until(try_open, f"a Zenoh session to {endpoint}", timeout=120)


def zenoh_ask(session: Any, body: dict[str, Any]) -> Callable[[], Callable[[], tuple[int, dict[str, Any]]]]:
    """Per-thread ``ask()``: a ``predict`` query on the shared session -> (200, answer) or (-1, error)."""
    payload = json.dumps(body)
    counter = iter(range(1_000_000))

    def per_thread() -> Callable[[], tuple[int, dict[str, Any]]]:
        key = f"{PREFIX}/robot{next(counter)}/predict"

        def ask() -> tuple[int, dict[str, Any]]:
            for reply in session.get(key, payload=payload, timeout=60.0,
                                     consolidation=zenoh.ConsolidationMode.MONOTONIC):
                if reply.ok is not None:
                    return 200, json.loads(reply.ok.payload.to_bytes())
                return -1, {"detail": reply.err.payload.to_string()}
            return -1, {"detail": "no reply"}

        return ask

    return per_thread


def health(session: Any) -> dict[str, Any] | None:
    """The node's health reply (None when none came)."""
    for reply in session.get(f"{PREFIX}/_nodes/*/health", timeout=5.0):
        if reply.ok is not None:
            return dict(json.loads(reply.ok.payload.to_bytes()))
    return None


def _point(link: Path, target: Path) -> None:
    tmp = link.with_name(link.name + ".next")
    tmp.symlink_to(target.name)
    os.replace(tmp, link)  # atomic: the path always names a whole artifact


@pytest.fixture
def ab(committed_tiny_artifact: Path, tmp_path: Path) -> tuple[Path, Path, Path, dict[str, Any], dict[str, Any]]:
    """(current -> a, a, b, request body, {sha: reference answer}) in a fresh models directory."""
    root = tmp_path / "models"
    root.mkdir()
    a, b = copy(committed_tiny_artifact, root / "a"), variant(committed_tiny_artifact, root / "b")
    broken(committed_tiny_artifact, root / "broken", "garbage")
    current = root / "current"
    current.symlink_to("a")
    body = request_body(a)
    refs = {r["model"]["sha256"]: r for r in (reference(a, body), reference(b, body))}
    return current, a, b, body, refs


@pytest.fixture
def node(ab: tuple, tmp_path: Path) -> Iterator[tuple[subprocess.Popen[bytes], str, Path]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log_path = tmp_path / "node.log"
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "service.zenoh_cli", "--model", str(ab[0]), "--listen", endpoint,
             "--no-multicast-scouting", "--prefix", PREFIX, "--log-level", "info"],
            cwd=REPO, stdout=log, stderr=subprocess.STDOUT, env=_env())
    try:
        yield proc, endpoint, log_path
    finally:
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=30)
        assert rc == 0, log_path.read_text()[-3000:]


def test_vanp_zenoh_reloads_on_sighup_under_load(ab: tuple, node: tuple) -> None:
    current, a, b, body, refs = ab
    proc, endpoint, log_path = node
    sha_a, sha_b = (reference(x, body)["model"]["sha256"] for x in (a, b))
    session = _session(endpoint)
    try:
        first = until(lambda: health(session), "the node's health reply", timeout=120)
        assert first["model"]["sha256"] == sha_a and first["last_reload"] is None

        def sighup(target: Path, done: Callable[[dict[str, Any]], bool]) -> Callable[[], None]:
            def swap() -> None:
                _point(current, target)
                proc.send_signal(signal.SIGHUP)
                until(lambda: (h := health(session)) is not None and done(h), f"reload to {target.name}", 120)
            return swap

        answers = hammer(zenoh_ask(session, body), sighup(b, lambda h: h["model"]["sha256"] == sha_b))
        check_swap(answers, refs, sha_a, sha_b, "vanp-zenoh SIGHUP A->B")
        # A broken model on SIGHUP: refused, the old one keeps serving, the health reply says why.
        _point(current, current.parent / "broken")
        proc.send_signal(signal.SIGHUP)
        h = until(lambda: (x := health(session)) is not None and x["last_reload"] and
                  x["last_reload"]["result"] == "failed" and x, "the failed reload in the health reply", 120)
        assert h["ready"] and h["model"]["sha256"] == sha_b and "onnxruntime cannot load" in h["last_reload"]["detail"]
        status, answer = zenoh_ask(session, body)()()
        assert status == 200 and answer["model"]["sha256"] == sha_b
    finally:
        session.close()
    log = log_path.read_text()
    assert "reloaded: serving vanp" in log and "failed; still serving vanp" in log, log[-3000:]
    assert proc.poll() is None


def test_vanp_serve_zenoh_follows_the_admin_reload(ab: tuple, tmp_path: Path) -> None:
    import httpx

    from tests.service.test_drills_http import AUTH, TOKEN, http_ask

    current, a, b, body, refs = ab
    sha_a, sha_b = (reference(x, body)["model"]["sha256"] for x in (a, b))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {"VANP_TOKEN": TOKEN, "VANP_RELOAD_DIR": str(current.parent), "VANP_ZENOH_LISTEN": endpoint,
           "VANP_ZENOH_MULTICAST_SCOUTING": "false", "VANP_ZENOH_PREFIX": PREFIX, "VANP_INTRA_OP_THREADS": "1",
           "VANP_BATCH_AUTOTUNE": "false", "VANP_MAX_BATCH": "4"}
    server = start_server(current, tmp_path / "server.log", env=env,
                          command=[sys.executable, "-m", "service.cli", "--zenoh"])
    session = _session(endpoint)
    try:
        until(lambda: health(session), "the in-process node's health reply", timeout=120)
        http_answers: list[Any] = []

        def route_to_b() -> None:
            r = httpx.post(server.url + "/admin/reload", json={"model": "b"}, headers=AUTH, timeout=120)
            assert r.status_code == 200 and r.json()["model"]["sha256"] == sha_b, r.text

        # HTTP clients hammer at the same time as the Zenoh ones: both share the app's model slot.
        t = threading.Thread(target=lambda: http_answers.append(
            hammer(http_ask(server.url, body), lambda: until(lambda: health(session)["model"]["sha256"] == sha_b,
                                                             "node on B", 120))), daemon=True)
        t.start()
        zenoh_answers = hammer(zenoh_ask(session, body), route_to_b)
        t.join(timeout=240)
        assert not t.is_alive() and http_answers
        check_swap(zenoh_answers, refs, sha_a, sha_b, "vanp-serve --zenoh, Zenoh queries, /admin/reload A->B")
        check_swap(http_answers[0], refs, sha_a, sha_b, "vanp-serve --zenoh, HTTP, /admin/reload A->B")
        assert health(session)["model"]["sha256"] == sha_b
    finally:
        session.close()
        assert stop_server(server) in (0, -15, 143), server.log()[-3000:]


# ---- the stream's windows on a swap -----------------------------------------------------------------


def _pair(tag: float) -> tuple[Callable[[np.ndarray], np.ndarray], Callable[[np.ndarray, np.ndarray], np.ndarray]]:
    """Encoder/head of model ``tag``: embedding = frame id + tag; the head returns the window it saw."""

    def encode(frames: np.ndarray) -> np.ndarray:  # (B, H, W, 3) -> (B, 1)
        return frames[:, 0, 0, :1].astype(np.float32) + tag

    def decode(emb: np.ndarray, goal: np.ndarray) -> np.ndarray:  # (B, τP, 1) -> (B, τP, 2)
        return np.stack([emb[..., 0], np.full(emb.shape[:2], tag, np.float32)], axis=-1)

    return encode, decode


def _image(data: bytes, field: str) -> np.ndarray:
    if not data.startswith(b"id"):
        raise InputError(field, "not an image")
    return np.full((2, 2, 3), int(data[2:]), np.uint8)


def test_stream_windows_restart_on_a_model_swap() -> None:
    n, dt = 6, 0.25
    enc_a, dec_a = _pair(1000.0)
    proc = StreamProcessor(enc_a, dec_a, _image, n_frames=n, dt=dt, watchdog_s=10.0)
    proc.model = "A"

    def cam(i: int) -> CameraEvent:
        return CameraEvent("r", b"id%d" % i, 100.0 + i * dt, HEADER, 100.0 + i * dt, 100.0 + i * dt)

    first = proc.step([GoalEvent("r", np.array([2.0, 0.0], np.float32)), *[cam(i) for i in range(n)]])
    assert first.model == "A" and len(first.decisions) == 1
    in_flight = proc.prepare([cam(n)])  # claimed (and decoded) before the swap, run after it
    running = proc.prepare([cam(n + 1)])
    enc_b, dec_b = _pair(2000.0)
    proc.set_model(enc_b, dec_b, "B", n_frames=n, dt=dt)
    assert proc.windows["r"].goal is not None and len(proc.windows["r"].embeddings) == 0  # goal held, window empty
    late = proc.run(in_flight)
    assert late.decisions == [] and late.dropped == 1 and late.model == "B"  # the old claim is dropped
    assert proc.run(running).decisions == []
    decisions = []
    for i in range(n + 2, 2 * n + 4):
        step = proc.step([cam(i)])
        assert step.model == "B"
        decisions += step.decisions
    assert len(decisions) == 3  # frames n+2 .. 2n+3: the window is full at 2n+1, then one per slot
    # The first decision after the swap saw only frames taken after it, through the new encoder.
    np.testing.assert_array_equal(decisions[0].actions[:, 0], 2000.0 + np.arange(n + 2, 2 * n + 2))
    for d in decisions:
        emb, head = d.actions[:, 0], d.actions[:, 1]
        assert np.all(head == 2000.0) and np.all(emb >= 2000.0), d.actions  # B's head on B's embeddings only


def test_a_swap_to_a_velocity_model_waits_for_a_goal_with_the_velocity() -> None:
    """Hot reload from a model without the velocity input to one with it: the held goal has no velocity, so the
    robot gets an error naming ``goal.velocity`` (once a goal parsed before the swap arrives) and no trajectory,
    never a crash; the next goal with its velocity is answered, and the head gets that velocity."""
    n, dt = 6, 0.25
    enc_a, dec_a = _pair(1000.0)
    proc = StreamProcessor(enc_a, dec_a, _image, n_frames=n, dt=dt, watchdog_s=10.0)
    seen: list[np.ndarray] = []

    def dec_v(emb: np.ndarray, goal: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        seen.append(velocity.copy())
        return dec_a(emb, goal)

    def cam(i: int) -> CameraEvent:
        return CameraEvent("r", b"id%d" % i, 100.0 + i * dt, HEADER, 100.0 + i * dt, 100.0 + i * dt)

    assert len(proc.step([GoalEvent("r", np.array([2.0, 0.0], np.float32)), *[cam(i) for i in range(n)]]).decisions) == 1
    proc.set_model(enc_a, dec_v, "V", n_frames=n, dt=dt, takes_velocity=True)
    assert proc.windows["r"].goal is None  # the held goal lacks what the new head needs
    stale_goal = GoalEvent("r", np.array([2.0, 0.0], np.float32))  # parsed for the old model, arriving now
    out = proc.step([stale_goal, *[cam(i) for i in range(n, 2 * n)]])
    assert out.decisions == [] and [e.field for e in out.errors] == ["goal.velocity"]
    vel = np.tile(np.array([[0.5, 0.1]], np.float32), (n, 1))
    out = proc.step([GoalEvent("r", np.array([2.0, 0.0], np.float32), velocity=vel), cam(2 * n)])
    assert len(out.decisions) == 1 and len(seen) == 1
    np.testing.assert_array_equal(seen[0], vel[None])
