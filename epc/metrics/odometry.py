"""Odometry metrics: KITTI devkit t_err / r_err, kitti-odom-eval ATE / RPE with alignments, and
SfMLearner's 5-frame snippet ATE (docs/evaluation.md).

Poses are (N, 4, 4) camera-to-world matrices (KITTI pose files: T_w_ci, frame 0 = identity).
"""
import math

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from .common import _np, _same_shape

# KITTI odometry devkit and kitti-odom-eval: segment lengths (m) and the first-frame step.
ODOM_SEGMENT_LENGTHS = (100, 200, 300, 400, 500, 600, 700, 800)
ODOM_STEP_FRAMES = 10
# SfMLearner's snippet length for the ATE of the EPC++ table.
ATE_SNIPPET_LEN = 5
# Alignments offered by kitti-odom-eval (eval_odom.py --align).
ALIGNMENTS = ("scale", "scale_7dof", "6dof", "7dof")


def _poses(x, name):
    p = _np(x)
    if p.ndim != 3 or p.shape[1:] != (4, 4):
        raise ValueError(f"{name}: expected (N, 4, 4) poses, got {p.shape}")
    return p


def ate_5frame(gt_xyz: ArrayLike, pred_xyz: ArrayLike) -> dict[str, float]:
    """SfMLearner's snippet ATE (kitti_eval/pose_evaluation_utils.py compute_ate), one snippet.

    gt_xyz, pred_xyz: (N, 3) positions (m) of the snippet's frames, both in the first frame's
    coordinates. The prediction is shifted so that the first positions agree, scaled by
    s = sum(gt * pred) / sum(pred^2), and ate = sqrt(sum((s * pred - gt)^2)) / N (not an RMSE).
    """
    g, p = _np(gt_xyz), _np(pred_xyz)
    _same_shape(g, p, ("gt_xyz", "pred_xyz"))
    if g.ndim != 2 or g.shape[1] != 3:
        raise ValueError(f"gt_xyz: expected (N, 3) positions, got {g.shape}")
    p = p + (g[0] - p[0])[None]
    denom = np.sum(p ** 2)
    scale = np.sum(g * p) / denom if denom > 0 else 0.0
    return {"ate": float(np.sqrt(np.sum((p * scale - g) ** 2)) / g.shape[0])}


def ate_5frame_sequence(gt_poses: ArrayLike, est_poses: ArrayLike, snippet_len: int = ATE_SNIPPET_LEN
                        ) -> dict[str, float]:
    """Mean and std of ate_5frame over every snippet of `snippet_len` consecutive frames of a sequence.

    gt_poses: (N, 4, 4) camera-to-world. est_poses: either (N, 4, 4) (a full trajectory, e.g. chained
    network poses) or (N - snippet_len + 1, snippet_len, 4, 4) (one network output per snippet, each in
    any frame). Each snippet is re-expressed in its first frame (inv(P_i) P_{i+k}, as SfMLearner's
    generate_pose_snippets.py / dump_pose_seq_TUM do) before ate_5frame. Snippet i starts at frame i
    (SfMLearner's snippet centred on target frame i + 2). Returns ate_mean, ate_std (numpy std,
    ddof=0), n_snippets.
    """
    g = _poses(gt_poses, "gt_poses")
    e = _np(est_poses)
    S = g.shape[0] - snippet_len + 1
    if S < 1:
        raise ValueError(f"need at least {snippet_len} GT poses, got {g.shape[0]}")
    if e.ndim == 3:
        e = _poses(e, "est_poses")
        _same_shape(g, e, ("gt_poses", "est_poses"))
        e = np.stack([e[i:i + snippet_len] for i in range(S)])
    elif e.shape != (S, snippet_len, 4, 4):
        raise ValueError(f"est_poses: expected ({g.shape[0]}, 4, 4) or ({S}, {snippet_len}, 4, 4), got {e.shape}")
    ates = []
    for i in range(S):
        gs = np.linalg.inv(g[i])[None] @ g[i:i + snippet_len]
        es = np.linalg.inv(e[i, 0])[None] @ e[i]
        ates.append(ate_5frame(gs[:, :3, 3], es[:, :3, 3])["ate"])
    a = np.array(ates)
    return {"ate_mean": float(a.mean()), "ate_std": float(a.std()), "n_snippets": float(S)}


