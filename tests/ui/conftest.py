"""The real window on the real simulator (offscreen), for every ui test."""

import pytest

from tests.helpers import make_model
from ui.app import build_window, make_app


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
