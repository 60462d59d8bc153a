"""The report assembled: its sections in order, from the inputs found, and the files written.

The compare runs come first (protocol, Table II, targets, shortfalls, figures, wall time, then
per-run detail); singulation and density sections follow when their folders were found. Every
figure's caption names the commands that made it, so a report can be traced to its runs.
"""

from __future__ import annotations

from pathlib import Path

from cell.app.environment import RESULT_PACKAGES
from cell.app.report.document import Block, Figure, Heading, Para, Table, render_html, render_markdown
from cell.app.report.figures import cycle_figure, rough_grab_figure, shrink_png, stage_figure, success_figure
from cell.app.report.formats import num, pct
from cell.app.report.inputs import CompareResult, Inputs, density_json, read_json, stored_environment
from cell.app.report.tables import (
    failure_table,
    per_part_table,
    shortfalls,
    stage_table,
    table_ii,
    targets_table,
    wall_table,
)

COUNT_ERROR_COLUMNS = ("relative count error", "network alone")


def _density_blocks(path: Path) -> list[Block]:
    jpath = density_json(path)
    assert jpath is not None
    data = read_json(jpath) or {}
    rows = []
    for part, s in data["per_part"].items():
        tag = "seen" if s.get("seen_in_training") else "unseen"
        rows.append(
            [
                part,
                tag,
                str(s.get("scenes", "")),
                num(s.get("density_mse"), ".4f"),
                num(s.get("count_mae"), ".1f"),
                pct(s.get("relative_count_error")),
                pct(s.get("relative_count_error_network")) if s.get("calibrated") else "—",
            ]
        )
    blocks: list[Block] = [
        Heading("Density estimation (Table I in simulation)"),
        Para(
            f"From `{jpath}` (`cell eval density --json`; model `{data.get('model', '?')}`, "
            f"scenes `{data.get('data', '?')}`). The paper's Table I reports MSE 0.08–0.19 on real images; "
            f"the MSE here is on the density × {data.get('density_scale', '?')}, so the scales differ."
            " The counts are after each part's count calibration (`cell calibrate density`) where the"
            " model holds one; *network alone* is the error without it."
        ),
        Table(["part", "in training", "scenes", "density MSE", "count MAE", *COUNT_ERROR_COLUMNS], rows),
    ]
    folder = jpath.parent
    figure = data.get("figure")
    pngs = [Path(figure)] if figure and Path(figure).exists() else sorted(folder.glob("*.png"))
    if pngs:
        blocks.append(
            Figure(
                "density_eval.png",
                shrink_png(pngs[0].read_bytes()),
                f"Density predictions, from `{pngs[0]}` (`cell eval density`).",
            )
        )
    return blocks


