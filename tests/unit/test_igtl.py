"""The OpenIGTLink encoder (console/igtl.py) against the protocol's layout, a bitwise CRC-64 and pyigtl's
decoder."""

from __future__ import annotations

import struct

import numpy as np
import pyigtl
import pytest

from console import igtl
from console.nav.kinematics import rotation_from_vector


def crc64_bitwise(data: bytes) -> int:
    """CRC-64/ECMA-182 one bit at a time (polynomial 0x42F0E1EBA9EA3693, no reflection, init and xorout 0)."""
    crc = 0
    for byte in data:
        crc ^= byte << 56
        for _ in range(8):
            crc = ((crc << 1) ^ 0x42F0E1EBA9EA3693) & (2**64 - 1) if crc >> 63 else (crc << 1) & (2**64 - 1)
    return crc


def decode(data: bytes):
    header = pyigtl.MessageBase.parse_header(data[:58])
    msg = pyigtl.MessageBase.create_message(header["message_type"])
    msg.unpack(header, data[58:58 + header["body_size"]])
    return header, msg


def test_the_header_has_the_protocols_layout_and_a_correct_crc():
    T = np.eye(4)
    data = igtl.transform("TipToAirway", T, 1797000000.25)
    version, kind, device, seconds, fraction, size, crc = struct.unpack(">H12s20sIIQQ", data[:58])
    body = data[58:]
    assert (version, kind.rstrip(b"\0"), device.rstrip(b"\0")) == (1, b"TRANSFORM", b"TipToAirway")
    assert (seconds, fraction) == (1797000000, 2**30) and size == len(body) == 48
    assert crc == crc64_bitwise(body)
    assert crc64_bitwise(b"123456789") == 0x6C40DF5F0B497347  # the catalogue's check value
    rng = np.random.default_rng(3)
    for n in (0, 1, 7, 300):
        blob = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert igtl.message("STRING", "x", blob, 0.0)[50:58] == struct.pack(">Q", crc64_bitwise(blob))


def test_a_transform_is_its_rotation_columns_then_the_translation():
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rotation_from_vector([0.3, -1.1, 0.4]), [12.5, -3.0, 250.0]
    data = igtl.transform("X", T, 0.0)
    values = struct.unpack(">12f", data[58:])
    assert np.allclose(values[:3], T[:3, 0]) and np.allclose(values[9:], T[:3, 3])
    assert np.allclose(decode(data)[1].matrix, T, atol=1e-5)


def test_points_and_an_image_decode_as_sent():
    rows = [igtl.Point("target", (1.0, 2.0, 3.0), 10.0, (230, 40, 40, 255), "target"),
            igtl.Point("route 0", (-4.5, 0.0, 99.0))]
    data = igtl.points("Plan", rows, 5.0)
    assert len(data) == 58 + 136 * 2
    _, msg = decode(data)
    assert msg.names == ["target", "route 0"] and msg.groups == ["target", ""]
    assert np.allclose(msg.positions, [(1, 2, 3), (-4.5, 0, 99)]) and msg.diameters == [10.0, 0.0]
    assert msg.rgba_colors[0] == (230, 40, 40, 255)

    rgb = np.random.default_rng(1).integers(0, 256, (30, 40, 3), dtype=np.uint8)
    data = igtl.image("Camera", rgb, 7.5, igtl.CAMERA_IJK_TO_RAS)
    assert len(data) == 58 + 72 + rgb.size
    _, msg = decode(data)
    assert msg.image.shape == (1, 30, 40, 3) and np.array_equal(msg.image[0], rgb)
    assert np.allclose(msg.ijk_to_world_matrix, igtl.CAMERA_IJK_TO_RAS) and msg.world_coordinate_system == "ras"


def test_device_names_fit_the_twenty_bytes():
    assert igtl.sensor_device("tip") == "TipToTracker" and igtl.sensor_device("reference") == "ReferenceToTracker"
    long = igtl.sensor_device("a_very_long_sensor_name")
    assert len(long.encode()) == 20 and long.endswith("ToTracker")
    with pytest.raises(ValueError, match="longer than OpenIGTLink's 20 bytes"):
        igtl.transform("TwentyOneCharactersXX", np.eye(4), 0.0)
