"""Tables rendered three ways: Markdown (GitHub), CSV and LaTeX (``booktabs``).

Both halves' reports build a :class:`Table` of display strings and write it with
:meth:`Table.write`, so escaping and formatting are the same everywhere.

Example:
    >>> table = Table(["Class", "Jaccard"], [["cut", "87.00"], ["scoop_1", "60.72 ± 0.5"]],
    ...               caption="Per-class Jaccard", align="lr")
    >>> print(table.markdown(), end="")
    | Class | Jaccard |
    |---|---:|
    | cut | 87.00 |
    | scoop_1 | 60.72 ± 0.5 |
    >>> latex_escape("scoop_1 60.72 ± 0.5 %")
    'scoop\\\\_1 60.72 $\\\\pm$ 0.5 \\\\%'
"""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from affprobe.io import write_text

# One pass, character by character, so no replacement is escaped again.
_LATEX = str.maketrans({
    "\\": r"\textbackslash{}",
    "&": r"\&",
    "%": r"\%",
    "$": r"\$",
    "#": r"\#",
    "_": r"\_",
    "{": r"\{",
    "}": r"\}",
    "±": r"$\pm$",
    "–": "--",
    "—": "--",
    "°": r"$^\circ$",
    "Δ": r"$\Delta$",
    "≤": r"$\leq$",
})


def latex_escape(text: Any) -> str:
    """``text`` with LaTeX's special characters escaped and ±, –, —, °, Δ, ≤ as LaTeX."""
    return str(text).translate(_LATEX)


@dataclass
class Table:
    """A table of display strings.

    Attributes:
        header: column names.
        rows: the cells, already formatted.
        caption: the LaTeX caption (and what a report prints above the table).
        align: one letter per column, ``l`` or ``r`` (default: all ``l``).
        notes: lines a report prints under the table (sources, conventions).
    """

    header: list[str]
    rows: list[list[str]]
    caption: str = ""
    align: str | None = None
    notes: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.header = [str(h) for h in self.header]
        self.rows = [[str(c) for c in row] for row in self.rows]
        width = len(self.header)
        bad = [i for i, row in enumerate(self.rows) if len(row) != width]
        if bad:
            raise ValueError(f"table {self.caption!r}: row {bad[0]} has "
                             f"{len(self.rows[bad[0]])} cells, the header {width}")
        if self.align is not None and (len(self.align) != width or set(self.align) - {"l", "r"}):
            raise ValueError(f"align {self.align!r} must be one of l/r per column ({width})")

    @property
    def _align(self) -> str:
        return self.align or "l" * len(self.header)

    def markdown(self) -> str:
        """The table as GitHub Markdown (no caption)."""
        rule = "|" + "|".join("---:" if a == "r" else "---" for a in self._align) + "|"
        lines = ["| " + " | ".join(self.header) + " |", rule]
        lines += ["| " + " | ".join(row) + " |" for row in self.rows]
        return "\n".join(lines) + "\n"

    def csv(self) -> str:
        """The table's cells as CSV."""
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(self.header)
        writer.writerows(self.rows)
        return buffer.getvalue()

    def latex(self) -> str:
        """The table as a ``booktabs`` LaTeX float with its caption."""
        lines = [r"\begin{table}[t]", r"\centering"]
        if self.caption:
            lines.append(rf"\caption{{{latex_escape(self.caption)}}}")
        lines += [
            rf"\begin{{tabular}}{{{self._align}}}",
            r"\toprule",
            " & ".join(latex_escape(h) for h in self.header) + r" \\",
            r"\midrule",
            *(" & ".join(latex_escape(c) for c in row) + r" \\" for row in self.rows),
            r"\bottomrule",
            r"\end{tabular}",
            r"\end{table}",
        ]
        return "\n".join(lines) + "\n"

    def write(
        self, folder: str | os.PathLike[str], name: str, *, csv_text: str | None = None
    ) -> dict[str, Path]:
        """Write ``<name>.md``, ``<name>.csv`` and ``<name>.tex`` into ``folder`` (atomically).

        ``csv_text`` replaces the display cells in the CSV (for example full-precision numbers).
        """
        folder = Path(folder)
        return {
            "md": write_text(folder / f"{name}.md", self.markdown()),
            "csv": write_text(folder / f"{name}.csv", self.csv() if csv_text is None else csv_text),
            "tex": write_text(folder / f"{name}.tex", self.latex()),
        }


def frame_table(frame: Any, caption: str = "", align: str | None = None,
                notes: Sequence[str] = ()) -> Table:
    """A :class:`Table` of a pandas DataFrame's cells as text."""
    rows = [[str(v) for v in row] for row in frame.to_numpy()]
    return Table([str(c) for c in frame.columns], rows, caption, align, list(notes))
