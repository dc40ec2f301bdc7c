"""The simulator's video from a real source through OpenCV (`sim --camera FILE`): a video file written
here, decoded on the real path, sent at its own size and rate, shown by the console with its frame
rate and age; a source that does not open stops the simulator with one clear line."""

import subprocess
import sys

import cv2
import numpy as np
import pytest
import zenoh

from console.simproc import free_port
from console.wire import protocol as p
from console.wire.zenoh_config import session_config
from tests.helpers import SimProcess, make_model, wait_for

pytestmark = pytest.mark.system

W, H, N = 320, 240, 45  # the file: 45 frames at 30 fps, 1.5 s; each a grey level of its own


def level(k: int) -> int:
    return 20 + 5 * k


@pytest.fixture
def video(tmp_path):
    path = tmp_path / "scope.avi"
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (W, H))
    assert out.isOpened()
    for k in range(N):
        out.write(np.full((H, W, 3), level(k), np.uint8))
    out.release()
    return path


def test_frames_from_a_video_file_reach_the_console_at_their_size_in_order_and_loop(robot_id, tmp_path, video):
    override = tmp_path / "camera.toml"
    override.write_text(f"[camera]\nsource = {str(video)!r}\n")
    sim = SimProcess(robot_id, config=override)
    sim.start()
    frames: list[p.CameraFrame] = []
    session = zenoh.open(session_config(connect=[sim.endpoint]))
    sub = session.declare_subscriber(p.Keys(robot_id).camera,
                                     lambda s: frames.append(p.decode(p.CameraFrame, s.payload.to_bytes())))
    model = make_model(sim, take_control_on_connect=False)
    try:
        wait_for(model, lambda: len(frames) >= 2 * N + 10, 30, "two passes of the file")
        wait_for(model, lambda: model.video.latest is not None and model.video.fps() > 0, 5, "the console's video")
        assert {(f.width, f.height) for f in frames} == {(W, H)}
        levels = [int(round(cv2.imdecode(np.frombuffer(f.jpeg, np.uint8), cv2.IMREAD_GRAYSCALE).mean()))
                  for f in frames]
        index = [min(range(N), key=lambda k: abs(level(k) - v)) for v in levels]
        assert all(abs(level(k) - v) <= 2 for k, v in zip(index, levels)), "each frame is one of the file's"
        steps = np.diff(index) % N
        assert np.all(steps >= 1), "in the file's order, never repeated"
        assert np.count_nonzero(np.diff(index) < 0) >= 1, "from the start again at the file's end"
        assert np.mean(steps == 1) > 0.9, "frames are dropped only now and then"
        assert model.video.latest.image.shape == (H, W, 3)
        stamps = np.array([f.stamp for f in frames])
        rate = (len(stamps) - 1) / (stamps[-1] - stamps[0])
        assert 20.0 < rate <= 31.0, f"{rate:.1f} frames/s (the simulator's camera fps is 30)"
        assert model.video.age_ms() is not None and not model.video.stale
    finally:
        model.close()
        sub.undeclare()
        session.close()
        sim.stop()


def test_a_camera_source_that_does_not_open_is_one_line_and_exit_1(tmp_path):
    missing = tmp_path / "no-such-video.avi"
    run = subprocess.run([sys.executable, "-m", "console.cli", "--log-level", "WARNING", "sim", "--listen",
                          f"tcp/127.0.0.1:{free_port()}", "--camera", str(missing)], capture_output=True, text=True, timeout=60)
    assert run.returncode == 1, run.stderr
    assert f"camera source '{missing}' does not open (not a video file OpenCV can read)" in run.stderr
