"""How the reports write numbers and free text: numbers to a few significant digits without
an exponent a reader would not expect, and text as one Markdown code span."""

from __future__ import annotations

import re


NO_EXPONENT_BELOW = 1e6  # counts and times up to this are written whole


def format_number(v, digits: int = 3) -> str:
    """``v`` to ``digits`` significant digits, but no exponent for large values below
    NO_EXPONENT_BELOW (10150 landmark insertions, not 1.015e+04); from it on, an exponent
    (an overconfident filter's NEES of 2.81e+15, not 16 digits that are not all its own);
    None as "-"."""
    if v is None:
        return "-"
    if abs(v) >= NO_EXPONENT_BELOW - 0.5:  # as it would be written whole: 999999.6 is 1e+06 too
        return f"{v:.{digits}g}"
    return f"{v:.0f}" if abs(float(f"{v:.{digits}g}")) >= 10**digits else f"{v:.{digits}g}"


def code_span(text, table_cell: bool = False) -> str:
    """``text`` (a scenario's name, free text) as one Markdown code span on one line: line
    breaks and other control characters as spaces, and fenced by more backticks than it
    holds in a row, so that it cannot end the span or start a heading; in a table cell,
    ``|`` escaped, which would end the cell even inside the span."""
    flat = "".join(" " if ord(c) < 32 or ord(c) == 127 else c for c in str(text))
    if table_cell:
        flat = flat.replace("|", "\\|")
    longest = max((len(run) for run in re.findall("`+", flat)), default=0)
    pad = " " if longest else ""  # a span that starts or ends in a backtick needs the space
    return f"{'`' * (longest + 1)}{pad}{flat}{pad}{'`' * (longest + 1)}"
