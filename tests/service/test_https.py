"""HTTPS through uvicorn's TLS options, on real ``vanp-serve`` processes on 127.0.0.1, and the bearer token.

Proves: with ``VANP_SSL_CERTFILE``/``VANP_SSL_KEYFILE`` the server answers an httpx client that trusts the
test CA (``/readyz``, ``/predict`` with the token); plain HTTP to that port gets no answer; a client that
does not trust the CA refuses the server; with ``VANP_SSL_CLIENT_CERT=required`` a client without a
certificate, or with one from another CA, is refused while one with a fleet certificate is served; the
token is compared with ``hmac.compare_digest`` and every near miss is 401; bad TLS settings exit 2
with one line.
"""

from __future__ import annotations

import hmac
import os
import ssl
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.fixtures_service import REPO, free_port
from tests.service.tls_certs import Identity, TestPKI

pytestmark = pytest.mark.timeout(180)
TOKEN = "https-token-0123456789"


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> TestPKI:
    return TestPKI(tmp_path_factory.mktemp("https-pki"))


@pytest.fixture(scope="module")
def server_id(pki: TestPKI) -> Identity:
    return pki.issue("server", "vanp-http")


def context(ca: Path, client: Identity | None = None) -> ssl.SSLContext:
    ctx = ssl.create_default_context(cafile=str(ca))
    if client is not None:
        ctx.load_cert_chain(str(client.cert), str(client.key))
    return ctx


class Served:
    """A ``vanp-serve`` process over HTTPS on a free 127.0.0.1 port."""

    def __init__(self, proc: subprocess.Popen[bytes], port: int, log: Path) -> None:
        self.proc, self.port, self.log = proc, port, log
        self.url = f"https://127.0.0.1:{port}"

    def output(self) -> str:
        return self.log.read_text(errors="replace")


def start(model: Path, log: Path, env: dict[str, str], ready_ctx: ssl.SSLContext) -> Served:
    port = free_port()
    full_env = {**os.environ, "VANP_LOG_LEVEL": "info", "VANP_INTRA_OP_THREADS": "1", "VANP_TOKEN": TOKEN, **env}
    with open(log, "wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", "service.cli", "--model", str(model), "--host", "127.0.0.1",
                                 "--port", str(port)], stdout=out, stderr=subprocess.STDOUT, env=full_env, cwd=REPO)
    served = Served(proc, port, log)
    deadline, last = time.monotonic() + 90, "no answer"
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            r = httpx.get(served.url + "/readyz", verify=ready_ctx, timeout=2.0)
            if r.status_code == 200:
                return served
            last = f"{r.status_code}"
        except httpx.HTTPError as exc:
            last = repr(exc)
        time.sleep(0.1)
    stop(served)
    raise RuntimeError(f"HTTPS server not ready ({last}):\n{served.output()[-3000:]}")


def stop(served: Served) -> None:
    if served.proc.poll() is None:
        served.proc.terminate()
        try:
            served.proc.wait(15)
        except subprocess.TimeoutExpired:
            served.proc.kill()
            served.proc.wait(15)


