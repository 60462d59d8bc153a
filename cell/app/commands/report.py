"""`cell report DIR`: Markdown + self-contained HTML from experiment result folders."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Annotated

import typer

from cell.app.cli import app, console


@app.command()
def report(
    results: Annotated[
        Path,
        typer.Argument(
            help="a `cell experiment compare` folder, or a folder holding several (one per speed)"
        ),
    ],
    out: Annotated[
        Path | None, typer.Option(help="where report.md, report.html, figures/ go (default DIR/report)")
    ] = None,
    singulation: Annotated[
        Path | None,
        typer.Option(help="`cell experiment singulation` folder (default: found beside DIR's results)"),
    ] = None,
    density: Annotated[
        Path | None,
        typer.Option(
            help="folder (or file) with the JSON of `cell eval density --json` (default: found beside)"
        ),
    ] = None,
    clearing: Annotated[
        list[Path] | None,
        typer.Option(help="`cell experiment clear` folder(s) (default: those found beside DIR's results)"),
    ] = None,
) -> None:
    """Table II beside the paper, per-part breakdown, plots, shortfalls; singulation, density and
    bin clearing if found."""
    from cell.app.report import find_inputs, write_report

    inputs = find_inputs(results, singulation=singulation, density=density, clearing=clearing)
    md, page = write_report(
        inputs, out or results / "report", report_command=shlex.join(["cell", *sys.argv[1:]])
    )
    found = [f"{len(inputs.compare)} compare folder(s)"]
    found.append(f"singulation {inputs.singulation}" if inputs.singulation else "no singulation results")
    found.append(f"density {inputs.density}" if inputs.density else "no density results")
    found.append(f"{len(inputs.clearing)} clearing folder(s)")
    console.print(f"wrote {md} and {page} ({'; '.join(found)})")
