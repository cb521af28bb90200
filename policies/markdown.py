"""Markdown tables for the generated results pages (evaluation, headline, benchmark)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["markdown_table", "mean_std", "section"]


def mean_std(values: Sequence[float]) -> str:
    """``"mean (std)"`` with two decimals (population std, ddof 0), or — for no values."""
    if len(values) == 0:
        return "—"
    array = np.asarray(values, dtype=float)
    return f"{array.mean():.2f} ({array.std():.2f})"


def section(
    title: str, header: list[str], rows: list[list[str]], note: str = "", level: int = 3
) -> list[str]:
    """A heading of ``level`` (3: ``###``), an optional note, then the table, as lines."""
    lines = ["", f"{'#' * level} {title}", ""]
    if note:
        lines += [note, ""]
    return lines + markdown_table(header, rows)


def markdown_table(header: list[str], rows: list[list[str]]) -> list[str]:
    """A Markdown table with padded columns, so it also reads in a terminal, as lines."""
    widths = [max(len(line[i]) for line in [header, *rows]) for i in range(len(header))]

    def render(cells: list[str]) -> str:
        return (
            "| "
            + " | ".join(cell.ljust(width) for cell, width in zip(cells, widths, strict=True))
            + " |"
        )

    rule = "|" + "|".join("-" * (width + 2) for width in widths) + "|"
    return [render(header), rule, *[render(row) for row in rows]]
