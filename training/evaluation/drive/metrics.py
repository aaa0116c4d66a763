"""Closed-loop metrics: per-goal records -> per-world values -> means over worlds with 95 % CIs.

Per world (one run):

- ``success``: reached / scored goals (scored: reached, timed out, failed; censored goals are not scored);
- ``collision_goals``: share of scored goals during which the robot touched anything (a blocked substep);
- ``stalled_goals``: share of scored goals that failed with the robot in contact for at least
  :data:`STALL_SHARE` of their ticks — pressed against something until the goal ran out, the way a policy
  that does not see what it is pushing against fails;
- ``collisions_per_100m``: contact events (runs of consecutive contact ticks) per 100 m driven;
- ``min_ped_clearance_m``: the smallest gap between the robot's and any pedestrian's disc (negative: overlap);
- ``time_vs_expert`` / ``path_vs_expert``: mean ratio to the expert's time / path length on the *same*
  goals — goals both reached, starting where the expert started (the first goal, or one whose
  predecessor the driver also reached);
- ``missed_slots``: share of due slots without an answer; ``stale_stops``: watchdog stops received;
- ``contact_by`` / ``stalled_by``: the scored goals' contact ticks per kind of thing touched (the wall, an
  obstacle on the planner's map, an unmapped one, a pedestrian: ``training.world.env.CONTACT_KINDS``), and
  the stalled goals per the kind they touched most — summed over worlds (:func:`contact_table`), to tell a
  model that does not see from a local goal that cuts a mapped corner.

Over worlds: the mean and a Student-t 95 % interval (worlds are the independent units), clipped to the
metric's range (shares [0, 1], counts and ratios >= 0); a metric a world cannot have, such as a ratio without comparable goals, leaves that world out
of its mean (the table then says over how many worlds, ``n=``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from training.evaluation.drive.goals import CENSORED, REACHED
from training.evaluation.drive.harness import RunLog
from training.world.env import CONTACT_KINDS
from training.world.robot import LOG_HZ

METRICS: tuple[tuple[str, str, str], ...] = (
    # key, column title, format
    ("success", "success / goal", "pct"),
    ("collision_goals", "goals with a collision", "pct"),
    ("stalled_goals", "failed pressed against something", "pct"),
    ("collisions_per_100m", "collisions / 100 m", "num"),
    ("min_ped_clearance_m", "min ped. clearance (m)", "num"),
    ("time_vs_expert", "time × expert", "num"),
    ("path_vs_expert", "path × expert", "num"),
    ("missed_slots", "missed slots", "pct"),
    ("stale_stops", "stale stops", "num"),
)


#: A failed goal whose ticks were in contact at least this often counts as stalled.
STALL_SHARE = 0.5

#: Ranges the CIs are clipped to (shares: [0, 1]; counts and ratios: >= 0); clearance can be negative (overlap).
BOUNDS: dict[str, tuple[float, float] | None] = {"min_ped_clearance_m": None}


def world_metrics(log: RunLog, expert: RunLog | None) -> dict[str, Any]:
    """The per-world values of one run (``expert``: the reference run of the same world, for the ratios)."""
    scored = [g for g in log.goals if g.outcome != CENSORED]
    n = len(scored)
    distance = float(sum(g.path_m for g in log.goals))
    events = int(sum(g.collisions for g in log.goals))
    out: dict[str, Any] = {
        "seed": log.seed,
        "goals": n,
        "reached": sum(g.outcome == REACHED for g in scored),
        "success": (sum(g.outcome == REACHED for g in scored) / n) if n else math.nan,
        "collision_goals": (sum(g.contact_ticks > 0 for g in scored) / n) if n else math.nan,
        "stalled_goals": (sum(_stalled(g) for g in scored) / n) if n else math.nan,
        "collisions": events,
        "distance_m": round(distance, 3),
        "collisions_per_100m": 100.0 * events / distance if distance > 1.0 else math.nan,
        "min_ped_clearance_m": float(np.min(log.min_ped_clearance)) if len(log.min_ped_clearance) and
        np.isfinite(np.min(log.min_ped_clearance)) else math.nan,
        "missed_slots": log.missed / log.slots if log.slots else (0.0 if log.driver == "expert" else math.nan),
        "stale_stops": float(log.stale),
        "time_vs_expert": math.nan,
        "path_vs_expert": math.nan,
        "contact_by": {k: int(sum(g.contact_by.get(k, 0) for g in scored)) for k in CONTACT_KINDS},
        "stalled_by": {k: sum(_stalled(g) and _main_contact(g) == k for g in scored) for k in CONTACT_KINDS},
    }  # fmt: skip
    if expert is not None and log is not expert:
        ref = {g.index: g for g in expert.goals if g.outcome == REACHED}
        by_index = {g.index: g for g in log.goals}
        times, paths = [], []
        for g in scored:
            e = ref.get(g.index)
            prev = by_index.get(g.index - 1)
            same_start = g.index == 0 or (prev is not None and prev.outcome == REACHED)
            if g.outcome == REACHED and e is not None and same_start and e.seconds and e.path_m > 0.1:
                times.append((g.seconds or 0.0) / e.seconds)
                paths.append(g.path_m / e.path_m)
        if times:
            out["time_vs_expert"], out["path_vs_expert"] = float(np.mean(times)), float(np.mean(paths))
        out["comparable_goals"] = len(times)
    elif expert is not None:
        out["time_vs_expert"] = out["path_vs_expert"] = 1.0
    return out


def _stalled(goal: Any) -> bool:
    ticks = (goal.seconds or 0.0) * LOG_HZ
    return goal.outcome != REACHED and ticks > 0 and goal.contact_ticks >= STALL_SHARE * ticks


def _main_contact(goal: Any) -> str | None:
    """The kind a goal touched on most of its contact ticks (ties: the first in CONTACT_KINDS)."""
    by = goal.contact_by
    return max(CONTACT_KINDS, key=lambda k: (by.get(k, 0), -CONTACT_KINDS.index(k))) if by else None


def mean_ci(values: Sequence[float], level: float = 0.95, bounds: tuple[float, float] | None = None) -> dict[str, float | int]:
    """Mean and Student-t interval of the finite values (``n`` of them); half-width 0 for one value.

    ``bounds``: the metric's range (a share: (0, 1)); the interval is clipped to it.
    """
    from scipy import stats

    x = np.asarray([v for v in values if v is not None and np.isfinite(v)], np.float64)
    n = len(x)
    if n == 0:
        return {"mean": math.nan, "lo": math.nan, "hi": math.nan, "n": 0}
    m = float(x.mean())
    if n == 1:
        return {"mean": m, "lo": m, "hi": m, "n": 1}
    half = float(stats.t.ppf(0.5 + level / 2, n - 1) * x.std(ddof=1) / math.sqrt(n))
    lo, hi = m - half, m + half
    if bounds is not None:
        lo, hi = max(lo, bounds[0]), min(hi, bounds[1])
    return {"mean": m, "lo": lo, "hi": hi, "n": n}


def aggregate(per_world: list[dict[str, Any]]) -> dict[str, Any]:
    """Per-world values of one driver -> {metric: mean_ci} plus totals."""
    out: dict[str, Any] = {key: mean_ci([w[key] for w in per_world], bounds=BOUNDS.get(key, (0.0, 1.0) if kind == "pct"
                                                                             else (0.0, math.inf)))
                           for key, _, kind in METRICS}
    out["worlds"] = len(per_world)
    out["goals"] = int(sum(w["goals"] for w in per_world))
    out["reached"] = int(sum(w["reached"] for w in per_world))
    out["distance_m"] = round(float(sum(w["distance_m"] for w in per_world)), 1)
    for key in ("contact_by", "stalled_by"):
        out[key] = {k: int(sum(w[key][k] for w in per_world)) for k in CONTACT_KINDS}
    return out


def _fmt(stat: dict[str, float | int], kind: str, worlds: int) -> str:
    m, lo, hi = stat["mean"], stat["lo"], stat["hi"]
    if not np.isfinite(m):
        return "–"
    few = f" (n={stat['n']})" if stat["n"] < worlds else ""  # worlds that have the metric, when not all
    if kind == "pct":
        return f"{100 * m:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}]{few}"
    return f"{m:.2f} [{lo:.2f}, {hi:.2f}]{few}"


def markdown_table(rows: dict[str, dict[str, Any]], notes: dict[str, str] | None = None) -> str:
    """One row per driver: every metric as ``mean [95 % CI]`` over worlds, plus goals reached / scored."""
    cols = ["driver", *[title for _, title, _ in METRICS], "goals reached / scored"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for name, agg in rows.items():
        label = name + (f" ({notes[name]})" if notes and name in notes else "")
        cells = [label, *[_fmt(agg[key], kind, agg["worlds"]) for key, _, kind in METRICS], f"{agg['reached']} / {agg['goals']}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _per_100m(ticks: int, metres: float) -> str:
    return f"{100.0 * ticks / metres:.0f}" if metres > 1.0 else "–"


def contact_table(rows: dict[str, dict[str, Any]]) -> str:
    """One row per driver that touched anything: its contact ticks by what was touched (share of all its contact
    ticks and ticks per 100 m driven, summed over worlds) and its stalled goals by what they were pressed against."""
    cols = ["driver", "contact ticks", *[f"{k}: share (per 100 m)" for k in CONTACT_KINDS],
            "stalled goals: " + " / ".join(CONTACT_KINDS)]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for name, agg in rows.items():
        by, total, metres = agg["contact_by"], sum(agg["contact_by"].values()), agg["distance_m"]
        if total == 0:
            continue
        stalled = agg["stalled_by"]
        cells = [name, str(total), *[f"{100 * by[k] / total:.0f} % ({_per_100m(by[k], metres)})" for k in CONTACT_KINDS],
                 " / ".join(str(stalled[k]) for k in CONTACT_KINDS)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n" if len(lines) > 2 else ""
