"""The experiment report: Markdown and a self-contained HTML page from result folders.

Inputs: one or more `cell experiment compare` folders (summary.json + trials.jsonl; a folder
given directly, or its immediate subfolders, e.g. `runs/compare/speed_0.3` and `speed_1.0`),
and where they exist a `cell experiment singulation` folder (summary.json with `mean_actions`,
singulation_fig7.png) and a density evaluation folder (the JSON of `cell eval density --json`
and its PNG). The report is built as a list of blocks rendered twice: Markdown that links its
PNGs in `figures/`, and HTML with the same PNGs base64-embedded.
"""

from __future__ import annotations

import base64
import html
import io
import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cell.app.experiments.compare import (
    DEFAULT_PARTS,
    KIND,
    PAPER_TABLE_II,
    RESULTS_FILE,
    SUMMARY_FILE,
    TARGET_CYCLE_S,
    TARGET_PICKS_PER_HOUR,
    TARGET_SUCCESS_RATE,
    Protocol,
    TrialRecord,
    read_records,
    summarise,
    trial_specs,
)
from cell.base.errors import CellError

log = logging.getLogger(__name__)

FIGURE_DPI = 90


# -- inputs ----------------------------------------------------------------------------------


@dataclass
class CompareResult:
    path: Path
    summary: dict[str, Any]
    records: list[TrialRecord]

    @property
    def speed(self) -> float:
        return float(self.summary["protocol"]["speed"])

    @property
    def strategies(self) -> list[str]:
        return list(self.summary["protocol"]["strategies"])

    @property
    def provenance(self) -> str:
        p = self.summary["protocol"]
        cmd = (
            self.summary.get("command") or f"cell experiment compare --speed {p['speed']} --seed {p['seed']}"
        )
        return f"`{cmd}` (seed {p['seed']})"


@dataclass
class Inputs:
    compare: list[CompareResult]
    singulation: Path | None = None
    density: Path | None = None
    notes: list[str] = field(default_factory=list)


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None
    return data if isinstance(data, dict) else None


def _is_compare(folder: Path) -> bool:
    s = _read_json(folder / "protocol.json")
    return s is not None and s.get("kind") == KIND


def load_compare(folder: Path) -> CompareResult:
    """A compare folder, summarised afresh from its trials.jsonl (so an unfinished run reports what
    it has). Wall time and command come from summary.json when the run finished; otherwise the
    wall time is the elapsed time from protocol.json's creation to the last record."""
    protocol = Protocol.from_json(_read_json(folder / "protocol.json") or {})
    records = read_records(folder / RESULTS_FILE)
    saved = _read_json(folder / SUMMARY_FILE) or {}
    expected = len(trial_specs(protocol)) * len(protocol.strategies)
    finished = bool(saved) and saved.get("cycles") == len(records)
    if finished:
        wall_s = float(saved["wall_s"])
    else:
        last = (
            (folder / RESULTS_FILE).stat().st_mtime if records else (folder / "protocol.json").stat().st_mtime
        )
        wall_s = last - (folder / "protocol.json").stat().st_mtime
    command = saved.get("command") or _command_of(protocol, folder)
    summary = summarise(records, protocol, wall_s, command=command)
    summary["complete"] = len(records) >= expected
    summary["expected_cycles"] = expected
    summary["wall_from"] = "summary.json" if finished else "protocol.json to the last record"
    summary["code_at_start"] = saved.get("code_at_start", "")
    return CompareResult(folder, summary, records)


def _command_of(protocol: Protocol, folder: Path) -> str:
    """The `cell experiment compare` command line of a protocol (for an unfinished run)."""
    args = ["cell experiment compare", f"--trials {protocol.trials}", f"--speed {protocol.speed}"]
    args += [f"--seed {protocol.seed}", f"--rough {protocol.rough}", f"--out {folder}"]
    if tuple(protocol.parts) != DEFAULT_PARTS and not protocol.quick:
        args.append(f"--parts {','.join(protocol.parts)}")
    if protocol.quick:
        args.append("--quick")
    return " ".join(args)


def _is_singulation(folder: Path) -> bool:
    s = _read_json(folder / "summary.json")
    return s is not None and "mean_actions" in s


