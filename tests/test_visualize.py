"""epc.visualize's colour maps against colours derived here from their definitions: the Middlebury
flow colour wheel of Baker et al. (flow_to_color) and the ends of matplotlib's inferno
(colorize_depth)."""
import math

import numpy as np
import pytest

from epc.visualize import WHEEL, colorize_depth, flow_to_color

# The Middlebury wheel's segments (Baker et al., colorcode.cpp): red-yellow, yellow-green, green-cyan,
# cyan-blue, blue-magenta, magenta-red.
RY, YG, GC, CB, BM, MR = 15, 6, 4, 11, 13, 6
NCOLS = RY + YG + GC + CB + BM + MR
PRIMARIES = {"red": (0, (255, 0, 0)), "yellow": (RY, (255, 255, 0)), "green": (RY + YG, (0, 255, 0)),
             "cyan": (RY + YG + GC, (0, 255, 255)), "blue": (RY + YG + GC + CB, (0, 0, 255)),
             "magenta": (RY + YG + GC + CB + BM, (255, 0, 255))}
# matplotlib's inferno (_cm_listed._inferno_data), its first and last entries in [0, 1].
INFERNO_DARKEST = (0.001462, 0.000466, 0.013866)
INFERNO_BRIGHTEST = (0.988362, 0.998364, 0.644924)


def middlebury_wheel():
    """(NCOLS, 3) RGB entries as colorcode.cpp sets them, in integer arithmetic."""
    rows = [(255, 255 * i // RY, 0) for i in range(RY)]
    rows += [(255 - 255 * i // YG, 255, 0) for i in range(YG)]
    rows += [(0, 255, 255 * i // GC) for i in range(GC)]
    rows += [(0, 255 - 255 * i // CB, 255) for i in range(CB)]
    rows += [(255 * i // BM, 0, 255) for i in range(BM)]
    rows += [(255, 0, 255 - 255 * i // MR) for i in range(MR)]
    return np.array(rows, dtype=np.float64)


def flow_towards(index, radius=1.0):
    """The (1, 1, 2) flow whose angle lands on wheel entry `index` (may be fractional): the wheel
    position of (u, v) is (atan2(-v, -u) / pi + 1) / 2 * (NCOLS - 1)."""
    angle = math.pi * (2 * index / (NCOLS - 1) - 1)
    return np.array([[[-radius * math.cos(angle), -radius * math.sin(angle)]]])


def pixel(image):
    return tuple(int(c) for c in image[0, 0])


def luma(rgb):
    return 0.299 * rgb[0] + 0.587 * rgb[1] + 0.114 * rgb[2]


def test_flow_wheel_is_bakers_55_colours():
    reference = middlebury_wheel()
    assert WHEEL.shape == (NCOLS, 3) == (55, 3)
    # The integer entries of colorcode.cpp, less than one level apart where 255 i / n is not whole.
    assert np.abs(WHEEL * 255 - reference).max() < 1
    for index, colour in PRIMARIES.values():
        assert tuple(WHEEL[index] * 255) == colour


@pytest.mark.parametrize("name", list(PRIMARIES))
def test_flow_at_full_radius_on_a_primary_is_that_colour(name):
    index, colour = PRIMARIES[name]
    assert pixel(flow_to_color(flow_towards(index), max_magnitude=1.0)) == colour


def test_flow_right_left_and_up_at_full_radius():
    reference = middlebury_wheel()
    # Right (+u) is entry 0, pure red; left (-u) is entry 27, halfway round; up (-v) lies halfway between
    # entries 40 and 41. Each of these colours is a whole number in both the wheel and its blend.
    assert pixel(flow_to_color(np.array([[[1.0, 0.0]]]), max_magnitude=1.0)) == (255, 0, 0)
    assert pixel(flow_to_color(np.array([[[-1.0, 0.0]]]), max_magnitude=1.0)) == tuple(reference[27]) == (0, 209, 255)
    up = (reference[40] + reference[41]) / 2
    assert pixel(flow_to_color(np.array([[[0.0, -1.0]]]), max_magnitude=1.0)) == tuple(up) == (88, 0, 255)


def test_flow_saturation_white_at_zero_black_where_unknown():
    # Radius r blends the wheel's colour toward white: 1 - r (1 - colour); r = 1 / 5 of the largest finite
    # magnitude (the default max_magnitude) gives red at 255 (1 - 1/5) = 204 in green and blue.
    flow = np.array([[[5.0, 0.0], [1.0, 0.0], [0.0, 0.0], [np.nan, 0.0], [np.inf, 0.0], [0.0, -np.inf]]])
    colours = [tuple(int(c) for c in rgb) for rgb in flow_to_color(flow)[0]]
    assert colours == [(255, 0, 0), (255, 204, 204), (255, 255, 255), (0, 0, 0), (0, 0, 0), (0, 0, 0)]
    assert pixel(flow_to_color(np.array([[[1.0, 0.0]]]), max_magnitude=5.0)) == (255, 204, 204)
    # Beyond max_magnitude the colour stays saturated (colorcode.cpp darkens it by 0.75 instead).
    assert pixel(flow_to_color(np.array([[[10.0, 0.0]]]), max_magnitude=5.0)) == (255, 0, 0)


def test_depth_ends_are_infernos():
    # max_depth and nearer: the brightest end; infinitely far (inverse depth 0): the darkest end.
    brightest = tuple(round(255 * c) for c in INFERNO_BRIGHTEST)
    darkest = tuple(round(255 * c) for c in INFERNO_DARKEST)
    assert (brightest, darkest) == ((252, 255, 164), (0, 0, 4))
    image = colorize_depth(np.array([[1.0, 0.5, 1e12]]), max_depth=1.0)
    assert image.dtype == np.uint8 and image.shape == (1, 3, 3)
    assert [tuple(int(c) for c in rgb) for rgb in image[0]] == [brightest, brightest, darkest]


def test_depth_near_is_bright():
    image = colorize_depth(np.array([[1.0, 2.0, 4.0, 8.0, 16.0, 64.0]]), max_depth=1.0)
    lumas = [luma(rgb.astype(np.float64)) for rgb in image[0]]
    assert all(a > b for a, b in zip(lumas, lumas[1:]))


def test_depth_scale_is_the_inverse_depths_95th_percentile():
    # Depths 1..100 m: the 95th percentile of 1 / depth lies between 1/6 and 1/5, so exactly the five nearest
    # pixels (1 to 5 m) reach the brightest end.
    image = colorize_depth(np.arange(1.0, 101.0)[None])
    brightest = np.all(image[0] == [round(255 * c) for c in INFERNO_BRIGHTEST], axis=1)
    assert np.flatnonzero(brightest).tolist() == [0, 1, 2, 3, 4]
