"""``vanp-zenoh``: run the Zenoh node alone (``vanp-serve --zenoh`` runs it inside the HTTP process).

Flags follow zenoh-python's tools (``--mode``, ``-e/--connect``, ``-l/--listen``, ``-c/--config`` for a
Zenoh configuration file, ``--no-multicast-scouting``, ``--cfg KEY:VALUE``) plus vanp's own; every
flag has a ``VANP_`` / ``VANP_ZENOH_`` environment variable (flags win). ``--check`` asks whether a
node answers (exit 0) or not (exit 1), for container health checks. Bad arguments, a refused model
(missing, corrupt, unknown contract) or a bad Zenoh configuration exit 2 with one line. SIGHUP
reloads the model at ``--model`` (the old one serves until the new one is warm; a broken one is
refused and the old one keeps serving, as the health reply's ``last_reload`` says).
"""

from __future__ import annotations

import os

# Before numpy loads: the contract's crop/resize is a handful of small matmuls per frame, and
# OpenBLAS's default (one thread per core, spinning between calls) makes them ~8x more expensive in
# CPU on 2 cores while competing with onnxruntime's own threads. One BLAS thread is always faster here.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import logging  # noqa: E402
import signal  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

from pydantic import ValidationError  # noqa: E402

from export.contract import version_string  # noqa: E402

