"""The Table II figures of a set of compare records, per strategy and per part, and the targets.

Summaries are computed from the records alone (never kept up to date incrementally), so the
report can summarise an unfinished run's trials.jsonl exactly as the run itself would have.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from cell.app.experiments.compare.protocol import (
    PAPER_TABLE_II,
    TARGET_CYCLE_S,
    TARGET_PICKS_PER_HOUR,
    TARGET_SUCCESS_RATE,
    Protocol,
    TrialRecord,
    reason_pattern,
)


def _mean(values: Iterable[float]) -> float | None:
    vals = list(values)
    return float(np.mean(vals)) if vals else None


def aggregate(records: Sequence[TrialRecord]) -> dict[str, Any]:
    """Table II figures of one group of records (one strategy, or one strategy and part).

    `picks_per_hour` is successes per hour of cycle time (3600 × successes / Σ cycle_s), as
    `RunSummary` counts it; `mean_cycle_s` is over every trial, failed ones included."""
    n = len(records)
    good = [r for r in records if r.success]
    total_s = sum(r.cycle_s for r in records)
    held = [h for r in records for h in r.held_per_grab]
    landed = [k for r in records for k in r.landed_per_grab]
    failures: dict[str, int] = {}
    reasons: dict[str, int] = {}
    for r in records:
        if not r.success:
            failures[r.failure] = failures.get(r.failure, 0) + 1
            text = f"{r.failure}, {r.failed_at}" + (f": {reason_pattern(r.reason)}" if r.reason else "")
            reasons[text] = reasons.get(text, 0) + 1
    stages = sorted({s for r in records for s in r.stage_s})
    judged = [r for r in records if r.believed]  # older results did not record the belief
    return {
        "trials": n,
        "successes": len(good),
        "success_rate": len(good) / n if n else 0.0,
        "mean_cycle_s": _mean(r.cycle_s for r in records) or 0.0,
        "mean_success_cycle_s": _mean(r.cycle_s for r in good),
        "picks_per_hour": 3600.0 * len(good) / total_s if total_s > 0 else 0.0,
        "mean_singulations": _mean(r.singulations for r in records) or 0.0,
        "mean_rough_grabs": _mean(r.rough_grabs for r in records) or 0.0,
        "parts_per_rough_grab": _mean(landed),
        "held_per_rough_grab": _mean(held),
        "empty_rough_grabs": sum(k == 0 for k in landed),
        "mean_stage_s": {s: float(np.mean([r.stage_s.get(s, 0.0) for r in records])) for s in stages},
        "failures": dict(sorted(failures.items(), key=lambda kv: -kv[1])),
        # the tree's own verdict (its cameras only) against the truth's, over the trials that have it
        "belief_disagreements": sum(r.belief_disagrees for r in judged),
        "belief_disagreement_rate": (
            sum(r.belief_disagrees for r in judged) / len(judged) if judged else None
        ),
        "failure_reasons": dict(sorted(reasons.items(), key=lambda kv: -kv[1])),
        "mean_wall_s": _mean(r.wall_s for r in records) or 0.0,
        "mean_cpu_s": _mean(r.cpu_s for r in records) or 0.0,
    }


def summarise(
    records: Sequence[TrialRecord], protocol: Protocol, wall_s: float, *, command: str = ""
) -> dict[str, Any]:
    """`{strategy: {success_rate, mean_cycle_s, picks_per_hour, per_part: {...}, ...}}` plus the
    protocol, the command, wall time (of every invocation that added trials, summed), the paper's
    Table II and the targets with met / not met for the two-stage cell."""
    summary: dict[str, Any] = {}
    for strategy in protocol.strategies:
        mine = [r for r in records if r.strategy == strategy]
        entry = aggregate(mine)
        entry["per_part"] = {p: aggregate([r for r in mine if r.part == p]) for p in protocol.parts}
        entry["rough_estimator"] = sorted({r.rough_estimator for r in mine if r.rough_estimator})
        summary[strategy] = entry
    summary["protocol"] = protocol.to_json()
    summary["command"] = command
    summary["wall_s"] = round(wall_s, 1)
    summary["cycles"] = len(records)
    summary["paper_table_ii"] = PAPER_TABLE_II
    summary["targets"] = targets(summary, protocol)
    return summary


def targets(summary: dict[str, Any], protocol: Protocol) -> dict[str, Any]:
    """The targets for the two-stage cell at this speed (`TARGET_*`), and whether they are met."""
    two = summary.get("two-stage")
    if two is None:
        return {}
    cycle_target = TARGET_CYCLE_S.get(round(protocol.speed, 2))
    out: dict[str, Any] = {
        "success_rate": {"target": TARGET_SUCCESS_RATE, "value": two["success_rate"]},
        "picks_per_hour": {"target": TARGET_PICKS_PER_HOUR, "value": two["picks_per_hour"]},
    }
    out["success_rate"]["met"] = two["success_rate"] >= TARGET_SUCCESS_RATE
    out["picks_per_hour"]["met"] = two["picks_per_hour"] >= TARGET_PICKS_PER_HOUR
    if cycle_target is not None:
        out["mean_cycle_s"] = {
            "target": cycle_target,
            "value": two["mean_cycle_s"],
            "met": two["mean_cycle_s"] <= cycle_target,
        }
    return out
