"""Render study figures (console.report.Figure) to PNG with pyqtgraph, offscreen."""

from __future__ import annotations

import os
from pathlib import Path

PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf"]


def _app():
    os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
    from PySide6.QtWidgets import QApplication

    return QApplication.instance() or QApplication([])


def export_png(figures, out: Path, size: tuple[int, int] = (1100, 750)) -> list[Path]:
    """One PNG per figure, light background so it prints; returns the paths."""
    app = _app()
    import pyqtgraph as pg
    import pyqtgraph.exporters

    pg.setConfigOptions(antialias=True, background="w", foreground="k")
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for fig in figures:
        width, height = getattr(fig, "size", None) or size
        plot = pg.PlotWidget()
        plot.resize(width, height)
        item = plot.getPlotItem()
        item.setTitle(fig.title, size="13pt")
        item.setLabel("bottom", fig.x_label)
        item.setLabel("left", fig.y_label)
        item.showGrid(x=True, y=True, alpha=0.2)
        if len(fig.series) > 1:
            item.addLegend(offset=(-10, 10))
        if not fig.y_si_prefix:
            item.getAxis("left").enableAutoSIPrefix(False)
        for i, s in enumerate(fig.series):
            color = s.color if isinstance(s.color, str) else PALETTE[(i if s.color is None else s.color) % len(PALETTE)]
            name = s.name or None  # unnamed series stay out of the legend
            if s.kind == "scatter":
                item.plot(s.x, s.y, pen=None, symbol="o", symbolSize=max(3, s.width + 1), symbolPen=None,
                          symbolBrush=pg.mkBrush(color), name=name)
            else:
                item.plot(s.x, s.y, pen=pg.mkPen(color, width=s.width), name=name)
        if fig.equal_aspect:
            item.setAspectLocked(True)
        plot.show()  # lay out title and axes before exporting (offscreen, nothing appears)
        app.processEvents()
        exporter = pyqtgraph.exporters.ImageExporter(item)
        exporter.parameters()["width"] = width
        path = out / f"{fig.name}.png"
        exporter.export(str(path))
        plot.close()
        plot.deleteLater()
        paths.append(path)
    return paths
