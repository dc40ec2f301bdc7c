"""The real window on the real simulator (offscreen), for every ui test."""

import gc
from contextlib import contextmanager

import pytest

from tests.helpers import make_model
from ui.app import build_window, make_app
from ui.tour import pump


@pytest.fixture
def window(sim, qapp):
    with shown_window(make_model(sim)) as win:
        yield win


@contextmanager
def shown_window(model, replay=None):
    """The real window on `model` (with `replay`, its ReplayLink), shown at 1280×800; when done the
    model is closed and the window freed."""
    make_app(headless=True)  # the theme
    win = build_window(model, replay=replay)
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