def density_json(folder: Path) -> Path | None:
    """The `cell eval density --json` output in `folder` (a JSON whose per_part rows hold density_mse)."""
    if folder.is_file():
        folder_files = [folder]
    else:
        folder_files = sorted(folder.glob("*.json"))
    for f in folder_files:
        data = _read_json(f)
        rows = (data or {}).get("per_part")
        if isinstance(rows, dict) and rows and all("density_mse" in r for r in rows.values()):
            return f
    return None


def find_inputs(root: Path, *, singulation: Path | None = None, density: Path | None = None) -> Inputs:
    """Compare folders at `root` or just below it; singulation / density folders given, or found
    beside them (`root/*`, `root/../*`)."""
    if not root.is_dir():
        raise CellError(f"{root}: no such folder (write one with `cell experiment compare --out DIR`)")
    folders = (
        [root] if _is_compare(root) else sorted(p for p in root.iterdir() if p.is_dir() and _is_compare(p))
    )
    if not folders:
        raise CellError(
            f"{root}: no compare results (summary.json of `cell experiment compare`) here or below"
        )
    compare = [load_compare(f) for f in folders]
    compare.sort(key=lambda c: c.speed)
    neighbours = [p for base in (root, root.parent) for p in sorted(base.iterdir()) if p.is_dir()]
    inputs = Inputs(compare)
    if singulation is not None:
        if not _is_singulation(singulation):
            raise CellError(f"--singulation {singulation}: no summary.json of `cell experiment singulation`")
        inputs.singulation = singulation
    else:
        inputs.singulation = next((p for p in neighbours if _is_singulation(p)), None)
    if density is not None:
        if density_json(density) is None:
            raise CellError(f"--density {density}: no JSON of `cell eval density --json` there")
        inputs.density = density
    else:
        inputs.density = next((p for p in neighbours if density_json(p) is not None), None)
    return inputs


# -- blocks ----------------------------------------------------------------------------------


@dataclass
class Heading:
    text: str
    level: int = 2


@dataclass
class Para:
    text: str  # Markdown inline syntax: `code`, **bold**


@dataclass
class Table:
    header: list[str]
    rows: list[list[str]]


@dataclass
class Figure:
    name: str  # file name in figures/
    png: bytes
    caption: str


Block = Heading | Para | Table | Figure


def _inline_html(text: str) -> str:
    """The few Markdown inline forms the report uses (`code`, **bold**) as HTML."""
    out, code, bold = [], False, False
    i = 0
    while i < len(text):
        if text[i] == "`":
            out.append("</code>" if code else "<code>")
            code = not code
            i += 1
        elif text.startswith("**", i) and not code:
            out.append("</b>" if bold else "<b>")
            bold = not bold
            i += 2
        else:
            out.append(html.escape(text[i]))
            i += 1
    return "".join(out)


def render_markdown(blocks: Sequence[Block]) -> str:
    lines: list[str] = []
    for b in blocks:
        if isinstance(b, Heading):
            lines += ["#" * b.level + " " + b.text, ""]
        elif isinstance(b, Para):
            lines += [b.text, ""]
        elif isinstance(b, Table):
            lines.append("| " + " | ".join(b.header) + " |")
            lines.append("|" + "|".join("---" for _ in b.header) + "|")
            lines += ["| " + " | ".join(c.replace("|", "\\|") for c in row) + " |" for row in b.rows]
            lines.append("")
        else:
            lines += [f"![{b.name}](figures/{b.name})", "", f"*{b.caption}*", ""]
    return "\n".join(lines)


_CSS = """body{font-family:system-ui,sans-serif;max-width:70em;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:0.5em 0 1.2em}
td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}
td:first-child,th:first-child{text-align:left}th{background:#eee}figure{margin:1em 0}
figcaption{font-size:0.9em;color:#444}img{max-width:100%}code{background:#f3f3f3;padding:0 3px}"""


