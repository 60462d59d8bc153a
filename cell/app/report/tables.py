"""The compare results as tables and sentences: Table II beside the paper, targets, wall time,
per part, per stage, failures, and where the two-stage cell falls short.

Each function reads the summaries `load_compare` made and returns a `Table` (or sentences), so
the same figures can be rendered into Markdown and HTML alike.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from cell.app.experiments.compare import (
    PAPER_TABLE_II,
    TARGET_CYCLE_S,
    TARGET_PICKS_PER_HOUR,
    TARGET_SUCCESS_RATE,
)
from cell.app.report.document import Table
from cell.app.report.formats import num, pct
from cell.app.report.inputs import CompareResult


def table_ii(results: Sequence[CompareResult]) -> Table:
    """The paper's Table II beside the sim figures at each speed."""
    header = [""]
    cols: list[dict[str, Any] | None] = []
    for s in ("two-stage", "one-stage"):
        header.append(f"{s} — paper ({PAPER_TABLE_II['speed']:.0%})")
        cols.append(None)
        for res in results:
            if s in res.summary:
                header.append(f"{s} — sim ({res.label})")
                cols.append(res.summary[s])
    strategies_of = [h.split(" — ")[0] for h in header[1:]]

    def row(label: str, key: str, fmt: Any) -> list[str]:
        cells = [label]
        for strat, col in zip(strategies_of, cols, strict=True):
            value = PAPER_TABLE_II[strat].get(key) if col is None else col.get(key)  # type: ignore[union-attr]
            cells.append(fmt(value) if value is not None else "—")
        return cells

    return Table(
        header,
        [
            row("success rate", "success_rate", pct),
            row("time cost per cycle (s)", "mean_cycle_s", lambda v: f"{v:.1f}"),
            row("picks per hour", "picks_per_hour", lambda v: f"{v:.0f}"),
            row("the tree's belief ≠ truth", "belief_disagreement_rate", pct),
            row("trials", "trials", str),
        ],
    )


def targets_table(results: Sequence[CompareResult]) -> Table:
    rows = []
    for res in results:
        two = res.summary.get("two-stage")
        if two is None:
            continue
        speed = res.label
        ok = two["success_rate"] >= TARGET_SUCCESS_RATE
        rows.append(
            [
                f"two-stage success ({speed})",
                f"≥ {pct(TARGET_SUCCESS_RATE)}",
                pct(two["success_rate"]),
                _met(ok),
            ]
        )
        target = TARGET_CYCLE_S.get(round(res.speed, 2))
        if target is not None:
            ok = two["mean_cycle_s"] <= target
            rows.append(
                [f"two-stage cycle ({speed})", f"≤ {target:.0f} s", f"{two['mean_cycle_s']:.1f} s", _met(ok)]
            )
        if round(res.speed, 2) == 1.0:
            ok = two["picks_per_hour"] >= TARGET_PICKS_PER_HOUR
            rows.append(
                [
                    f"two-stage picks per hour ({speed})",
                    f"≥ {TARGET_PICKS_PER_HOUR:.0f}",
                    f"{two['picks_per_hour']:.1f}",  # .1f: a rate just below the target must not show it
                    _met(ok),
                ]
            )
    return Table(["target", "goal", "measured", ""], rows)


def wall_table(results: Sequence[CompareResult]) -> Table:
    """Wall time of each run beside the CPU its cycles used: on a shared machine the ratio shows
    the load, and Σ CPU / jobs what the run would take on free cores."""
    rows = []
    for res in results:
        recs = res.records
        wall = sum(r.wall_s for r in recs)
        cpu = sum(r.cpu_s for r in recs)
        n = len(recs)
        rows.append(
            [
                res.label,
                str(n),
                f"{res.summary['wall_s']:.0f}",
                f"{wall / n:.1f}" if n else "—",
                f"{cpu / n:.1f}" if n else "—",
                f"{wall / cpu:.1f}" if cpu > 0 else "—",
                f"{cpu / 2:.0f}",
            ]
        )
    header = [
        "run",
        "cycles",
        "wall (s)",
        "wall per cycle (s)",
        "CPU per cycle (s)",
        "wall / CPU",
        "Σ CPU / 2 cores (s)",
    ]
    return Table(header, rows)


def _met(ok: bool) -> str:
    return "met" if ok else "**not met**"


