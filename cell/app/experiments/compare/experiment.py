"""The compare experiment run into a result folder: resumable, on any engine (`cell.app.engines`).

The folder holds protocol.json (checked on resume), trials.jsonl (appended trial by trial, so a
run killed part-way keeps what it finished), and at the end summary.json and trials.csv. Trials
are handed out trial-major, so a run stopped early still covers every part type. A trial that
fails twice on its worker (see `cell.app.engines`) is written as one `error` record per strategy.
"""

from __future__ import annotations

import csv
import json
import logging
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from cell.app.engines import Engine, LocalEngine, Task
from cell.app.experiments.compare.bench import init_worker, run_one
from cell.app.experiments.compare.protocol import (
    RESULTS_FILE,
    SUMMARY_FILE,
    Protocol,
    TrialRecord,
    TrialSpec,
    read_records,
    trial_specs,
)
from cell.app.experiments.compare.summary import summarise
from cell.base.errors import CellError

log = logging.getLogger(__name__)


def prepare_out(out_dir: Path, protocol: Protocol) -> list[TrialRecord]:
    """Create `out_dir` (protocol.json) or, if it holds the same protocol, return its finished
    trials so the run continues where it stopped."""
    out_dir.mkdir(parents=True, exist_ok=True)
    meta = out_dir / "protocol.json"
    if meta.exists():
        old = Protocol.from_json(json.loads(meta.read_text()))
        if old != protocol:
            raise CellError(f"{out_dir} holds results of another protocol ({old}); choose another --out")
    else:
        meta.write_text(json.dumps(protocol.to_json(), indent=2))
    return read_records(out_dir / RESULTS_FILE)


def error_records(spec: TrialSpec, protocol: Protocol, error: str) -> list[TrialRecord]:
    """What a trial that failed on its worker leaves in trials.jsonl: one record per strategy."""
    return [
        TrialRecord.of_trial(
            spec,
            strategy,
            outcome="error",
            failure="error",
            reason=error,
            last_stage="",
            cycle_s=0.0,
            wall_s=0.0,
            cpu_s=0.0,
            singulations=0,
            rough_grabs=0,
            fine_picks=0,
            placed_truth=-1,
        )
        for strategy in protocol.strategies
    ]


def run_experiment(
    protocol: Protocol,
    out_dir: Path,
    *,
    jobs: int = 1,
    engine: Engine | None = None,
    on_trial: Callable[[list[TrialRecord]], None] | None = None,
) -> list[TrialRecord]:
    """Run the trials not yet in `out_dir/trials.jsonl` on `engine` (default: `jobs` local
    processes), appending each trial's records as it finishes; returns every record of the protocol."""
    engine = engine or LocalEngine(jobs)
    records = prepare_out(out_dir, protocol)
    done = {f"{r.part}#{r.trial}" for r in records}
    todo = [s for s in trial_specs(protocol) if s.key not in done]
    with (out_dir / RESULTS_FILE).open("a", encoding="utf-8") as fh:
        for outcome in engine.run(Task(run_one, init_worker, (protocol.to_json(),)), todo):
            if outcome.ok:
                new = outcome.result
            else:
                log.error("trial %s failed: %s", outcome.spec.key, outcome.error)
                new = error_records(outcome.spec, protocol, outcome.error)
            for r in new:
                fh.write(json.dumps(r.to_json()) + "\n")
            fh.flush()
            records.extend(new)
            if on_trial is not None:
                on_trial(new)
    order = {s.key: i for i, s in enumerate(trial_specs(protocol))}
    strategies = {s: i for i, s in enumerate(protocol.strategies)}
    return sorted(records, key=lambda r: (order.get(f"{r.part}#{r.trial}", 0), strategies.get(r.strategy, 0)))


def save_outputs(
    records: Sequence[TrialRecord],
    protocol: Protocol,
    out_dir: Path,
    wall_s: float,
    *,
    command: str = "",
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """summary.json (with `extra` keys) and trials.csv (one row per strategy and trial) in
    `out_dir`; `wall_s` is added to the wall time of earlier invocations recorded there."""
    path = out_dir / SUMMARY_FILE
    earlier_s = float(json.loads(path.read_text()).get("wall_s", 0.0)) if path.exists() else 0.0
    summary = {**summarise(records, protocol, earlier_s + wall_s, command=command), **(extra or {})}
    path.write_text(json.dumps(summary, indent=2))
    write_csv(records, out_dir / "trials.csv")
    return summary


def write_csv(records: Iterable[TrialRecord], path: Path) -> None:
    rows = list(records)
    stages = sorted({s for r in rows for s in r.stage_s})
    base = [f for f in TrialRecord.__dataclass_fields__ if f not in ("stage_s",)]
    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow([*base, *(f"stage_s[{s}]" for s in stages)])
        for r in rows:
            row = asdict(r)
            cells = [" ".join(str(v) for v in row[f]) if isinstance(row[f], list) else row[f] for f in base]
            w.writerow([*cells, *(r.stage_s.get(s, 0.0) for s in stages)])