def step_errors(true_steps: ArrayLike, est_steps: ArrayLike) -> dict[str, float]:
    """How well single frame-to-frame steps are known in metres, which the snippet ATE (it fits a
    scale per snippet) does not show: the error of a step's translation is what the moving-object
    mask sees on every static pixel.

    true_steps, est_steps: (N, 4, 4) relative poses (T_{t->t+1}, or any fixed convention for both),
    the estimates' translations already in metres (the synthetic protocol scales them by the
    image's median depth ratio, as the depth). Returns step_error_median, the median over steps of
    ||t_est - t_true|| (m), and step_ratio_p10 / step_ratio_p90, the 10th and 90th percentiles of
    ||t_est|| / ||t_true|| over the steps that move (||t_true|| > 0).
    """
    g, e = _poses(true_steps, "true_steps"), _poses(est_steps, "est_steps")
    _same_shape(g, e, ("true_steps", "est_steps"))
    if g.shape[0] == 0:
        return {"step_error_median": float("nan"), "step_ratio_p10": float("nan"), "step_ratio_p90": float("nan")}
    t_true, t_est = g[:, :3, 3], e[:, :3, 3]
    length = np.linalg.norm(t_true, axis=1)
    moves = length > 0
    ratio = np.linalg.norm(t_est[moves], axis=1) / length[moves]
    p10, p90 = np.percentile(ratio, [10, 90]) if ratio.size else (float("nan"), float("nan"))
    return {"step_error_median": float(np.median(np.linalg.norm(t_est - t_true, axis=1))),
            "step_ratio_p10": float(p10), "step_ratio_p90": float(p90)}


def trajectory_distances(poses: ArrayLike) -> np.ndarray:
    """(N,) cumulative path length (m) along the positions of (N, 4, 4) poses (devkit)."""
    t = _poses(poses, "poses")[:, :3, 3]
    return np.concatenate([[0.0], np.cumsum(np.sqrt(((t[1:] - t[:-1]) ** 2).sum(-1)))])


def kitti_odometry_errors(gt_poses: ArrayLike, est_poses: ArrayLike, frame_ids: ArrayLike | None = None,
                          lengths: Sequence[float] = ODOM_SEGMENT_LENGTHS,
                          step: int = ODOM_STEP_FRAMES) -> dict[str, float]:
    """KITTI odometry devkit t_err (%) and r_err (deg / 100 m), no alignment.

    gt_poses: (N, 4, 4) camera-to-world GT of the whole sequence. est_poses: (M, 4, 4) estimates of the
    GT frames frame_ids (M ints; default 0..N-1 with M = N). For every first frame f = 0, step, 2 step,
    ... and every length L, the last frame l is the first with path length (from the GT) > dist[f] + L;
    segments whose f or l has no estimate are skipped. E = inv(inv(P_est[f]) P_est[l]) inv(P_gt[f])
    P_gt[l]; r = arccos(clip((trace(R_E) - 1) / 2, -1, 1)), t = ||t_E||, each divided by L; t_err and
    r_err average over all segments (devkit evaluate_odometry.cpp, kitti-odom-eval). Returns t_err,
    r_err, n_segments.
    """
    g = _poses(gt_poses, "gt_poses")
    e = _poses(est_poses, "est_poses")
    N = g.shape[0]
    ids = np.arange(N) if frame_ids is None else np.asarray(frame_ids, dtype=np.int64)
    if ids.shape != (e.shape[0],):
        raise ValueError(f"frame_ids: expected {e.shape[0]} frame indices (one per estimate), got {ids.shape}")
    if ids.size and (ids.min() < 0 or ids.max() >= N):
        raise ValueError(f"frame_ids must lie in [0, {N}), got [{ids.min()}, {ids.max()}]")
    est = {int(i): e[k] for k, i in enumerate(ids)}
    dist = trajectory_distances(g)
    r_errs, t_errs = [], []
    for f in range(0, N, step):
        if f not in est:
            continue
        for L in lengths:
            later = np.nonzero(dist[f:] > dist[f] + L)[0]
            if not later.size:
                continue
            last = f + int(later[0])
            if last not in est:
                continue
            d_gt = np.linalg.inv(g[f]) @ g[last]
            d_est = np.linalg.inv(est[f]) @ est[last]
            E = np.linalg.inv(d_est) @ d_gt
            c = 0.5 * (E[0, 0] + E[1, 1] + E[2, 2] - 1.0)
            r_errs.append(np.arccos(max(min(c, 1.0), -1.0)) / L)
            t_errs.append(np.sqrt((E[:3, 3] ** 2).sum()) / L)
    if not t_errs:
        return {"t_err": math.nan, "r_err": math.nan, "n_segments": 0.0}
    return {"t_err": float(np.mean(t_errs) * 100), "r_err": float(np.mean(r_errs) / np.pi * 180 * 100),
            "n_segments": float(len(t_errs))}


