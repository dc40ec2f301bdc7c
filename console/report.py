"""What a study or a trial returns and how its tables and summary are written (plots are rendered by
ui.figures). Pure data, shared by the simulator's studies and the console's trials."""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class Series:
    name: str
    x: np.ndarray
    y: np.ndarray
    kind: str = "line"  # "line" | "scatter"
    color: str | int | None = None  # a colour spec, or an index into the renderer's palette; None: next one
    width: float = 2.0  # line width / marker size, px


@dataclass
class Figure:
    name: str  # file stem: <name>.png
    title: str
    x_label: str
    y_label: str
    series: list[Series]
    equal_aspect: bool = False
    y_si_prefix: bool = True  # False: plain numbers on the y axis, no "(x0.001)"
    size: tuple[int, int] | None = None  # pixels; None takes the renderer's default


@dataclass
class Table:
    name: str  # file stem: <name>.csv
    header: list[str]
    rows: np.ndarray | list[list]


@dataclass
class Result:
    study: str
    summary_md: str
    tables: list[Table] = field(default_factory=list)
    figures: list[Figure] = field(default_factory=list)
    numbers: dict = field(default_factory=dict)  # headline figures, also printed by the CLI


def write(result: Result, out: Path) -> list[Path]:
    """Write the CSV tables and summary.md into `out`; return the paths written."""
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for table in result.tables:
        path = out / f"{table.name}.csv"
        with path.open("w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(table.header)
            for row in table.rows:
                w.writerow([f"{v:.9g}" if isinstance(v, (float, np.floating)) else v for v in row])
        written.append(path)
    path = out / "summary.md"
    path.write_text(result.summary_md.rstrip() + "\n", encoding="utf-8")
    written.append(path)
    return written
