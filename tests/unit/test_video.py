"""The console's video feed: under a burst the newest frame wins, frames are dropped, never queued."""

import time

import cv2
import numpy as np

from console.video import VideoFeed
from console.wire import protocol as p


def _frame(seq: int, size: int = 400) -> p.CameraFrame:
    image = np.full((size, size, 3), seq % 256, np.uint8)
    cv2.putText(image, str(seq), (20, 200), cv2.FONT_HERSHEY_SIMPLEX, 4, (255, 255, 255), 8)
    ok, jpeg = cv2.imencode(".jpg", image)
    assert ok
    return p.CameraFrame(v=p.PROTOCOL_VERSION, seq=seq, stamp=time.time(), width=size, height=size, jpeg=jpeg.tobytes())


def _settle(feed: VideoFeed, seq: int) -> None:
    end = time.monotonic() + 5.0
    while (feed.latest is None or feed.latest.seq != seq) and time.monotonic() < end:
        time.sleep(0.005)


def test_a_burst_is_dropped_down_to_the_newest_frame():
    frames = [_frame(i) for i in range(1, 201)]
    feed = VideoFeed()
    try:
        for f in frames:  # far faster than one decode per offer (~1 ms each)
            feed.offer(f)
        _settle(feed, 200)
        assert feed.latest.seq == 200  # the newest is what is shown
        assert feed.received == 200
        assert feed.dropped > 100 and feed.decoded + feed.dropped == 200
        assert feed.latest.image.shape == (400, 400, 3)
    finally:
        feed.close()


def test_a_frame_that_is_not_a_jpeg_is_counted_and_the_last_good_one_stays():
    feed = VideoFeed()
    try:
        feed.offer(_frame(1))
        _settle(feed, 1)
        feed.offer(p.CameraFrame(v=p.PROTOCOL_VERSION, seq=2, stamp=time.time(), width=400, height=400,
                                 jpeg=b"not a jpeg"))
        end = time.monotonic() + 5.0
        while feed.bad == 0 and time.monotonic() < end:
            time.sleep(0.005)
        assert feed.bad == 1 and feed.latest.seq == 1
    finally:
        feed.close()


def test_age_and_stale_follow_the_capture_stamp():
    now = [1000.0]
    feed = VideoFeed(clock=lambda: now[0])
    try:
        assert feed.stale and feed.age_ms() is None
        f = _frame(1)
        feed.offer(p.CameraFrame(v=f.v, seq=1, stamp=999.95, width=f.width, height=f.height, jpeg=f.jpeg))
        _settle(feed, 1)
        assert abs(feed.age_ms() - 50.0) < 1e-6 and not feed.stale
        now[0] = 1000.2
        assert feed.stale  # 250 ms > STALE_MS
    finally:
        feed.close()