def umeyama_alignment(x: np.ndarray, y: np.ndarray, with_scale: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares Sim(3) / SE(3) (R, t, c) minimising ||y - (c R x + t)|| (Umeyama, PAMI 1991).

    x, y: (3, n) corresponding points (x = estimate, y = reference). Returns R (3, 3), t (3,), c
    (1.0 unless with_scale). Follows kitti-odom-eval's umeyama_alignment.
    """
    x, y = _np(x), _np(y)
    _same_shape(x, y, ("x", "y"))
    m, n = x.shape
    mx, my = x.mean(1), y.mean(1)
    sigma_x = ((x - mx[:, None]) ** 2).sum() / n
    cov = (y - my[:, None]) @ (x - mx[:, None]).T / n
    u, d, vt = np.linalg.svd(cov)
    s = np.eye(m)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s[m - 1, m - 1] = -1
    R = u @ s @ vt
    c = float(np.trace(np.diag(d) @ s) / sigma_x) if with_scale else 1.0
    t = my - c * R @ mx
    return R, t, c


def align_trajectory(gt_poses: ArrayLike, est_poses: ArrayLike, mode: str) -> tuple[np.ndarray, dict[str, float]]:
    """kitti-odom-eval's optional alignment of estimated poses to corresponding GT poses.

    gt_poses, est_poses: (M, 4, 4), row k of each = the same frame. mode:
      "scale": translations *= sum(gt_xyz * est_xyz) / sum(est_xyz^2);
      "scale_7dof": translations *= the Umeyama Sim(3) scale (rotation and shift not applied);
      "7dof": Sim(3) Umeyama (scale the translations, then left-multiply by [R | t]);
      "6dof": SE(3) Umeyama (no scale).
    Returns (aligned (M, 4, 4), {"scale": c}). The toolbox first re-expresses both trajectories in their
    first estimated frame: see odometry_toolbox_eval.
    """
    g, e = _poses(gt_poses, "gt_poses"), _poses(est_poses, "est_poses").copy()
    _same_shape(g, e, ("gt_poses", "est_poses"))
    if mode not in ALIGNMENTS:
        raise ValueError(f"alignment must be one of {ALIGNMENTS}, got {mode!r}")
    xg, xe = g[:, :3, 3], e[:, :3, 3]
    if mode == "scale":
        c = float(np.sum(xe * xg) / np.sum(xe ** 2))
        e[:, :3, 3] *= c
        return e, {"scale": c}
    R, t, c = umeyama_alignment(xe.T, xg.T, with_scale=mode != "6dof")
    e[:, :3, 3] *= c
    if mode in ("7dof", "6dof"):
        A = np.eye(4)
        A[:3, :3], A[:3, 3] = R, t
        e = A[None] @ e
    return e, {"scale": c}


def trajectory_ate(gt_poses: ArrayLike, est_poses: ArrayLike) -> dict[str, float]:
    """RMSE (m) of the position errors over corresponding (M, 4, 4) poses (kitti-odom-eval compute_ATE;
    not SfMLearner's snippet ATE)."""
    g, e = _poses(gt_poses, "gt_poses"), _poses(est_poses, "est_poses")
    _same_shape(g, e, ("gt_poses", "est_poses"))
    return {"ate_rmse": float(np.sqrt(np.mean(((g[:, :3, 3] - e[:, :3, 3]) ** 2).sum(-1))))}


def relative_pose_errors(gt_poses: ArrayLike, est_poses: ArrayLike) -> dict[str, float]:
    """Mean translation (m) and rotation (deg) error of consecutive relative poses (kitti-odom-eval
    compute_RPE): err_k = inv(inv(G_k) G_k+1) inv(E_k) E_k+1 over corresponding (M, 4, 4) poses."""
    g, e = _poses(gt_poses, "gt_poses"), _poses(est_poses, "est_poses")
    _same_shape(g, e, ("gt_poses", "est_poses"))
    rel_g = np.linalg.inv(g[:-1]) @ g[1:]
    rel_e = np.linalg.inv(e[:-1]) @ e[1:]
    err = np.linalg.inv(rel_g) @ rel_e
    t = np.sqrt((err[:, :3, 3] ** 2).sum(-1))
    c = 0.5 * (np.trace(err[:, :3, :3], axis1=1, axis2=2) - 1.0)
    r = np.arccos(np.clip(c, -1.0, 1.0))
    return {"rpe_trans": float(t.mean()), "rpe_rot": float(np.degrees(r.mean()))}


def odometry_toolbox_eval(gt_poses: ArrayLike, est_poses: ArrayLike, frame_ids: ArrayLike | None = None,
                          align: str | None = None) -> dict[str, float]:
    """One sequence through kitti-odom-eval's eval_odom.py pipeline (its printed numbers).

    gt_poses: (N, 4, 4) whole-sequence GT; est_poses (M, 4, 4) for GT frames frame_ids (default 0..N-1;
    must be consecutive for the RPE). Steps: both trajectories re-expressed in the first estimated frame
    (inv(P[ids[0]]) P), optional align_trajectory (align None = the KITTI devkit, no alignment), then
    kitti_odometry_errors, trajectory_ate and relative_pose_errors. Returns t_err (%), r_err
    (deg / 100 m), ate_rmse (m), rpe_trans (m), rpe_rot (deg), scale, n_segments.
    Path lengths come from the raw GT (the devkit's rule); the toolbox's own differ only for estimates
    with gaps.
    """
    g = _poses(gt_poses, "gt_poses")
    e = _poses(est_poses, "est_poses")
    ids = np.arange(g.shape[0]) if frame_ids is None else np.asarray(frame_ids, dtype=np.int64)
    if ids.shape != (e.shape[0],):
        raise ValueError(f"frame_ids: expected {e.shape[0]} frame indices, got {ids.shape}")
    order = np.argsort(ids, kind="stable")
    ids, e = ids[order], e[order]
    gs = np.linalg.inv(g[ids[0]])[None] @ g[ids]
    es = np.linalg.inv(e[0])[None] @ e
    scale = 1.0
    if align is not None and align != "none":
        es, info = align_trajectory(gs, es, align)
        scale = info["scale"]
    g_full = g.copy()
    g_full[ids] = gs  # only a left-multiplication: segment errors are unchanged by it
    out = kitti_odometry_errors(g_full, es, ids)
    out.update(trajectory_ate(gs, es))
    if len(ids) > 1 and not np.all(np.diff(ids) == 1):
        raise ValueError("odometry_toolbox_eval: the RPE needs estimates of consecutive frames")
    out.update(relative_pose_errors(gs, es) if len(ids) > 1 else {"rpe_trans": math.nan, "rpe_rot": math.nan})
    out["scale"] = scale
    return out