def per_part_table(res: CompareResult) -> Table:
    header = ["part", "trials"]
    for s in res.strategies:
        header += [f"{s} success", f"{s} cycle (s)"]
    header += ["parts / rough grab", "empty rough grabs", "singulations / cycle"]
    rows = []
    two = res.summary.get("two-stage", {}).get("per_part", {})
    for part in res.summary["protocol"]["parts"]:
        row = [part, str(res.summary[res.strategies[0]]["per_part"][part]["trials"])]
        for s in res.strategies:
            e = res.summary[s]["per_part"][part]
            row += [pct(e["success_rate"]), num(e["mean_cycle_s"])] if e["trials"] else ["—", "—"]
        e2 = two.get(part)
        row += (
            [
                num(e2["parts_per_rough_grab"], ".2f"),
                str(e2["empty_rough_grabs"]),
                num(e2["mean_singulations"], ".2f"),
            ]
            if e2 and e2["trials"]
            else ["—", "—", "—"]
        )
        rows.append(row)
    return Table(header, rows)


def stage_table(res: CompareResult) -> Table:
    stages = sorted(
        {k for s in res.strategies for k in res.summary[s]["mean_stage_s"]},
        key=lambda k: -max(res.summary[s]["mean_stage_s"].get(k, 0.0) for s in res.strategies),
    )
    rows = []
    for stage in stages:
        row = [stage]
        for s in res.strategies:
            st = res.summary[s]["mean_stage_s"]
            total = sum(st.values()) or 1.0
            v = st.get(stage, 0.0)
            row.append(f"{v:.2f} ({100 * v / total:.0f} %)")
        rows.append(row)
    return Table(["stage", *(f"{s}: mean sim s (share)" for s in res.strategies)], rows)


def failure_table(res: CompareResult) -> Table:
    rows = []
    for s in res.strategies:
        for text, n in res.summary[s]["failure_reasons"].items():
            rows.append([s, text, str(n)])
    return Table(
        ["strategy", "failure (category, where: reason)", "trials"], rows or [["—", "no failures", "0"]]
    )


def shortfalls(res: CompareResult) -> list[str]:
    """Sentences naming where the two-stage cell misses a target: the stages that take the time
    and the stages / reasons that lose the parts."""
    two = res.summary.get("two-stage")
    if two is None:
        return []
    speed = res.label
    lines = []
    target = TARGET_CYCLE_S.get(round(res.speed, 2))
    slow = target is not None and two["mean_cycle_s"] > target
    few = round(res.speed, 2) == 1.0 and two["picks_per_hour"] < TARGET_PICKS_PER_HOUR
    if slow or few:
        st = two["mean_stage_s"]
        total = sum(st.values()) or 1.0
        top = sorted(st.items(), key=lambda kv: -kv[1])[:3]
        spent = ", ".join(f"{k} {v:.1f} s ({100 * v / total:.0f} %)" for k, v in top)
        what = []
        if slow:
            what.append(f"the mean cycle is {two['mean_cycle_s']:.1f} s against ≤ {target:.0f} s")
        if few:
            what.append(f"{two['picks_per_hour']:.1f} picks/h against ≥ {TARGET_PICKS_PER_HOUR:.0f}")
        lines.append(
            f"**Time ({speed})**: {' and '.join(what)}. The stages that take it: {spent}; "
            f"{two['mean_rough_grabs']:.2f} rough grabs and {two['mean_singulations']:.2f} singulations "
            "per cycle."
        )
    if two["success_rate"] < TARGET_SUCCESS_RATE:
        lost = two["trials"] - two["successes"]
        reasons = "; ".join(f"{n}× {text}" for text, n in two["failure_reasons"].items())
        tried = [(p, e) for p, e in two["per_part"].items() if e["trials"]]
        worst = sorted(tried, key=lambda kv: kv[1]["success_rate"])[:3]
        parts = ", ".join(f"{p} {pct(e['success_rate'])}" for p, e in worst if e["success_rate"] < 1.0)
        lines.append(
            f"**Parts ({speed})**: success {pct(two['success_rate'])} "
            f"against ≥ {pct(TARGET_SUCCESS_RATE)}: "
            f"{lost} of {two['trials']} cycles failed — {reasons}."
            + (f" Weakest part types: {parts}." if parts else "")
        )
    return lines
