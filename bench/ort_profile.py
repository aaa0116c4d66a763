"""Where an ONNX graph's time goes: onnxruntime's per-node profile, summed over runs, slowest first.

Usage: ``python bench/ort_profile.py MODEL.onnx [--runs N] [--threads T] [--batch B] [--top K] [--match S ...] [--by-op]``.
Inputs are made from the graph's own signature (uint8 inputs random 0..255, float inputs standard
normal, dynamic dimensions = ``--batch``), so any exported ``policy.onnx`` / ``encoder.onnx`` /
``policy.int8.onnx`` works. ``--match`` keeps only nodes whose op or name contains one of the strings; ``--by-op`` sums the
nodes of each op type (after ``--match``), so two graphs' time can be compared op type by op type.
This is how the int8 normalization slowdown in docs/benchmarks.md (export) was found.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from collections import defaultdict
from pathlib import Path

import numpy as np

_DTYPES = {"tensor(uint8)": np.uint8, "tensor(float)": np.float32, "tensor(int64)": np.int64}


def _inputs(sess: object, batch: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    feeds = {}
    for inp in sess.get_inputs():  # type: ignore[attr-defined]
        shape = [d if isinstance(d, int) and d > 0 else batch for d in inp.shape]
        dtype = _DTYPES.get(inp.type)
        if dtype is None:
            raise SystemExit(f"ort_profile: input {inp.name} has type {inp.type}; only uint8/float/int64 inputs are made")
        if dtype is np.uint8:
            feeds[inp.name] = rng.integers(0, 256, shape, dtype=np.uint8)
        elif dtype is np.int64:
            feeds[inp.name] = np.zeros(shape, np.int64)
        else:
            feeds[inp.name] = rng.standard_normal(shape).astype(np.float32)
    return feeds


def profile(model: Path, runs: int, threads: int, batch: int) -> list[tuple[str, str, float]]:
    """(op type, node name, ms per run) for every node, slowest first."""
    import onnxruntime as ort

    with tempfile.TemporaryDirectory(prefix="ort-profile-") as tmp:
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        so.enable_profiling = True
        so.profile_file_prefix = os.path.join(tmp, "profile")
        sess = ort.InferenceSession(str(model), so, providers=["CPUExecutionProvider"])
        feeds = _inputs(sess, batch)
        sess.run(None, feeds)  # first run allocates; it is in the profile too, averaged away by --runs
        for _ in range(runs):
            sess.run(None, feeds)
        events = json.loads(Path(sess.end_profiling()).read_text())
    total: dict[tuple[str, str], float] = defaultdict(float)
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            total[(e["args"].get("op_name", "?"), e["name"].removesuffix("_kernel_time"))] += e["dur"]
    rows = [(op, name, us / (runs + 1) / 1e3) for (op, name), us in total.items()]
    return sorted(rows, key=lambda r: -r[2])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench/ort_profile.py", description=__doc__.splitlines()[0])
    ap.add_argument("model", type=Path)
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--top", type=int, default=15)
    ap.add_argument("--match", nargs="*", default=[], help="keep nodes whose op or name contains one of these")
    ap.add_argument("--by-op", action="store_true", help="sum the nodes of each op type (one row per op type)")
    args = ap.parse_args(argv)
    if not args.model.is_file():
        print(f"bench/ort_profile.py: error: no ONNX file at {args.model}", file=sys.stderr)
        return 2
    rows = profile(args.model, args.runs, args.threads, args.batch)
    total = sum(r[2] for r in rows)
    if args.match:
        rows = [r for r in rows if any(m in r[0] or m in r[1] for m in args.match)]
    if args.by_op:
        per_op: dict[str, list[float]] = defaultdict(lambda: [0.0, 0.0])
        for op, _, ms in rows:
            per_op[op][0] += ms
            per_op[op][1] += 1
        rows = sorted(((op, f"{int(n)} node(s), {100 * ms / total:.1f} %", ms) for op, (ms, n) in per_op.items()),
                      key=lambda r: -r[2])
    print(f"{args.model}: {total:.3f} ms of node time per run ({args.runs} runs, {args.threads} thread(s), batch {args.batch})")
    for op, name, ms in rows[: args.top]:
        print(f"{ms:8.3f} ms  {op:22s} {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
