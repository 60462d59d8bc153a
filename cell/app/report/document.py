"""The report as a document: a list of blocks (heading, paragraph, table, figure) and its two renderings.

Building the content once as plain blocks and rendering it twice keeps the Markdown (which links
its PNGs in `figures/`) and the self-contained HTML page (the same PNGs base64-embedded) saying
the same thing; text in the blocks uses the two Markdown inline forms the HTML renderer knows.
"""

from __future__ import annotations

import base64
import html
from collections.abc import Sequence
from dataclasses import dataclass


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


def inline_html(text: str) -> str:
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
            parts.append(f"<h{b.level}>{inline_html(b.text)}</h{b.level}>")
        elif isinstance(b, Para):
            parts.append(f"<p>{inline_html(b.text)}</p>")
        elif isinstance(b, Table):
            head = "".join(f"<th>{inline_html(h)}</th>" for h in b.header)
            body = "".join(
                "<tr>" + "".join(f"<td>{inline_html(c)}</td>" for c in row) + "</tr>" for row in b.rows
            )
            parts.append(f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")
        else:
            data = base64.b64encode(b.png).decode("ascii")
            parts.append(
                f'<figure><img alt="{html.escape(b.name)}" src="data:image/png;base64,{data}">'
                f"<figcaption>{inline_html(b.caption)}</figcaption></figure>"
            )
    parts.append("</body></html>")
    return "\n".join(parts)
