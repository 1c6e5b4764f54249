"""Reports of experiments and sweeps: CSV tables, Markdown tables, text files and matplotlib figures,
each written atomically (``runfiles.atomic_write``)."""

from __future__ import annotations

import os
from pathlib import Path

from .runfiles import atomic_write


def write_csv(path: str | os.PathLike, rows: list[dict]) -> Path:
    """Rows of dicts (the first row's keys are the header) as a CSV file, written atomically."""
    import csv

    with atomic_write(path) as tmp, open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return Path(path)


def markdown_table(header: list[str], rows: list[list], left: int = 1) -> list[str]:
    """The lines of a Markdown table: the first `left` columns left-aligned, the rest right."""
    line = lambda cells: f"| {' | '.join(map(str, cells))} |"  # noqa: E731
    return [line(header), "|" + "---|" * left + "---:|" * (len(header) - left), *map(line, rows)]


def write_text(path: str | os.PathLike, lines: list[str]) -> Path:
    """Lines of text as a file, written atomically."""
    with atomic_write(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    return Path(path)


def save_figure(fig, path: str | os.PathLike, dpi: int = 110) -> Path:
    """Save a matplotlib figure atomically (format from the suffix) and close it."""
    import matplotlib.pyplot as plt

    path = Path(path)
    with atomic_write(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format=path.suffix.lstrip(".") or "png")
    plt.close(fig)
    return path
