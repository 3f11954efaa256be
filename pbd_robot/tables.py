"""Plain-text tables for the terminal, one formatter for the commands and the benchmarks."""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np


def format_table(title: str, columns: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A plain-text table (monospace), numbers formatted by the caller or with 4 significant digits."""
    cells = [[_cell(v) for v in row] for row in rows]
    widths = [max(len(str(c)) for c in col) for col in zip(columns, *cells)] if cells else [len(c) for c in columns]
    line = "  ".join(f"{c:<{w}}" for c, w in zip(columns, widths))
    out = [title, line, "-" * len(line)]
    out += ["  ".join(f"{c:<{w}}" for c, w in zip(row, widths)) for row in cells]
    return "\n".join(out)


def _cell(v: Any) -> str:
    if isinstance(v, (float, np.floating)):
        return f"{v:.4g}"
    return str(v)
