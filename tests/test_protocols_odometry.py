"""epc.metrics.odometry, pinned by hand-derived numbers: step errors, the 5-frame snippet ATE, KITTI's
segment errors, the trajectory ATE / RPE, the alignments and Umeyama's method.
"""
import math

import numpy as np
import pytest

from epc import metrics as ev
from protocol_cases import straight_poses


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_step_errors_by_hand():
    # True steps of 1, 2 and 0 m along z; estimates: 0.5 m along z, 2 m along x, 0.3 m along y.
    true = np.tile(np.eye(4), (3, 1, 1))
    true[:, 2, 3] = [1.0, 2.0, 0.0]
    est = np.tile(np.eye(4), (3, 1, 1))
    est[0, 2, 3], est[1, 0, 3], est[2, 1, 3] = 0.5, 2.0, 0.3
    r = ev.step_errors(true, est)
    # Errors 0.5, sqrt(8), 0.3: median 0.5. Ratios over the moving steps only: 0.5 and 1 (10th / 90th
    # percentiles by linear interpolation: 0.55 and 0.95); a scale error alone would leave the ATE at 0.
    assert r["step_error_median"] == pytest.approx(0.5, rel=1e-12)
    assert r["step_ratio_p10"] == pytest.approx(0.55, rel=1e-12)
    assert r["step_ratio_p90"] == pytest.approx(0.95, rel=1e-12)
    assert ev.step_errors(true, true)["step_error_median"] == 0.0
    with pytest.raises(ValueError, match="est_steps"):
        ev.step_errors(true, est[:2])


def test_ate_5frame_sequence_mean_std_by_hand():
    gt = straight_poses(6, 1.0)
    est = gt.copy()
    est[5, 0, 3] = 1.0        # snippet 0 (frames 0-4) exact; snippet 1 (frames 1-5) has a 1 m lateral error
    r = ev.ate_5frame_sequence(gt, est)
    # snippet 1: gt z = 0..4, pred the same plus x = 1 at the end; scale 30 / 31;
    # residuals (s - 1) z and s: sum = 30 / 961 + 900 / 961; ate = sqrt(930) / 31 / 5.
    a = math.sqrt(930) / 31 / 5
    assert r["n_snippets"] == 2.0
    assert r["ate_mean"] == pytest.approx(a / 2, rel=1e-12) and r["ate_std"] == pytest.approx(a / 2, rel=1e-12)
    assert ev.ATE_SNIPPET_LEN == 5


def test_ate_5frame_snippets_in_their_first_frame():
    # A turning trajectory and the same trajectory seen from another world frame: identical snippets.
    n = 7
    gt = np.tile(np.eye(4), (n, 1, 1))
    for k in range(n):
        gt[k, :3, :3] = _rz(0.3 * k)
        gt[k, :3, 3] = (2.0 * math.cos(0.3 * k), 2.0 * math.sin(0.3 * k), 0.5 * k)
    A = np.eye(4)
    A[:3, :3], A[:3, 3] = _rz(1.1), (5.0, -3.0, 2.0)
    r = ev.ate_5frame_sequence(gt, A[None] @ gt)
    assert r["ate_mean"] == pytest.approx(0, abs=1e-12) and r["n_snippets"] == 3.0
    # Positions in world coordinates would not agree: the first-frame re-expression matters.
    w = ev.ate_5frame(gt[:5, :3, 3], (A[None] @ gt)[:5, :3, 3])["ate"]
    assert w > 0.1


def test_ate_5frame_divides_after_the_root():
    gt = np.zeros((5, 3))
    gt[:, 2] = np.arange(5.0)
    pred = gt.copy()
    pred[2, 1] = 2.0          # scale stays sum(gt p) / sum(p^2) = 30 / 34
    s = 30 / 34
    resid = (s - 1) ** 2 * 30 + (s * 2) ** 2
    assert ev.ate_5frame(gt, pred)["ate"] == pytest.approx(math.sqrt(resid) / 5, rel=1e-12)


def test_ate_5frame_first_position_offset_not_removed():
    # SfMLearner aligns the first positions only; the scale is then fitted about the origin.
    gt = np.array([[1.0, 0.0, k] for k in range(5)])
    pred = np.array([[0.0, 0.0, 2.0 * k] for k in range(5)])
    # p = (1, 0, 2k); s = (5 + 60) / (5 + 120) = 0.52; residuals (-0.48, 0, 0.04 k): 5 * 0.2304 + 0.0016 * 30.
    assert ev.ate_5frame(gt, pred)["ate"] == pytest.approx(math.sqrt(1.2) / 5, rel=1e-12)


