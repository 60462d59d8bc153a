"""The experiment report: Markdown and a self-contained HTML page from result folders.

Inputs: one or more `cell experiment compare` folders (summary.json + trials.jsonl; a folder
given directly, or its immediate subfolders, e.g. `runs/compare/speed_0.3` and `speed_1.0`),
and where they exist a `cell experiment singulation` folder (summary.json with `mean_actions`,
singulation_fig7.png) and a density evaluation folder (the JSON of `cell eval density --json`
and its PNG). The report is built as a list of blocks rendered twice: Markdown that links its
PNGs in `figures/`, and HTML with the same PNGs base64-embedded. The package is split by what
each part knows: `inputs` finds and reads the folders, `document` is the block model and its two
renderings, `figures` draws the plots, `tables` turns summaries into tables and sentences, and
`sections` assembles the report and writes it.
"""

from __future__ import annotations

from cell.app.report.inputs import CompareResult, Inputs, density_json, find_inputs, load_compare
from cell.app.report.sections import build_blocks, write_report
from cell.app.report.tables import targets_table

__all__ = [
    "CompareResult",
    "Inputs",
    "build_blocks",
    "density_json",
    "find_inputs",
    "load_compare",
    "targets_table",
    "write_report",
]