def _singulation_blocks(path: Path) -> list[Block]:
    """Fig. 7: mean actions per sensing mode, method and size, Algorithm 1 against the baseline
    per mode, how perception's looks compared with the truth, and the plot (a panel per mode)."""
    from cell.app.experiments.singulation import MODE_TITLES, PERCEPTION, PERCEPTION_COUNTS, mode_summaries

    modes = mode_summaries(read_json(path / "summary.json") or {})
    sizes = sorted({k for ms in modes.values() for m in ms["mean_actions"].values() for k in m}, key=int)
    rows = [
        [MODE_TITLES[mode], m, *(num(mean.get(k), ".1f") for k in sizes)]
        for mode, ms in modes.items()
        for m, mean in ms["mean_actions"].items()
    ]
    runs = "; ".join(
        f"{MODE_TITLES[mode]}: {ms.get('trials', '?')} trials, wall {ms.get('wall_s', '?')} s"
        for mode, ms in modes.items()
    )
    blocks: list[Block] = [
        Heading("Singulation (Fig. 7 in simulation)"),
        Para(
            f"From `{path}` (`cell experiment singulation`; {runs}). *Ground truth* plans from the"
            " true footprints; *perception* (`--perception`) from the tray camera's frames through the"
            " cell's registration, segmentation and grasp check, with the ground truth only scoring:"
            " *miscounted* looks saw another number of parts than lay on the tray, *unsingulated picks*"
            " were of a part the ground truth found no grasp for, *missed grasps* are looks that found"
            " none although the ground truth had one."
        ),
        Table(["sensing", "method", *(f"{k} items" for k in sizes)], rows),
    ]
    ratios = []
    for mode, ms in modes.items():
        t = ms.get("targets") or {}
        if t:
            below = [k for k, ok in t["a1_below_baseline"].items() if not ok]
            where = "below it at every size" if not below else f"not below it at {', '.join(below)} items"
            ratios.append(f"{MODE_TITLES[mode]} {t['a1_over_baseline_mean_ratio']:.2f}× ({where})")
    if ratios:
        ratio_text = "; ".join(ratios)
        blocks.append(Para(f"Algorithm 1's actions over the baseline's (target ≤ 0.7×): {ratio_text}."))
    scoring = (modes.get(PERCEPTION) or {}).get("perception_scoring")
    if scoring:
        header = ["method (perception)", "looks", "miscounted", "unsingulated picks", "missed grasps"]
        counts = [[m, *(str(c[k]) for k in PERCEPTION_COUNTS)] for m, c in scoring.items()]
        blocks.append(Table(header, counts))
    png = path / "singulation_fig7.png"
    if png.exists():
        blocks.append(
            Figure(
                "singulation_fig7.png",
                shrink_png(png.read_bytes()),
                f"Singulation actions per cluster size, one panel per sensing mode, from `{png}`"
                " (`cell experiment singulation`).",
            )
        )
    return blocks


def _clearing_blocks(path: Path) -> list[Block]:
    """Bin clearing: per cycle kind and part, MPPH, success per pick, parts left and dropped,
    with the targets, why each clearing ended, and the picks-per-hour plot."""
    from cell.app.experiments.clearing import (
        RESULTS_FILE,
        TARGET_MAX_LEFT,
        TARGET_PICKS_PER_HOUR,
        TARGET_SUCCESS_PER_PICK,
        ClearProtocol,
        read_clearings,
        summarise,
        table_rows,
    )
    from cell.app.report.figures import clearing_figure

    stored = read_json(path / "protocol.json") or {}
    protocol = ClearProtocol.from_json(stored)
    records = read_clearings(path / RESULTS_FILE)
    saved = read_json(path / "summary.json") or {}
    summary = summarise(records, protocol, float(saved.get("wall_s", 0.0)), str(saved.get("command", "")))
    rows = [
        [
            f"**{kind}**" if part == "all" else kind,
            "**all**" if part == "all" else part,
            num(mpph, ".0f"),
            pct(success),
            str(left),
            str(dropped),
        ]
        for kind, part, mpph, success, left, dropped in table_rows(summary)
    ]
    blocks: list[Block] = [
        Heading("Bin clearing"),
        Para(
            f"From `{path}` (`{summary['command'] or 'cell experiment clear'}`): {len(records)} "
            f"clearings of {protocol.count} parts at {protocol.speed:.0%} speed, seeds "
            f"{', '.join(map(str, protocol.seeds))}. MPPH: successful picks per hour of sim time over "
            f"whole clearings. Targets: ≥ {TARGET_PICKS_PER_HOUR:.0f} picks per hour, success per pick "
            f"≥ {pct(TARGET_SUCCESS_PER_PICK)}, ≤ {TARGET_MAX_LEFT} parts left per clearing, none dropped."
        ),
        Table(["cycle", "part", "MPPH", "success / pick", "most left", "dropped"], rows),
    ]
    if "pipelined_over_sequential" in summary:
        blocks.append(
            Para(
                "Pipelined over sequential picks per hour, same piles: "
                f"{summary['pipelined_over_sequential']:.2f}."
            )
        )
    ended = [
        f"{r.part} seed {r.seed} ({r.cycle}): {r.ended}; {len(r.left)} left"
        for r in records
        if r.ended != "cleared" or r.left
    ]
    if ended:
        blocks.append(Heading("Clearings that left parts", 3))
        blocks += [Para(e) for e in ended]
    if records:
        blocks.append(
            Figure(
                "clearing.png", clearing_figure(records), f"Picks per hour as the bin empties, from `{path}`."
            )
        )
    return blocks


