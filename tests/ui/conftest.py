"""The real window on the real simulator (offscreen), for every ui test."""

import gc

import pytest

from tests.helpers import make_model
from ui.app import build_window, make_app
from ui.tour import pump


@pytest.fixture
def window(sim, qapp):
    make_app(headless=True)  # the theme
    model = make_model(sim)
    win = build_window(model)
    win.resize(1280, 800)
    win.show()
    try:
        yield win
    finally:
        win.close()
        model.close()
        discard(win)


def discard(win) -> None:
    """Free the test's window: build_window froze the heap it made out of the collector's reach (the
    app keeps its window for life); here it goes, so the next test starts with no leftover widgets."""
    win.deleteLater()
    pump(20)
    gc.unfreeze()
    gc.collect()
