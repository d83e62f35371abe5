"""Small inputs of the protocol tests (tests/test_protocols_*.py), which pin every constant and
equation of the evaluation protocols by hand-derived numbers.

Each case there is built so that a plausible wrong formula gives a different number: errors that
are not symmetric, medians that differ from means, values on both sides of (and exactly on) every
threshold, crop bounds where int() and round() disagree, confusion matrices with unequal classes."""
import numpy as np


def row(*values):
    """A (1, n) float64 array: the protocols want 2-D maps."""
    return np.array([values], dtype=np.float64)


def straight_poses(n, step):
    """n camera-to-world poses (n, 4, 4) moving `step` metres along z per frame, no rotation."""
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, 2, 3] = np.arange(n) * step
    return P
