"""Draw the application icon: an airway tree with the scope tip in one bronchus, in the dark theme.

Writes resources/icons/app.png (256 px) and resources/icons/app.ico (16-256 px; an .ico may hold
PNG images directly, so the header is written by hand). Run: python packaging/make_icon.py
"""

from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np

OUT = Path(__file__).resolve().parents[1] / "resources" / "icons"
SIZES = (16, 24, 32, 48, 64, 128, 256)
S = 1024  # drawn at 4x the largest size, then reduced with area averaging (antialiasing)


def bgra(hex_rgb: str, alpha: int = 255) -> tuple[int, int, int, int]:
    r, g, b = (int(hex_rgb[i:i + 2], 16) for i in (1, 3, 5))
    return (b, g, r, alpha)


def draw() -> np.ndarray:
    img = np.zeros((S, S, 4), np.uint8)
    # Rounded square tile: the window background (#0d1117) with the panel border colour.
    r, m = 190, 40
    tile = np.zeros((S, S), np.uint8)
    cv2.rectangle(tile, (m + r, m), (S - m - r, S - m), 255, -1)
    cv2.rectangle(tile, (m, m + r), (S - m, S - m - r), 255, -1)
    for cx, cy in ((m + r, m + r), (S - m - r, m + r), (m + r, S - m - r), (S - m - r, S - m - r)):
        cv2.circle(tile, (cx, cy), r, 255, -1, cv2.LINE_AA)
    img[tile > 0] = bgra("#0d1117")
    ring = cv2.subtract(tile, cv2.erode(tile, np.ones((25, 25), np.uint8)))
    img[ring > 0] = bgra("#263040")
    img[..., 3] = tile

    def seg(p, q, width, colour):
        cv2.line(img, p, q, colour, width, cv2.LINE_AA)
        cv2.circle(img, p, width // 2, colour, -1, cv2.LINE_AA)
        cv2.circle(img, q, width // 2, colour, -1, cv2.LINE_AA)

    airway = bgra("#58a6ff")
    # Trachea, two main bronchi (the right one steeper and shorter, as in life), lobar branches.
    top, carina = (512, 150), (512, 470)
    right, left = (330, 650), (720, 620)
    seg(top, carina, 120, airway)
    seg(carina, right, 88, airway)
    seg(carina, left, 80, airway)
    for a, b in ((right, (250, 860)), (right, (430, 850)), (left, (640, 860)), (left, (850, 800))):
        seg(a, b, 56, airway)
    # The bronchoscope: a dark core down the trachea into the left bronchus, tip in amber.
    scope = bgra("#0d1117")
    seg((512, 120), carina, 40, scope)
    seg(carina, (680, 590), 34, scope)
    cv2.circle(img, (690, 598), 40, bgra("#d29922"), -1, cv2.LINE_AA)
    img[..., 3] = np.where(tile > 0, img[..., 3], 0)
    return img


def png(img: np.ndarray, size: int) -> bytes:
    small = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
    ok, data = cv2.imencode(".png", small)
    assert ok
    return data.tobytes()


def ico(images: dict[int, bytes]) -> bytes:
    """ICONDIR + one ICONDIRENTRY per image (width/height 0 means 256), then the PNG data."""
    head = struct.pack("<HHH", 0, 1, len(images))
    offset = len(head) + 16 * len(images)
    entries, blobs = b"", b""
    for size, data in images.items():
        entries += struct.pack("<BBBBHHII", size % 256, size % 256, 0, 0, 1, 32, len(data), offset)
        blobs += data
        offset += len(data)
    return head + entries + blobs


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    img = draw()
    images = {s: png(img, s) for s in SIZES}
    (OUT / "app.png").write_bytes(images[256])
    (OUT / "app.ico").write_bytes(ico(images))
    print(f"wrote {OUT / 'app.png'} and {OUT / 'app.ico'} ({', '.join(map(str, SIZES))} px)")


if __name__ == "__main__":
    main()