@pytest.fixture(scope="module")
def https_server(committed_tiny_artifact: Path, server_id: Identity, pki: TestPKI,
                 tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    env = {"VANP_SSL_CERTFILE": str(server_id.cert), "VANP_SSL_KEYFILE": str(server_id.key)}
    served = start(committed_tiny_artifact, tmp_path_factory.mktemp("https") / "server.log", env, context(pki.ca))
    yield served
    stop(served)


@pytest.fixture(scope="module")
def mtls_server(committed_tiny_artifact: Path, server_id: Identity, pki: TestPKI,
                tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    env = {"VANP_SSL_CERTFILE": str(server_id.cert), "VANP_SSL_KEYFILE": str(server_id.key),
           "VANP_SSL_CA_CERTS": str(pki.ca), "VANP_SSL_CLIENT_CERT": "required"}
    served = start(committed_tiny_artifact, tmp_path_factory.mktemp("mtls") / "server.log", env,
                   context(pki.ca, pki.issue("probe", "probe")))
    yield served
    stop(served)


def predict_body() -> dict:
    import base64
    import io

    import numpy as np
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.full((98, 126, 3), 120, np.uint8), "RGB").save(buf, format="JPEG")
    frame = base64.b64encode(buf.getvalue()).decode()
    return {"frames": [frame] * 6, "goal": {"distance": 3.0, "bearing": 0.1}}


def base64_frame() -> bytes:
    import base64

    return base64.b64decode(predict_body()["frames"][0])


def test_https_answers_a_client_that_trusts_the_ca(https_server: Served, pki: TestPKI) -> None:
    with httpx.Client(base_url=https_server.url, verify=context(pki.ca), timeout=30) as c:
        assert c.get("/readyz").status_code == 200
        r = c.post("/predict", json=predict_body(), headers={"Authorization": f"Bearer {TOKEN}"})
        assert r.status_code == 200, r.text
        assert len(r.json()["linear"]) == 20
        assert c.post("/predict", json=predict_body()).status_code == 401  # the token still applies


def test_plain_http_to_the_tls_port_gets_no_answer(https_server: Served) -> None:
    with pytest.raises(httpx.HTTPError):
        r = httpx.get(f"http://127.0.0.1:{https_server.port}/healthz", timeout=10)
        pytest.fail(f"plain HTTP was answered: {r.status_code} {r.text[:200]}")
    assert https_server.proc.poll() is None


def test_client_that_does_not_trust_the_ca_refuses_the_server(https_server: Served, pki: TestPKI) -> None:
    with pytest.raises(httpx.ConnectError, match="CERTIFICATE_VERIFY_FAILED"):
        httpx.get(https_server.url + "/healthz", verify=context(pki.stranger_ca), timeout=10)


def test_required_client_certificate(mtls_server: Served, pki: TestPKI) -> None:
    body, auth = predict_body(), {"Authorization": f"Bearer {TOKEN}"}
    good = context(pki.ca, pki.issue("robot", "robot-r1"))
    r = httpx.post(mtls_server.url + "/predict", json=body, headers=auth, verify=good, timeout=30)
    assert r.status_code == 200, r.text
    from service.client import HttpClient

    with HttpClient(mtls_server.url, token=TOKEN, verify=good, timeout=30) as robot:  # the robot-side client
        assert robot.ready()
        assert robot.predict([base64_frame()] * 6, goal=(3.0, 0.1)).linear.shape == (20,)
    for who, ctx in (("no certificate", context(pki.ca)),
                     ("another CA's certificate", context(pki.ca, pki.issue("forged", "robot-r1", stranger=True)))):
        # TLS 1.3: the server checks the client's certificate after the client's handshake is done, so the
        # refusal arrives as an alert or a closed connection on the first read, an httpx error either way.
        with pytest.raises(httpx.HTTPError):
            r = httpx.get(mtls_server.url + "/healthz", verify=ctx, timeout=10)
            pytest.fail(f"{who}: answered {r.status_code}")
    assert mtls_server.proc.poll() is None


def test_token_is_compared_in_constant_time_and_near_misses_are_refused(
        https_server: Served, pki: TestPKI, monkeypatch: pytest.MonkeyPatch) -> None:
    """Over HTTPS, every near miss of the token is 401; in process, the comparison is hmac.compare_digest."""
    near = [TOKEN[:-1], TOKEN + "x", TOKEN[:-1] + "X", TOKEN.upper(), "", " " + TOKEN + "x", TOKEN[::-1]]
    with httpx.Client(base_url=https_server.url, verify=context(pki.ca), timeout=30) as c:
        for wrong in near:
            assert c.get("/metadata", headers={"Authorization": f"Bearer {wrong}".strip()}).status_code == 401, wrong
        assert c.get("/metadata", headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200
    import asyncio

    from service import routes

    calls: list[tuple[bytes, bytes]] = []
    real = hmac.compare_digest

    def spy(a: bytes, b: bytes) -> bool:
        calls.append((a, b))
        return real(a, b)

    monkeypatch.setattr(routes.hmac, "compare_digest", spy)

    from types import SimpleNamespace

    from pydantic import SecretStr

    # Stands in for the request: require_token reads request.app.state.vanp.settings.token.
    request = SimpleNamespace(app=SimpleNamespace(state=SimpleNamespace(vanp=SimpleNamespace(
        settings=SimpleNamespace(token=SecretStr(TOKEN))))))
    asyncio.run(routes.require_token(request, f"Bearer {TOKEN}"))  # type: ignore[arg-type]
    with pytest.raises(Exception, match="bearer token"):
        asyncio.run(routes.require_token(request, "Bearer wrong-token-000000"))  # type: ignore[arg-type]
    assert calls == [(TOKEN.encode(), TOKEN.encode()), (b"wrong-token-000000", TOKEN.encode())]


@pytest.mark.parametrize(("env", "message"), [
    ({"VANP_SSL_CERTFILE": "CERT"}, "ssl_certfile and ssl_keyfile go together"),
    ({"VANP_SSL_CERTFILE": "/nonexistent.pem", "VANP_SSL_KEYFILE": "KEY"}, "no such file"),
    ({"VANP_SSL_CERTFILE": "CERT", "VANP_SSL_KEYFILE": "KEY", "VANP_SSL_CLIENT_CERT": "required"}, "ssl_ca_certs"),
    ({"VANP_SSL_CERTFILE": "CERT", "VANP_SSL_KEYFILE": "OTHER_KEY"}, "HTTPS: .*KEY_VALUES_MISMATCH"),
])
def test_bad_tls_settings_exit_2_with_one_line(committed_tiny_artifact: Path, server_id: Identity, pki: TestPKI,
                                               env: dict[str, str], message: str) -> None:
    other = pki.issue("other", "other")
    files = {"CERT": str(server_id.cert), "KEY": str(server_id.key), "OTHER_KEY": str(other.key)}
    env = {k: files.get(v, v) for k, v in env.items()}
    done = subprocess.run([sys.executable, "-m", "service.cli", "--model", str(committed_tiny_artifact), "--port",
                           str(free_port())], env={**os.environ, **env}, capture_output=True, text=True, cwd=REPO,
                          timeout=60)
    assert done.returncode == 2, done.stderr[-2000:]
    assert done.stderr.count("\n") == 1, done.stderr
    import re

    assert re.search(message, done.stderr), done.stderr


@pytest.mark.parametrize("which", ["https", "mtls"])
def test_container_health_check_speaks_https(request: pytest.FixtureRequest, which: str, server_id: Identity,
                                              pki: TestPKI) -> None:
    """docker/healthcheck.py with the server's own VANP_SSL_* environment passes against it (and fails over HTTP)."""
    served: Served = request.getfixturevalue(f"{which}_server")
    env = {**os.environ, "VANP_SSL_CERTFILE": str(server_id.cert), "VANP_SSL_KEYFILE": str(server_id.key)}
    if which == "mtls":
        env |= {"VANP_SSL_CA_CERTS": str(pki.ca), "VANP_SSL_CLIENT_CERT": "required"}
    script = [sys.executable, str(REPO / "docker" / "healthcheck.py"), "--port", str(served.port)]
    done = subprocess.run(script, env=env, capture_output=True, text=True, timeout=30)
    assert done.returncode == 0 and "HTTP 200" in done.stdout, done.stderr
    plain = {k: v for k, v in env.items() if not k.startswith("VANP_SSL_")}
    done = subprocess.run([*script, "--timeout", "3"], env=plain, capture_output=True, text=True, timeout=30)
    assert done.returncode == 1 and done.stderr.startswith("http://"), done.stderr


def test_grpc_port_speaks_tls_with_the_https_settings(committed_tiny_artifact: Path, server_id: Identity, pki: TestPKI,
                                                      tmp_path: Path) -> None:
    """With HTTPS on, the OIP gRPC port uses the same certificate and client-certificate rule: never plaintext."""
    pytest.importorskip("tritonclient.grpc")
    import tritonclient.grpc as grpcclient
    from tritonclient.utils import InferenceServerException

    grpc_port = free_port()
    env = {"VANP_SSL_CERTFILE": str(server_id.cert), "VANP_SSL_KEYFILE": str(server_id.key),
           "VANP_SSL_CA_CERTS": str(pki.ca), "VANP_SSL_CLIENT_CERT": "required", "VANP_GRPC_PORT": str(grpc_port)}
    robot = pki.issue("grpc-robot", "robot-r1")
    served = start(committed_tiny_artifact, tmp_path / "server.log", env, context(pki.ca, robot))
    url, auth = f"127.0.0.1:{grpc_port}", {"authorization": f"Bearer {TOKEN}"}
    try:
        good = grpcclient.InferenceServerClient(url, ssl=True, root_certificates=str(pki.ca),
                                                private_key=str(robot.key), certificate_chain=str(robot.cert))
        assert good.is_server_ready(headers=auth) and good.is_model_ready("vanp", headers=auth)
        good.close()
        refused = {
            "plaintext": grpcclient.InferenceServerClient(url),
            "no client certificate": grpcclient.InferenceServerClient(url, ssl=True, root_certificates=str(pki.ca)),
            "server not trusted": grpcclient.InferenceServerClient(
                url, ssl=True, root_certificates=str(pki.stranger_ca), private_key=str(robot.key),
                certificate_chain=str(robot.cert)),
        }
        for who, client in refused.items():
            with pytest.raises(InferenceServerException):
                client.is_server_live(headers=auth, client_timeout=10)
                pytest.fail(f"{who}: the gRPC port answered")
            client.close()
        assert served.proc.poll() is None
    finally:
        stop(served)
    assert "over TLS (client certificates: required)" in served.output()