def build_blocks(inputs: Inputs, *, report_command: str = "") -> list[Block]:
    """The report's blocks in order: the protocol of each run, the headline tables and the
    shortfalls, the figures, the wall time, each run's detail, then singulation and density."""
    results = inputs.compare
    blocks: list[Block] = [*_protocol_blocks(results)]
    blocks += [Heading("Table II"), table_ii(results), Heading("Targets"), targets_table(results)]
    notes = [line for res in results for line in shortfalls(res)]
    if notes:
        blocks.append(Heading("Where the cell falls short", 3))
        blocks += [Para(n) for n in notes]
    blocks += _figure_blocks(results, report_command)
    blocks += _wall_blocks(results)
    for res in results:
        blocks += _run_detail_blocks(res)
    if inputs.singulation is not None:
        blocks += _singulation_blocks(inputs.singulation)
    if inputs.density is not None:
        blocks += _density_blocks(inputs.density)
    for folder in inputs.clearing:
        blocks += _clearing_blocks(folder)
    blocks += environment_blocks(inputs)
    return blocks


ENVIRONMENT_COLUMNS = {"opencv-python-headless": "opencv", "scikit-learn": "sklearn"}


def _environment_row(label: str, env: dict | None) -> list[str]:
    if not env:
        return [label, "not recorded", *("" for _ in RESULT_PACKAGES), ""]
    packages = env.get("packages") or {}
    cpu = env.get("cpu") or {}
    flags = ", ".join(cpu.get("flags") or [])
    cpu_text = f"{cpu.get('model', '?')}, {cpu.get('cores', '?')} cores" + (f" ({flags})" if flags else "")
    return [
        label,
        str(env.get("python", "?")),
        *(str(packages.get(n) or "—") for n in RESULT_PACKAGES),
        cpu_text,
    ]


def environment_blocks(inputs: Inputs) -> list[Block]:
    """Which Python, package versions and CPU each result folder was made with (the sim's piles
    differ between environments, so results from different rows are not comparable trial by trial)."""
    rows, notes = [], []
    for res in inputs.compare:
        rows.append(_environment_row(f"`{res.path}`", res.summary.get("environment")))
        if res.summary.get("environment_at_end"):
            rows.append(_environment_row(f"`{res.path}` (finished in)", res.summary["environment_at_end"]))
            notes.append(f"`{res.path}` was resumed in another environment than it started in.")
    if inputs.singulation is not None:
        rows.append(
            _environment_row(
                f"`{inputs.singulation}`", stored_environment(inputs.singulation / "summary.json")
            )
        )
    if inputs.density is not None and (jpath := density_json(inputs.density)) is not None:
        rows.append(_environment_row(f"`{jpath}`", stored_environment(jpath)))
    header = ["results", "python", *(ENVIRONMENT_COLUMNS.get(n, n) for n in RESULT_PACKAGES), "CPU"]
    text = (
        "The environment each result was made in (recorded with it since the lock file; "
        "`requirements.lock` installs it). The sim's piles differ between environments, so results "
        "from different rows are not comparable trial by trial."
    )
    return [Heading("Environment"), Para(" ".join([text, *notes])), Table(header, rows)]


