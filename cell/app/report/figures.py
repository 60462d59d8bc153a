"""The report's plots, as PNG bytes: success per part, cycle times, stage times, parts per rough grab.

Drawn with matplotlib's Agg backend (no display needed) at one DPI, so the Markdown's linked files
and the HTML's embedded images are the same bytes; `shrink_png` makes another tool's figure
small enough to embed.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from typing import Any

import numpy as np

from cell.app.experiments.clearing import TARGET_PICKS_PER_HOUR, ClearingRecord, picks_per_hour_curve
from cell.app.experiments.compare import TARGET_CYCLE_S
from cell.app.report.inputs import CompareResult

FIGURE_DPI = 90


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
        ax.set_title(f"success per part ({res.label}; successes/trials)", fontsize=10)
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
            labels.append(f"{s}\n{res.label}")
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
            ax.text(0.55, target, f"target {target:.0f} s at {res.label}", fontsize=7, va="bottom")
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
            label=f"{res.label} (mean {np.mean(vals):.2f}, n={len(vals)})",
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
    bars = [(f"{s}\n{res.label}", res.summary[s]["mean_stage_s"]) for res in results for s in res.strategies]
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


def clearing_figure(records: Sequence[ClearingRecord]) -> bytes:
    """Picks per hour (over the last 10 cycles) against the parts left in the cell, one line per
    clearing, with the target."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for r in records:
        rem, rate = picks_per_hour_curve(r)
        ax.plot(rem, rate, lw=1, alpha=0.8, label=f"{r.part} seed {r.seed} ({r.cycle})")
    ax.axhline(TARGET_PICKS_PER_HOUR, color="k", ls="--", lw=1, label="target")
    ax.invert_xaxis()
    ax.set_xlabel("parts left in the bin and on the tray")
    ax.set_ylabel("picks per hour (last 10 cycles, sim)")
    ax.set_title("bin clearing: picks per hour as the bin empties", fontsize=10)
    ax.legend(fontsize=6, ncol=2)
    ax.grid(alpha=0.3)
    return _png(fig)
