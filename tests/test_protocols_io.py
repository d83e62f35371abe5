"""epc.data.io's benchmark file formats (KITTI flow and disparity PNGs, .flo), checked on bytes written
here by hand (cv2 / struct), not through the package's own writers.
"""
import struct

import cv2
import numpy as np

from epc.data import io
from protocol_cases import row


def test_kitti_flow_png_decoding_from_raw_values(tmp_path):
    # OpenCV's BGR = file order (valid, v, u) reversed: channel 0 = valid, 1 = v, 2 = u.
    bgr = np.zeros((1, 4, 3), np.uint16)
    bgr[0, 0] = (1, 2 ** 15 - 144, 2 ** 15 + 96)      # u = 1.5, v = -2.25
    bgr[0, 1] = (0, 40000, 40000)                     # invalid: flow reads 0
    bgr[0, 2] = (7, 65535, 0)                         # any B > 0 is valid; u = -512, v = 511.984375
    bgr[0, 3] = (1, 2 ** 15, 2 ** 15 + 1)             # u = 1/64
    path = str(tmp_path / "f.png")
    assert cv2.imwrite(path, bgr)
    flow, valid = io.read_kitti_flow_png(path)
    assert valid.tolist() == [[True, False, True, True]]
    assert flow[0].tolist() == [[1.5, -2.25], [0.0, 0.0], [-512.0, 511.984375], [1 / 64, 0.0]]


def test_kitti_flow_png_writer_raw_values(tmp_path):
    path = str(tmp_path / "w.png")
    flow = np.array([[[1.5, -2.25], [600.0, -600.0], [0.25, 0.0]]])
    io.write_kitti_flow_png(path, flow, np.array([[True, True, False]]))
    raw = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    assert raw[0].tolist() == [[1, 2 ** 15 - 144, 2 ** 15 + 96], [1, 0, 65535], [0, 0, 0]]


def test_kitti_disparity_png_decoding_from_raw_values(tmp_path):
    path = str(tmp_path / "d.png")
    assert cv2.imwrite(path, np.array([[0, 256, 1000, 65535, 1]], np.uint16))
    disp, valid = io.read_kitti_disparity_png(path)
    assert disp.tolist() == [[0.0, 1.0, 3.90625, 65535 / 256, 1 / 256]]
    assert valid.tolist() == [[False, True, True, True, True]]           # every value > 0 is valid
    io.write_kitti_disparity_png(path, row(2.5, 1 / 1024, 0.0, 300.0))
    # round(2.5 * 256) = 640; a tiny valid disparity stays valid (1); 0 = invalid; clip at 65535.
    assert cv2.imread(path, cv2.IMREAD_UNCHANGED).tolist() == [[640, 1, 0, 65535]]


def test_flo_layout_from_raw_bytes(tmp_path):
    w, h = 3, 2
    values = []
    for r in range(h):
        for c in range(w):
            values += [10.0 * r + c, -(10.0 * r + c) - 0.5]   # interleaved (u, v), row-major
    path = tmp_path / "a.flo"
    path.write_bytes(struct.pack("<fii", 202021.25, w, h) + struct.pack(f"<{2 * w * h}f", *values))
    flow = io.read_flo(str(path))
    assert flow.shape == (2, 3, 2)
    assert flow[1, 2].tolist() == [12.0, -12.5] and flow[0, 1].tolist() == [1.0, -1.5]
    io.write_flo(str(tmp_path / "b.flo"), flow)
    assert (tmp_path / "b.flo").read_bytes() == path.read_bytes()


def test_flo_unknown_threshold():
    f = np.array([[[9.9e8, 0.0], [1.1e9, 0.0], [0.0, -1.1e9], [1e9, 1e9], [np.inf, 0.0]]])
    assert io.flo_unknown_mask(f).tolist() == [[False, True, True, False, True]]  # |value| > 1e9
