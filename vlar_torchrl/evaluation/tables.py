"""Text tables of the evaluation outputs: plain text for the terminal, Markdown for reports.

Every table of :mod:`vlar_torchrl.evaluation` (``vlar eval``'s results, the side-by-side
comparison, the report's tables) is drawn here, so they all align the same way: the first
column (the row labels) to the left, the numbers to the right.

Examples:
    >>> header = ["task", "episodes", "success"]
    >>> rows = [["reach-v3", "4", "75.0%"], ["overall", "4", "75.0%"]]
    >>> print(text_table(header, rows, total=True))
    task      episodes  success
    ---------------------------
    reach-v3         4    75.0%
    ---------------------------
    overall          4    75.0%
    >>> print("\\n".join(markdown_table(header, [["a|b", "1", "2"]])))
    | task | episodes | success |
    |:---|---:|---:|
    | a\\|b | 1 | 2 |
"""

from __future__ import annotations

from collections.abc import Sequence

__all__ = ["markdown_cell", "markdown_table", "text_table"]


def text_table(header: Sequence[str], rows: Sequence[Sequence[str]], *, total: bool = False) -> str:
    """A plain-text table: columns two spaces apart, the first left-aligned, the others
    right-aligned, a rule under the header and, with ``total``, one above the last row."""
    table = [list(header)] + [list(r) for r in rows]
    widths = [max(len(r[i]) for r in table) for i in range(len(header))]
    lines = [
        "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
        for r in table
    ]
    rule = "-" * len(lines[0])
    lines.insert(1, rule)
    if total:
        lines.insert(len(lines) - 1, rule)
    return "\n".join(lines)


def markdown_cell(text) -> str:
    """``text`` as one Markdown table cell: ``|`` escaped, new lines as spaces."""
    return str(text).replace("|", "\\|").replace("\n", " ")


def markdown_table(
    header: Sequence[str], rows: Sequence[Sequence[str]], left: int = 1
) -> list[str]:
    """The lines of a Markdown table, its first ``left`` columns left-aligned, the others
    right-aligned."""
    lines = ["| " + " | ".join(markdown_cell(h) for h in header) + " |"]
    lines.append("|" + "|".join([":---"] * left + ["---:"] * (len(header) - left)) + "|")
    lines += ["| " + " | ".join(markdown_cell(c) for c in row) + " |" for row in rows]
    return lines
