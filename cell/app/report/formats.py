"""How the report writes numbers: percentages, optional figures and speed labels.

Shared by the tables, the figures and the section texts, so a value reads the same wherever it
appears; a missing value is an em dash rather than an error.
"""

from __future__ import annotations


def pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:.1f} %"


def num(x: float | None, fmt: str = ".1f") -> str:
    return "—" if x is None else format(x, fmt)


def speed_label(speed: float) -> str:
    return f"{speed:.0%} speed"
