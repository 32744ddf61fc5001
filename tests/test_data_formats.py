"""File formats against hand-built files and an independent PNG decoder (imageio)."""

import struct
import zlib

import cv2
import imageio.v3 as iio
import numpy as np
import pytest

from sand_jax.data import formats as F
from sand_jax.data.record import DataError


def test_image_round_trip_keeps_rgb_order(tmp_path):
    rgb = np.zeros((4, 5, 3), np.uint8)
    rgb[..., 0] = 200  # Pure-ish red.
    rgb[1, 2] = [10, 20, 30]
    F.write_image(tmp_path / "a.png", rgb)
    np.testing.assert_array_equal(iio.imread(tmp_path / "a.png"), rgb)  # Independent decoder.
    got = F.read_image(tmp_path / "a.png")
    assert got.dtype == np.float32 and got.shape == (4, 5, 3)
    np.testing.assert_allclose(got * 255, rgb, atol=1e-3)
    grey = np.arange(20, dtype=np.uint8).reshape(4, 5)
    cv2.imwrite(str(tmp_path / "g.png"), grey)
    np.testing.assert_allclose(F.read_image(tmp_path / "g.png")[..., 2] * 255, grey, atol=1e-3)


def test_image_errors_name_the_file(tmp_path):
    with pytest.raises(DataError, match="missing file.*nope.png"):
        F.read_image(tmp_path / "nope.png")
    (tmp_path / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(DataError, match="bad.png"):
        F.read_image(tmp_path / "bad.png")


def test_kitti_disparity_png(tmp_path):
    raw = np.array([[0, 256 * 12 + 128], [1, 65535]], np.uint16)
    cv2.imwrite(str(tmp_path / "d.png"), raw)
    disp, valid = F.read_kitti_disparity(tmp_path / "d.png")
    np.testing.assert_allclose(disp, [[0, 12.5], [1 / 256, 65535 / 256]])
    np.testing.assert_array_equal(valid, [[False, True], [True, True]])
    F.write_kitti_disparity(tmp_path / "e.png", np.array([[3.25, np.inf], [0.001, 7.0]]),
                            valid=np.array([[True, True], [True, False]]))
    np.testing.assert_array_equal(iio.imread(tmp_path / "e.png"), [[832, 0], [1, 0]])
    with pytest.raises(DataError, match="single-channel uint16"):
        cv2.imwrite(str(tmp_path / "rgb.png"), np.zeros((2, 2, 3), np.uint8))
        F.read_kitti_disparity(tmp_path / "rgb.png")


def _png16_rgb(path, rgb):
    """A minimal 16-bit RGB PNG encoder (big-endian samples, filter 0): an independent writer."""
    h, w, _ = rgb.shape
    rows = b"".join(b"\x00" + rgb[y].astype(">u2").tobytes() for y in range(h))

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", w, h, 16, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))


def test_kitti_flow_png_channel_order(tmp_path):
    # The KITTI devkit stores u in the PNG's red channel, v in green, validity in blue.
    rgb = np.zeros((2, 3, 3), np.uint16)
    rgb[..., 0] = 2**15 + 64 * 1.5  # u = 1.5
    rgb[..., 1] = 2**15 - 64 * 2  # v = -2
    rgb[..., 2] = 1
    rgb[1, 2, 2] = 0
    _png16_rgb(tmp_path / "f.png", rgb)
    flow, valid = F.read_kitti_flow(tmp_path / "f.png")
    np.testing.assert_allclose(flow[0, 0], [1.5, -2])
    assert valid.sum() == 5 and not valid[1, 2]
    F.write_kitti_flow(tmp_path / "g.png", flow, valid)
    back, back_valid = F.read_kitti_flow(tmp_path / "g.png")
    np.testing.assert_array_equal(back[valid], flow[valid])
    np.testing.assert_array_equal(back_valid, valid)
    # cv2 hands channels over as BGR, so the red (u) plane is its last channel.
    raw = cv2.imread(str(tmp_path / "g.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(raw[..., ::-1][valid], rgb[valid])


def _pfm_bytes(kind, rows_top_first, little):
    h, w = rows_top_first.shape[:2]
    fmt = "<" if little else ">"
    body = b"".join(struct.pack(fmt + "f", v) for v in rows_top_first[::-1].reshape(-1))
    return kind + b"\n" + f"{w} {h}\n".encode() + (b"-1.0\n" if little else b"1.0\n") + body


@pytest.mark.parametrize("little", [True, False])
def test_pfm_read_hand_built(tmp_path, little):
    a = np.array([[1.0, 2.0, np.inf], [4.0, 5.0, 6.0]], np.float32)
    (tmp_path / "a.pfm").write_bytes(_pfm_bytes(b"Pf", a, little))
    np.testing.assert_array_equal(F.read_pfm(tmp_path / "a.pfm"), a)
    c = np.arange(12, dtype=np.float32).reshape(2, 2, 3)
    (tmp_path / "c.pfm").write_bytes(_pfm_bytes(b"PF", c, little))
    np.testing.assert_array_equal(F.read_pfm(tmp_path / "c.pfm"), c)
    F.write_pfm(tmp_path / "w.pfm", a, little_endian=little)
    assert (tmp_path / "w.pfm").read_bytes() == _pfm_bytes(b"Pf", a, little)


def test_pfm_errors(tmp_path):
    (tmp_path / "x.pfm").write_bytes(b"P6\n2 2\n255\n")
    with pytest.raises(DataError, match="x.pfm.*not a PFM"):
        F.read_pfm(tmp_path / "x.pfm")
    (tmp_path / "t.pfm").write_bytes(_pfm_bytes(b"Pf", np.ones((3, 3), np.float32), True)[:-4])
    with pytest.raises(DataError, match="t.pfm.*truncated"):
        F.read_pfm(tmp_path / "t.pfm")


def test_flo_hand_built_and_round_trip(tmp_path):
    flow = np.array([[[1.0, -2.0], [0.5, 3.0], [1e10, 1e10]]], np.float32)  # 1 x 3
    raw = struct.pack("<f", 202021.25) + struct.pack("<ii", 3, 1) + flow.astype("<f4").tobytes()
    (tmp_path / "a.flo").write_bytes(raw)
    got, valid = F.read_flo(tmp_path / "a.flo")
    np.testing.assert_array_equal(got[0, :2], flow[0, :2])
    np.testing.assert_array_equal(valid, [[True, True, False]])
    F.write_flo(tmp_path / "b.flo", got, valid)
    assert (tmp_path / "b.flo").read_bytes() == raw
    (tmp_path / "c.flo").write_bytes(struct.pack("<f", 1.0) + raw[4:])
    with pytest.raises(DataError, match="c.flo.*magic"):
        F.read_flo(tmp_path / "c.flo")
    (tmp_path / "d.flo").write_bytes(raw[:-4])
    with pytest.raises(DataError, match="d.flo.*truncated"):
        F.read_flo(tmp_path / "d.flo")


def test_velodyne_bin(tmp_path):
    pts = np.array([[1.5, -2, 3, 0.25], [4, 5, 6, 1]], np.float32)
    F.write_velodyne(tmp_path / "000000.bin", pts)
    assert (tmp_path / "000000.bin").read_bytes() == pts.astype("<f4").tobytes()
    np.testing.assert_array_equal(F.read_velodyne(tmp_path / "000000.bin"), pts)
    (tmp_path / "bad.bin").write_bytes(pts.tobytes()[:-3])
    with pytest.raises(DataError, match=r"bad.bin.*29 bytes"):
        F.read_velodyne(tmp_path / "bad.bin")


def test_kitti_text_files(tmp_path):
    p = [np.arange(12.0).reshape(3, 4) + k for k in range(4)]
    tr = np.arange(12.0).reshape(3, 4) * -1
    F.write_kitti_calib(tmp_path / "calib.txt", p, tr)
    calib = F.read_kitti_calib(tmp_path / "calib.txt")
    np.testing.assert_array_equal(calib["P2"], p[2])
    np.testing.assert_array_equal(calib["Tr"], tr)
    # A hand-written file in the official layout (KITTI's own has no other keys).
    (tmp_path / "c2.txt").write_text(
        "".join(f"P{k}: " + " ".join(["1"] * 12) + "\n" for k in range(4)) + "Tr: " + " ".join(["2"] * 12) + "\n"
    )
    assert F.read_kitti_calib(tmp_path / "c2.txt")["Tr"].sum() == 24
    (tmp_path / "notr.txt").write_text("".join(f"P{k}: " + " ".join(["1"] * 12) + "\n" for k in range(4)))
    with pytest.raises(DataError, match="notr.txt.*Tr"):
        F.read_kitti_calib(tmp_path / "notr.txt")
    (tmp_path / "short.txt").write_text("P0: 1 2 3\n")
    with pytest.raises(DataError, match="short.txt:1.*12"):
        F.read_kitti_calib(tmp_path / "short.txt")

    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, 2, 3] = [0, 1.25, 2.5]
    F.write_kitti_poses(tmp_path / "00.txt", poses)
    assert (tmp_path / "00.txt").read_text().splitlines()[1].split()[11] == "1.250000000000e+00"
    np.testing.assert_array_equal(F.read_kitti_poses(tmp_path / "00.txt"), poses)
    (tmp_path / "empty.txt").write_text("\n")
    with pytest.raises(DataError, match="empty.txt.*no poses"):
        F.read_kitti_poses(tmp_path / "empty.txt")

    F.write_kitti_times(tmp_path / "times.txt", [0.0, 0.1036])
    np.testing.assert_allclose(F.read_kitti_times(tmp_path / "times.txt"), [0.0, 0.1036])

    # A binary file where a text file belongs: one DataError naming it and the first bad byte.
    (tmp_path / "binary.txt").write_bytes(b"P0: 1\n\x89PNG\r\n")
    for reader in (F.read_kitti_calib, F.read_kitti_poses, F.read_kitti_times):
        with pytest.raises(DataError, match=r"binary.txt: not a text file \(byte b'\\x89' at offset 6"):
            reader(tmp_path / "binary.txt")


def test_read_depth(tmp_path):
    cv2.imwrite(str(tmp_path / "d.png"), np.array([[0, 5000], [2500, 65535]], np.uint16))
    np.testing.assert_allclose(
        F.read_depth(tmp_path / "d.png", depth_scale=5000), [[0, 1], [0.5, 13.107]]
    )
    with pytest.raises(DataError, match="d.png.*depth_scale"):
        F.read_depth(tmp_path / "d.png")
    np.save(tmp_path / "d.npy", np.array([[np.nan, 2.0], [-1, np.inf]], np.float32))
    np.testing.assert_array_equal(F.read_depth(tmp_path / "d.npy"), [[0, 2], [0, 0]])
    with pytest.raises(DataError, match="d.exr.*unsupported"):
        F.read_depth(tmp_path / "d.exr")