def test_kitti_odometry_rotation_error_deg_per_100m():
    # Rolling about the direction of travel: E = Rz(-alpha (l - f)), no translation error.
    n, alpha = 1000, 1e-4
    gt = straight_poses(n, 1.0)
    est = gt.copy()
    for k in range(n):
        est[k, :3, :3] = _rz(alpha * k)
    r = ev.kitti_odometry_errors(gt, est)
    per_segment = [alpha * (L + 1) / L for L in ev.ODOM_SEGMENT_LENGTHS for _ in range((n - L - 2) // 10 + 1)]
    assert r["n_segments"] == len(per_segment)
    assert r["r_err"] == pytest.approx(np.mean(per_segment) * 180 / math.pi * 100, rel=1e-7)
    assert r["t_err"] == pytest.approx(0, abs=1e-9)
    assert ev.ODOM_SEGMENT_LENGTHS == (100, 200, 300, 400, 500, 600, 700, 800) and ev.ODOM_STEP_FRAMES == 10


def test_trajectory_ate_and_rpe_by_hand():
    gt = straight_poses(3, 0.0)
    gt[1, 0, 3], gt[2, 0, 3] = 1.0, 2.0
    est = gt.copy()
    est[1, :3, :3] = _rz(0.2)
    est[1, 1, 3] = 2.0                                   # frame 1: off by 2 m in y, rotated 0.2 rad
    step = np.eye(4)
    step[0, 3] = 1.0
    est[2] = est[1] @ step                               # frame 1 -> 2 exact
    # RPE: pair 0-1 err = [Rz(0.2) | (0, 2, 0)], pair 1-2 err = I.
    r = ev.relative_pose_errors(gt, est)
    assert r["rpe_trans"] == pytest.approx(1.0, rel=1e-12)
    assert r["rpe_rot"] == pytest.approx(math.degrees(0.2) / 2, rel=1e-9)
    e2 = est[2, :3, 3] - gt[2, :3, 3]
    a = ev.trajectory_ate(gt, est)["ate_rmse"]
    assert a == pytest.approx(math.sqrt((0 + 4 + (e2 ** 2).sum()) / 3), rel=1e-12)


def test_alignment_scale_formulas():
    gt = np.tile(np.eye(4), (3, 1, 1))
    gt[1, :3, 3], gt[2, :3, 3] = (2.0, 0.0, 0.0), (0.0, 3.0, 0.0)
    est = np.tile(np.eye(4), (3, 1, 1))
    est[1, :3, 3], est[2, :3, 3] = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0)
    est[2, :3, :3] = _rz(0.5)
    aligned, info = ev.align_trajectory(gt, est, "scale")
    assert info["scale"] == 2.5                           # (2 + 3) / (1 + 1)
    np.testing.assert_array_equal(aligned[:, :3, 3], est[:, :3, 3] * 2.5)
    np.testing.assert_array_equal(aligned[:, :3, :3], est[:, :3, :3])
    # Sim(3) scale only (scale_7dof) and SE(3) (6dof) on an exact similarity.
    rng = np.random.default_rng(5)
    g = np.tile(np.eye(4), (10, 1, 1))
    g[:, :3, 3] = rng.normal(size=(10, 3)) * 5
    R, t, c = _rz(0.7), np.array([1.0, 2.0, -1.0]), 3.0
    e = g.copy()
    e[:, :3, 3] = (g[:, :3, 3] - t) @ R / c
    al, info = ev.align_trajectory(g, e, "scale_7dof")
    assert info["scale"] == pytest.approx(c, rel=1e-12)
    np.testing.assert_allclose(al[:, :3, 3], e[:, :3, 3] * c, rtol=1e-12)
    e6 = g.copy()
    e6[:, :3, 3] = (g[:, :3, 3] - t) @ R
    e6[:, :3, :3] = R.T[None] @ g[:, :3, :3]
    al, info = ev.align_trajectory(g, e6, "6dof")
    assert info["scale"] == 1.0 and np.allclose(al, g, atol=1e-12)


def test_umeyama_handles_a_reflection():
    # Points on a plane mirrored: the best rotation (det +1) is not the reflection.
    x = np.array([[1.0, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]]).T
    y = x.copy()
    y[0] *= -1
    R, t, c = ev.umeyama_alignment(x, y, with_scale=True)
    assert np.linalg.det(R) == pytest.approx(1.0)
    # Covariance diag(-1/2, 1/2, 0), sigma_x = 1: the sign flip lands on the zero singular value,
    # R = diag(-1, 1, -1), c = (1/2 + 1/2) / 1 = 1.
    np.testing.assert_allclose(R, np.diag([-1.0, 1.0, -1.0]), atol=1e-12)
    assert c == pytest.approx(1.0) and np.allclose(t, 0)
    R, t, c = ev.umeyama_alignment(x, 2 * x + 1, with_scale=True)
    assert c == pytest.approx(2.0) and np.allclose(R, np.eye(3)) and np.allclose(t, 1.0)


def test_umeyama_scale_with_reflection_sign():
    # y mirrors x in its first axis (non-planar points): cov = diag(-1/3, 4/3, 3), sigma_x = 14/3; the best
    # rotation is I with the sign flip on the smallest singular value: c = (3 + 4/3 - 1/3) / (14/3) = 6/7.
    x = np.array([[1.0, 0, 0], [-1, 0, 0], [0, 2, 0], [0, -2, 0], [0, 0, 3], [0, 0, -3]]).T
    y = x * np.array([[-1.0], [1.0], [1.0]])
    R, t, c = ev.umeyama_alignment(x, y, with_scale=True)
    np.testing.assert_allclose(R, np.eye(3), atol=1e-12)
    assert c == pytest.approx(6 / 7, rel=1e-12) and np.allclose(t, 0)


def test_odometry_toolbox_re_expresses_in_the_first_estimated_frame():
    # The estimate in another world frame (A @ P): after re-expression in its first frame it is the GT.
    n = 30
    gt = np.tile(np.eye(4), (n, 1, 1))
    for k in range(n):
        gt[k, :3, :3] = _rz(0.05 * k)
        gt[k, :3, 3] = (0.1 * k * k, 0.5 * k, 2.0 * k)
    A = np.eye(4)
    A[:3, :3], A[:3, 3] = _rz(0.9), (10.0, -4.0, 3.0)
    r = ev.odometry_toolbox_eval(gt, A[None] @ gt, align=None)
    assert r["ate_rmse"] == pytest.approx(0, abs=1e-9) and r["rpe_trans"] == pytest.approx(0, abs=1e-9)
    assert r["scale"] == 1.0