def render_html(blocks: Sequence[Block], title: str) -> str:
    parts = [
        "<!DOCTYPE html>",
        f'<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>',
        f"<style>{_CSS}</style></head><body>",
    ]
    for b in blocks:
        if isinstance(b, Heading):
            parts.append(f"<h{b.level}>{_inline_html(b.text)}</h{b.level}>")
        elif isinstance(b, Para):
            parts.append(f"<p>{_inline_html(b.text)}</p>")
        elif isinstance(b, Table):
            head = "".join(f"<th>{_inline_html(h)}</th>" for h in b.header)
            body = "".join(
                "<tr>" + "".join(f"<td>{_inline_html(c)}</td>" for c in row) + "</tr>" for row in b.rows
            )
            parts.append(f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")
        else:
            data = base64.b64encode(b.png).decode("ascii")
            parts.append(
                f'<figure><img alt="{html.escape(b.name)}" src="data:image/png;base64,{data}">'
                f"<figcaption>{_inline_html(b.caption)}</figcaption></figure>"
            )
    parts.append("</body></html>")
    return "\n".join(parts)


# -- figures ---------------------------------------------------------------------------------


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _png(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=FIGURE_DPI)
    _plt().close(fig)
    return buf.getvalue()


MAX_EMBED_PX = 1000
MAX_EMBED_BYTES = 250_000


def shrink_png(data: bytes) -> bytes:
    """Another tool's PNG made small enough to embed: the longer side at most `MAX_EMBED_PX`,
    and palette-quantised when still over `MAX_EMBED_BYTES`."""
    from PIL import Image

    img = Image.open(io.BytesIO(data))
    if max(img.size) <= MAX_EMBED_PX and len(data) <= MAX_EMBED_BYTES:
        return data
    img = img.convert("RGB")
    img.thumbnail((MAX_EMBED_PX, MAX_EMBED_PX))
    buf = io.BytesIO()
    img.save(buf, format="PNG", optimize=True)
    if buf.tell() > MAX_EMBED_BYTES:
        buf = io.BytesIO()
        img.quantize(colors=256).save(buf, format="PNG", optimize=True)
    return buf.getvalue()


def _speed_label(speed: float) -> str:
    return f"{speed:.0%} speed"


def success_figure(results: Sequence[CompareResult]) -> bytes:
    """Success rate per part type and strategy, one panel per speed."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(results), figsize=(5.2 * len(results), 3.6), squeeze=False, sharey=True)
    for ax, res in zip(axes[0], results, strict=True):
        parts = list(res.summary["protocol"]["parts"])
        x = np.arange(len(parts))
        width = 0.8 / len(res.strategies)
        for i, s in enumerate(res.strategies):
            per = res.summary[s]["per_part"]
            vals = [100 * per[p]["success_rate"] for p in parts]
            xs = x + (i - (len(res.strategies) - 1) / 2) * width
            ax.bar(xs, vals, width, label=s)
            for xi, v, p in zip(xs, vals, parts, strict=True):
                e = per[p]
                label = f"{e['successes']}/{e['trials']}" if e["trials"] else "no trials"
                ax.text(xi, v + 1, label, ha="center", va="bottom", fontsize=6, rotation=90)
        ax.set_xticks(x, parts, rotation=35, ha="right", fontsize=8)
        ax.set_ylim(0, 120)
        ax.set_title(f"success per part ({_speed_label(res.speed)}; successes/trials)", fontsize=10)
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].set_ylabel("success (%)")
    axes[0][0].legend(fontsize=8)
    return _png(fig)


def cycle_figure(results: Sequence[CompareResult]) -> bytes:
    """Cycle-time distributions per strategy and speed (box plot; every trial a dot, green = success)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 3.6))
    labels, groups = [], []
    for res in results:
        for s in res.strategies:
            labels.append(f"{s}\n{_speed_label(res.speed)}")
            groups.append([r for r in res.records if r.strategy == s])
    ax.boxplot([[r.cycle_s for r in g] for g in groups], showfliers=False)
    rng = np.random.default_rng(0)
    for i, group in enumerate(groups, start=1):
        x = i + rng.uniform(-0.12, 0.12, len(group))
        colours = ["tab:green" if r.success else "tab:red" for r in group]
        ax.scatter(x, [r.cycle_s for r in group], s=9, alpha=0.7, c=colours)
    ax.set_xticks(range(1, len(labels) + 1), labels, fontsize=8)
    for res in results:
        target = TARGET_CYCLE_S.get(round(res.speed, 2))
        if target is not None:
            ax.axhline(target, ls="--", lw=0.8, color="tab:red")
            ax.text(
                0.55, target, f"target {target:.0f} s at {_speed_label(res.speed)}", fontsize=7, va="bottom"
            )
    ax.set_ylabel("cycle time (sim s)")
    ax.set_title("cycle time per trial", fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    return _png(fig)


def rough_grab_figure(results: Sequence[CompareResult]) -> bytes | None:
    """Histogram of parts landed on the tray per rough grab (two-stage), per speed."""
    series = [
        (res, [k for r in res.records if r.strategy == "two-stage" for k in r.landed_per_grab])
        for res in results
    ]
    series = [(res, v) for res, v in series if v]
    if not series:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.3))
    top = max(max(v) for _, v in series)
    bins = np.arange(-0.5, top + 1.5)
    for res, vals in series:
        ax.hist(
            vals,
            bins=bins,
            alpha=0.55,
            label=f"{_speed_label(res.speed)} (mean {np.mean(vals):.2f}, n={len(vals)})",
        )
    ax.set_xlabel("parts on the tray after a rough grab (ground truth)")
    ax.set_ylabel("rough grabs")
    ax.set_title("parts per rough grab (two-stage)", fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    return _png(fig)


def stage_figure(results: Sequence[CompareResult]) -> bytes:
    """Mean sim seconds per stage, stacked, per strategy and speed."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.5, 3.8))
    bars = [
        (f"{s}\n{_speed_label(res.speed)}", res.summary[s]["mean_stage_s"])
        for res in results
        for s in res.strategies
    ]
    stages = sorted({k for _, st in bars for k in st}, key=lambda k: -max(st.get(k, 0.0) for _, st in bars))
    bottom = np.zeros(len(bars))
    cmap = plt.get_cmap("tab20")
    for i, stage in enumerate(stages):
        vals = np.array([st.get(stage, 0.0) for _, st in bars])
        ax.bar(range(len(bars)), vals, bottom=bottom, label=stage, color=cmap(i % 20))
        bottom += vals
    ax.set_xticks(range(len(bars)), [b for b, _ in bars], fontsize=8)
    ax.set_ylabel("mean sim s per cycle")
    ax.set_title("where the cycle time goes", fontsize=10)
    ax.legend(fontsize=7, ncol=2, bbox_to_anchor=(1.01, 1), loc="upper left")
    ax.grid(axis="y", alpha=0.3)
    return _png(fig)


# -- text and tables -------------------------------------------------------------------------


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:.1f} %"


def _num(x: float | None, fmt: str = ".1f") -> str:
    return "—" if x is None else format(x, fmt)


def table_ii(results: Sequence[CompareResult]) -> Table:
    """The paper's Table II beside the sim figures at each speed."""
    header = [""]
    cols: list[dict[str, Any] | None] = []
    for s in ("two-stage", "one-stage"):
        header.append(f"{s} — paper ({PAPER_TABLE_II['speed']:.0%})")
        cols.append(None)
        for res in results:
            if s in res.summary:
                header.append(f"{s} — sim ({_speed_label(res.speed)})")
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
            row("success rate", "success_rate", _pct),
            row("time cost per cycle (s)", "mean_cycle_s", lambda v: f"{v:.1f}"),
            row("picks per hour", "picks_per_hour", lambda v: f"{v:.0f}"),
            row("trials", "trials", str),
        ],
    )