def _protocol_blocks(results: list[CompareResult]) -> list[Block]:
    """The title, what a trial is, and one paragraph per run: its protocol and where it came from."""
    blocks: list[Block] = [
        Heading("Two-stage versus one-stage bin picking in simulation", 1),
        Para(
            "Each trial drops a fresh pile of one part type (count drawn from the trial seed) into the "
            'bin; both strategies then run one cycle of "pick one part" from the identical snapshot of '
            "that pile. Success is exactly one part in the placing tray (simulator ground truth). Cycle "
            "times are sim seconds of the UR-style motion model at the stated speed fraction."
        ),
    ]
    blocks += [Para(_run_text(res)) for res in results]
    return blocks


def _run_text(res: CompareResult) -> str:
    p = res.summary["protocol"]
    lo, hi = p["bin_count_range"]
    est = ", ".join(res.summary.get("two-stage", {}).get("rough_estimator", [])) or "?"
    return (
        f"**{res.label}**: {len(p['parts'])} part types × {p['trials']} trials, "
        f"piles of {lo}–{hi} parts, seed {p['seed']}, rough estimator `{est}`"
        + (f" (`{p['density_model']}`)" if p.get("density_model") else "")
        + f", {res.summary['cycles']} cycles in "
        f"{res.summary['wall_s']:.0f} s wall (from {res.summary['wall_from']}) — {res.provenance}, "
        f"results `{res.path}`."
        + (" **Quick smoke test, not the protocol.**" if p.get("quick") else "")
        + (
            ""
            if res.summary["complete"]
            else f" **Unfinished: {res.summary['cycles']} of {res.summary['expected_cycles']} cycles.**"
        )
        + (f" Code: `{res.summary['code_at_start']}`." if res.summary.get("code_at_start") else "")
    )


def _figure_blocks(results: list[CompareResult], report_command: str) -> list[Block]:
    """The compare figures, each captioned with the commands that made it."""
    made = ", ".join(r.provenance for r in results)
    then = f"; report: `{report_command}`" if report_command else ""
    blocks: list[Block] = [
        Figure(
            "success_per_part.png",
            success_figure(results),
            f"Success per part type and strategy. Made by {made}{then}.",
        ),
        Figure("cycle_time.png", cycle_figure(results), f"Cycle time of every trial. Made by {made}{then}."),
        Figure("stage_time.png", stage_figure(results), f"Mean sim time per stage. Made by {made}{then}."),
    ]
    grabs = rough_grab_figure(results)
    if grabs is not None:
        blocks.append(
            Figure(
                "parts_per_rough_grab.png",
                grabs,
                f"Parts on the manipulation tray after each rough grab (tray count after PlaceOnTray "
                f"minus before the grab, ground truth). Made by {made}{then}.",
            )
        )
    return blocks


def _wall_blocks(results: list[CompareResult]) -> list[Block]:
    return [
        Heading("Wall time"),
        Para(
            "Per-cycle wall and CPU seconds of the worker processes (cell build and pile settling "
            "excluded); wall / CPU above 1 means the machine was shared. The last column is the "
            "cycles' CPU time spread over two free cores (`--jobs 2`)."
        ),
        wall_table(results),
    ]


def _run_detail_blocks(res: CompareResult) -> list[Block]:
    """One run's per-part, per-stage and failure tables."""
    return [
        Heading(f"Per part, {res.label}"),
        per_part_table(res),
        Heading(f"Stage times, {res.label}", 3),
        stage_table(res),
        Heading(f"Failures, {res.label}", 3),
        failure_table(res),
    ]


def write_report(inputs: Inputs, out_dir: Path, *, report_command: str = "") -> tuple[Path, Path]:
    """report.md (+ figures/*.png) and report.html (self-contained) in `out_dir`."""
    blocks = build_blocks(inputs, report_command=report_command)
    fig_dir = out_dir / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    for b in blocks:
        if isinstance(b, Figure):
            (fig_dir / b.name).write_bytes(b.png)
    md, page = out_dir / "report.md", out_dir / "report.html"
    md.write_text(render_markdown(blocks), encoding="utf-8")
    page.write_text(render_html(blocks, "Two-stage versus one-stage: results"), encoding="utf-8")
    return md, page
