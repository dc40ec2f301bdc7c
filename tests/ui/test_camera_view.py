"""The bronchoscope video in the real window, from the real simulator's camera over zenoh."""

import numpy as np

from ui.tour import Touch, pump, wait_until


def test_camera_frames_are_painted_change_as_the_scope_advances_and_go_stale_when_the_robot_goes(window, sim):
    win, model = window, window.model
    view = win.camera_view
    assert win.left_views.currentWidget() is win.scope_page and view.isVisible(), "the camera is the default view"
    assert wait_until(lambda: view.painted_seq > 10, 10), "frames reach the screen"
    pump(1200)  # a full second of video for the rate
    assert 20 <= model.video.fps() <= 35
    assert model.video.age_ms() < 200 and not model.video.stale
    first = model.video.latest.image.astype(float)
    grab = view.grab().toImage()
    assert grab.width() >= 360
    # Advancing the scope moves the camera down the trachea
    from console import commands as c
    from console.wire.protocol import ActionName

    model.submit(c.RequestAction(ActionName.ENABLE))
    assert wait_until(lambda: model.state == "READY", 5)
    model.submit(c.RequestAction(ActionName.HOME))
    assert wait_until(lambda: model.status.homed and model.state == "READY", 10)
    model.submit(c.JogPress("axial", 1))
    pump(1500)
    model.submit(c.JogRelease("axial", 1))
    assert wait_until(lambda: model.state == "READY", 5)
    pump(300)
    moved = model.video.latest.image.astype(float)
    assert np.abs(moved - first).mean() > 3, "advancing changes the view"
    sim.kill()
    assert wait_until(lambda: model.video.stale, 2), "the newest frame ages past 200 ms"
    seq = view.painted_seq
    pump(300)
    assert view.painted_seq == seq, "no new frames once the robot is gone"


def test_frames_are_not_decoded_while_another_page_is_shown(window):
    win, video = window, window.model.video
    assert wait_until(lambda: win.camera_view.painted_seq > 5, 10), "frames reach the screen"
    Touch(win).tap(win.view_buttons["Axes"])
    assert not win.camera_view.isVisible()
    pump(100)
    received, decoded = video.received, video.decoded
    pump(700)
    assert video.received - received >= 10, "frames still arrive"
    assert video.decoded == decoded, "none decoded while nobody sees them"
    Touch(win).tap(win.view_buttons["Camera"])
    assert wait_until(lambda: video.decoded > decoded and not video.stale, 1), "shown again: the newest is decoded"
    seq = win.camera_view.painted_seq
    assert wait_until(lambda: win.camera_view.painted_seq > seq, 1)