log = logging.getLogger("vanp.zenoh")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The node's flags (zenoh-python's vocabulary first)."""
    z = parser.add_argument_group("Zenoh session (as in zenoh-python's examples)")
    z.add_argument("--mode", "-m", choices=("peer", "client", "router"), help="session mode (default: peer) [VANP_ZENOH_MODE]")
    z.add_argument("--connect", "-e", action="append", metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/router:7447 (repeatable) [VANP_ZENOH_CONNECT]")
    z.add_argument("--listen", "-l", action="append", metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/0.0.0.0:7448 (repeatable) [VANP_ZENOH_LISTEN]")
    z.add_argument("--config", "-c", type=Path, metavar="FILE", help="Zenoh configuration file (JSON5/YAML) [VANP_ZENOH_CONFIG]")
    z.add_argument("--no-multicast-scouting", action="store_true", help="disable multicast scouting")
    z.add_argument("--cfg", action="append", metavar="KEY:VALUE",
                   help="extra Zenoh config entry, VALUE in JSON5, e.g. 'transport/shared_memory/enabled:false'")
    t = parser.add_argument_group("TLS and access control (docs/security.md)")
    t.add_argument("--tls-root-ca", type=Path, metavar="PEM",
                   help="CA certificate peers' certificates must chain to, for tls/ endpoints [VANP_ZENOH_TLS_ROOT_CA]")
    t.add_argument("--tls-cert", type=Path, metavar="PEM", help="this node's certificate [VANP_ZENOH_TLS_CERT]")
    t.add_argument("--tls-key", type=Path, metavar="PEM", help="its private key [VANP_ZENOH_TLS_KEY]")
    t.add_argument("--no-mtls", action="store_true",
                   help="tls/ listeners do not require a client certificate (default: they do) [VANP_ZENOH_TLS_MTLS]")
    t.add_argument("--acl", action="append", metavar="ROBOT=COMMON_NAME",
                   help="only the certificate with this common name may use <prefix>/ROBOT/** (repeatable; "
                        "default deny for everything else) [VANP_ZENOH_ACL]")
    t.add_argument("--acl-admin", action="append", metavar="COMMON_NAME",
                   help="certificate common name allowed every key (repeatable) [VANP_ZENOH_ACL_ADMINS]")
    t.add_argument("--print-zenoh-config", action="store_true",
                   help="print the Zenoh configuration these flags make (JSON; e.g. for a zenohd router) and exit")
    v = parser.add_argument_group("vanp")
    v.add_argument("--model", type=Path, help="artifact directory or policy.onnx [VANP_MODEL]")
    v.add_argument("--prefix", help="key prefix (default: vanp) [VANP_ZENOH_PREFIX]")
    v.add_argument("--robot", action="append", metavar="ID",
                   help="serve only this robot id (repeatable; default: any robot) [VANP_ZENOH_ROBOTS]")
    v.add_argument("--watchdog", type=float, metavar="SECONDS",
                   help="stream watchdog: no frame for this long -> stop trajectory (default: 1.0) [VANP_ZENOH_WATCHDOG_S]")
    v.add_argument("--stream-workers", type=int, metavar="N",
                   help="stream model threads whose encoder runs overlap (default: 2; 1 = one model thread) "
                        "[VANP_ZENOH_STREAM_WORKERS]")
    v.add_argument("--ros2", action="append", metavar="ROBOT=NAMESPACE",
                   help="ROS 2 interop through zenoh-bridge-ros2dds for ROBOT under NAMESPACE (repeatable) [VANP_ZENOH_ROS2]")
    v.add_argument("--ros2-transport", choices=("bridge", "rmw_zenoh"),
                   help="how ROS 2 robots reach the node: zenoh-bridge-ros2dds (default) or rmw_zenoh's own keys "
                        "[VANP_ZENOH_ROS2_TRANSPORT]")
    v.add_argument("--status-file", type=Path, metavar="FILE",
                   help="the node writes its id here; --check with the same file asks only that node "
                        "[VANP_ZENOH_STATUS_FILE]")
    v.add_argument("--providers", help="execution providers, e.g. cuda,cpu [VANP_PROVIDERS]")
    v.add_argument("--intra-op-threads", type=int, metavar="N", help="onnxruntime intra-op threads [VANP_INTRA_OP_THREADS]")
    v.add_argument("--log-level", help="critical|error|warning|info|debug [VANP_LOG_LEVEL]")
    c = parser.add_argument_group("health check")
    c.add_argument("--check", action="store_true", help="exit 0 if a vanp node answers under the prefix, else 1")
    c.add_argument("--timeout", type=float, default=5.0, metavar="SECONDS", help="--check: how long to wait (default: 5)")


def _zenoh_overrides(args: argparse.Namespace) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for flag, name in (("mode", "mode"), ("connect", "connect"), ("listen", "listen"), ("config", "config"),
                       ("cfg", "cfg"), ("prefix", "prefix"), ("robot", "robots"), ("watchdog", "watchdog_s"),
                       ("stream_workers", "stream_workers"),
                       ("ros2", "ros2"), ("ros2_transport", "ros2_transport"), ("status_file", "status_file"),
                       ("tls_root_ca", "tls_root_ca"), ("tls_cert", "tls_cert"), ("tls_key", "tls_key"), ("acl", "acl"),
                       ("acl_admin", "acl_admins")):
        value = getattr(args, flag)
        if value is not None:
            out[name] = value
    if args.no_multicast_scouting:
        out["multicast_scouting"] = False
    if args.no_mtls:
        out["tls_mtls"] = False
    return out


def _one_line(exc: ValidationError) -> str:
    err = exc.errors(include_url=False)[0]
    where = ".".join(str(p) for p in err.get("loc", ())) or "settings"
    return f"{where}: {str(err.get('msg', 'invalid value')).removeprefix('Value error, ')}"


def _settings(args: argparse.Namespace) -> tuple[Any, Any]:
    from service.settings import Settings
    from service.zenoh_settings import ZenohSettings

    overrides: dict[str, Any] = {}
    if args.model is not None:
        overrides["model"] = args.model
    if args.providers is not None:
        overrides["providers"] = args.providers
    if args.intra_op_threads is not None:
        overrides["intra_op_threads"] = args.intra_op_threads
    if args.log_level is not None:
        overrides["log_level"] = args.log_level
    # Flags are init arguments, which pydantic-settings puts above the environment; same validators.
    return Settings(**overrides), ZenohSettings(**_zenoh_overrides(args))


def _wait_for_model(path: Path, wait_s: float) -> None:
    deadline = time.monotonic() + wait_s
    while not (path.is_file() or (path / "policy.onnx").is_file()) and time.monotonic() < deadline:
        time.sleep(0.5)


def run(args: argparse.Namespace) -> int:
    """Serve (or ``--check``) per parsed arguments; returns the exit code."""
    try:
        settings, zs = _settings(args)
    except (ValidationError, ValueError) as exc:
        msg = _one_line(exc) if isinstance(exc, ValidationError) else str(exc)
        print(f"vanp-zenoh: {msg}", file=sys.stderr)
        return 2
    if zs.ros2 and importlib.util.find_spec("rosbags") is None:
        print("vanp-zenoh: --ros2 needs the ros2 extra (rosbags, for CDR): pip install 'vanp[ros2]'", file=sys.stderr)
        return 2
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from service.zenoh_node import NodeError, check, run_node

    if args.print_zenoh_config:
        from service.zenoh_session import zenoh_config

        try:
            print(str(zenoh_config(zs)))
        except NodeError as exc:
            print(f"vanp-zenoh: {exc}", file=sys.stderr)
            return 2
        return 0
    if args.check:
        ok, line = check(zs, args.timeout)
        print(line if ok else f"vanp-zenoh --check: {line}", file=sys.stdout if ok else sys.stderr)
        return 0 if ok else 1

    from service.errors import ModelLoadError
    from service.reload import PredictorSlot, build_predictor
    from service.zenoh_node import zenoh_config

    try:
        zenoh_config(zs)  # refuse a bad Zenoh configuration before spending time on the model
    except NodeError as exc:
        print(f"vanp-zenoh: {exc}", file=sys.stderr)
        return 2
    _wait_for_model(settings.model, settings.model_wait_s)
    try:  # a broken model at start: exit 2 with one line (a supervisor shows it; robots see no node)
        slot = PredictorSlot(build_predictor(settings.model, settings))
    except ModelLoadError as exc:
        print(f"vanp-zenoh: {exc}", file=sys.stderr)
        return 2
    stop, reload = threading.Event(), threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        log.info("signal %d: shutting down", signum)
        stop.set()

    def on_hup(signum: int, _frame: Any) -> None:
        log.info("SIGHUP: reloading the model at %s", settings.model)
        reload.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    if hasattr(signal, "SIGHUP"):
        signal.signal(signal.SIGHUP, on_hup)
    try:
        return run_node(slot, zs, settings, stop, reload)
    except NodeError as exc:
        print(f"vanp-zenoh: {exc}", file=sys.stderr)
        return 2
    finally:
        slot.close()


def main(argv: list[str] | None = None) -> int:
    """Console entry point ``vanp-zenoh``."""
    parser = argparse.ArgumentParser(
        prog="vanp-zenoh",
        description="Serve a vanp model on Zenoh: <prefix>/<robot>/{predict,observation,camera,goal} -> trajectory.",
    )
    add_arguments(parser)
    parser.add_argument("--version", action="version", version=version_string("vanp-zenoh"))
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