def targets_table(results: Sequence[CompareResult]) -> Table:
    rows = []
    for res in results:
        two = res.summary.get("two-stage")
        if two is None:
            continue
        speed = _speed_label(res.speed)
        ok = two["success_rate"] >= TARGET_SUCCESS_RATE
        rows.append(
            [
                f"two-stage success ({speed})",
                f"≥ {_pct(TARGET_SUCCESS_RATE)}",
                _pct(two["success_rate"]),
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
                    f"{two['picks_per_hour']:.1f}",  # 239.5 is not met: whole numbers would show 240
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
                _speed_label(res.speed),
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
            row += [_pct(e["success_rate"]), _num(e["mean_cycle_s"])] if e["trials"] else ["—", "—"]
        e2 = two.get(part)
        row += (
            [
                _num(e2["parts_per_rough_grab"], ".2f"),
                str(e2["empty_rough_grabs"]),
                _num(e2["mean_singulations"], ".2f"),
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
    speed = _speed_label(res.speed)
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
        parts = ", ".join(f"{p} {_pct(e['success_rate'])}" for p, e in worst if e["success_rate"] < 1.0)
        lines.append(
            f"**Parts ({speed})**: success {_pct(two['success_rate'])} "
            f"against ≥ {_pct(TARGET_SUCCESS_RATE)}: "
            f"{lost} of {two['trials']} cycles failed — {reasons}."
            + (f" Weakest part types: {parts}." if parts else "")
        )
    return lines


COUNT_ERROR_COLUMNS = ("relative count error", "network alone")


def _density_blocks(path: Path) -> list[Block]:
    jpath = density_json(path)
    assert jpath is not None
    data = _read_json(jpath) or {}
    rows = []
    for part, s in data["per_part"].items():
        tag = "seen" if s.get("seen_in_training") else "unseen"
        rows.append(
            [
                part,
                tag,
                str(s.get("scenes", "")),
                _num(s.get("density_mse"), ".4f"),
                _num(s.get("count_mae"), ".1f"),
                _pct(s.get("relative_count_error")),
                _pct(s.get("relative_count_error_network")) if s.get("calibrated") else "—",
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
    s = _read_json(path / "summary.json") or {}
    mean = s["mean_actions"]
    methods = list(mean)
    sizes = sorted({k for m in methods for k in mean[m]}, key=int)
    rows = [[m, *(_num(mean[m].get(k), ".1f") for k in sizes)] for m in methods]
    blocks: list[Block] = [
        Heading("Singulation (Fig. 7 in simulation)"),
        Para(
            f"From `{path}` (`cell experiment singulation`, {s.get('trials', '?')} trials, "
            f"wall {s.get('wall_s', '?')} s)."
        ),
        Table(["method", *(f"{k} items" for k in sizes)], rows),
    ]
    png = path / "singulation_fig7.png"
    if png.exists():
        blocks.append(
            Figure(
                "singulation_fig7.png",
                shrink_png(png.read_bytes()),
                f"Singulation actions per cluster size, from `{png}` (`cell experiment singulation`).",
            )
        )
    return blocks


def build_blocks(inputs: Inputs, *, report_command: str = "") -> list[Block]:
    results = inputs.compare
    made = ", ".join(r.provenance for r in results)
    then = f"; report: `{report_command}`" if report_command else ""
    blocks: list[Block] = [
        Heading("Two-stage versus one-stage bin picking in simulation", 1),
        Para(
            "Each trial drops a fresh pile of one part type (count drawn from the trial seed) into the "
            'bin; both strategies then run one cycle of "pick one part" from the identical snapshot of '
            "that pile. Success is exactly one part in the placing tray (simulator ground truth). Cycle "
            "times are sim seconds of the UR-style motion model at the stated speed fraction."
        ),
    ]
    for res in results:
        p = res.summary["protocol"]
        lo, hi = p["bin_count_range"]
        est = ", ".join(res.summary.get("two-stage", {}).get("rough_estimator", [])) or "?"
        blocks.append(
            Para(
                f"**{_speed_label(res.speed)}**: {len(p['parts'])} part types × {p['trials']} trials, "
                f"piles of {lo}–{hi} parts, seed {p['seed']}, rough estimator `{est}`"
                + (f" (`{p['density_model']}`)" if p.get("density_model") else "")
                + f", {res.summary['cycles']} cycles in "
                f"{res.summary['wall_s']:.0f} s wall (from {res.summary['wall_from']}) — {res.provenance}, "
                f"results `{res.path}`."
                + (" **Quick smoke test, not the protocol.**" if p.get("quick") else "")
                + (
                    ""
                    if res.summary["complete"]
                    else f" **Unfinished: {res.summary['cycles']} of {res.summary['expected_cycles']} "
                    "cycles.**"
                )
                + (f" Code: `{res.summary['code_at_start']}`." if res.summary.get("code_at_start") else "")
            )
        )
    blocks += [Heading("Table II"), table_ii(results), Heading("Targets"), targets_table(results)]
    notes = [line for res in results for line in shortfalls(res)]
    if notes:
        blocks.append(Heading("Where the cell falls short", 3))
        blocks += [Para(n) for n in notes]
    blocks += [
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
    blocks += [
        Heading("Wall time"),
        Para(
            "Per-cycle wall and CPU seconds of the worker processes (cell build and pile settling "
            "excluded); wall / CPU above 1 means the machine was shared. The last column is the "
            "cycles' CPU time spread over two free cores (`--jobs 2`)."
        ),
        wall_table(results),
    ]
    for res in results:
        blocks += [
            Heading(f"Per part, {_speed_label(res.speed)}"),
            per_part_table(res),
            Heading(f"Stage times, {_speed_label(res.speed)}", 3),
            stage_table(res),
            Heading(f"Failures, {_speed_label(res.speed)}", 3),
            failure_table(res),
        ]
    if inputs.singulation is not None:
        blocks += _singulation_blocks(inputs.singulation)
    if inputs.density is not None:
        blocks += _density_blocks(inputs.density)
    return blocks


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
