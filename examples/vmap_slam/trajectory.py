"""Camera trajectories and their errors: the absolute trajectory error (ATE) after a rigid
alignment, and the relative pose error (RPE) over a fixed frame step — the TUM RGB-D benchmark's
definitions (Sturm et al., 2012), computed on camera-to-world poses ``[N, 4, 4]``.

* **ATE**: the estimated positions are aligned to the true ones by the rigid transform (rotation
  and translation, no scale) that minimises the squared distances (Horn / Umeyama, closed form);
  the error of frame ``i`` is the distance between its aligned and its true position. The RMSE,
  mean, median and maximum are reported.
* **RPE** over ``delta`` frames: the error of the relative motion ``E_i = (Q_i⁻¹ Q_{i+Δ})⁻¹
  (P_i⁻¹ P_{i+Δ})`` (``Q`` true, ``P`` estimated), its translation's length and its rotation's
  angle; RMSE of each. It measures drift per step and needs no alignment.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["align_rigid", "ate", "rotation_matrix", "rpe", "trajectory_errors"]


def _check(poses: np.ndarray, name: str) -> np.ndarray:
    poses = np.asarray(poses, np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"{name} must be camera-to-world poses [N, 4, 4], got {poses.shape}")
    if not np.isfinite(poses).all():
        raise ValueError(f"{name} holds a non-finite pose")
    return poses


def align_rigid(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The rigid ``[4, 4]`` transform ``T`` (no scale) minimising ``Σ |T source_i − target_i|²``
    over points ``[N, 3]`` (Umeyama's closed form, with the reflection guard).

    Example:
        >>> p = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
        >>> T = align_rigid(p, p + [1.0, 2.0, 3.0])
        >>> np.round(T[:3, 3], 6).tolist()
        [1.0, 2.0, 3.0]
    """
    source, target = np.asarray(source, np.float64), np.asarray(target, np.float64)
    if source.shape != target.shape or source.ndim != 2 or source.shape[1] != 3:
        raise ValueError(f"points must be two [N, 3] arrays, got {source.shape}, {target.shape}")
    mu_s, mu_t = source.mean(0), target.mean(0)
    cov = (target - mu_t).T @ (source - mu_s) / len(source)
    u, _, vt = np.linalg.svd(cov)
    d = np.eye(3)
    d[2, 2] = np.sign(np.linalg.det(u @ vt)) or 1.0
    rot = u @ d @ vt
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rot, mu_t - rot @ mu_s
    return out


def ate(estimated: np.ndarray, true: np.ndarray, align: bool = True) -> dict[str, float]:
    """The absolute trajectory error of ``estimated`` against ``true`` poses ``[N, 4, 4]``, in
    metres: ``{"rmse", "mean", "median", "max"}``, after the rigid alignment (``align``; a single
    frame is never aligned)."""
    est, gt = _check(estimated, "estimated"), _check(true, "true")
    if len(est) != len(gt) or len(est) == 0:
        raise ValueError(f"{len(est)} estimated and {len(gt)} true poses: need as many, at least 1")
    p, q = est[:, :3, 3], gt[:, :3, 3]
    if align and len(p) >= 3:
        T = align_rigid(p, q)
        p = p @ T[:3, :3].T + T[:3, 3]
    err = np.linalg.norm(p - q, axis=1)
    return {
        "rmse": float(np.sqrt((err**2).mean())),
        "mean": float(err.mean()),
        "median": float(np.median(err)),
        "max": float(err.max()),
    }


def rpe(estimated: np.ndarray, true: np.ndarray, delta: int = 1) -> dict[str, float]:
    """The relative pose error over ``delta`` frames: ``{"trans_rmse"`` (m), ``"rot_rmse_deg"}``
    (zeros for fewer than ``delta + 1`` frames)."""
    est, gt = _check(estimated, "estimated"), _check(true, "true")
    if len(est) != len(gt):
        raise ValueError(f"{len(est)} estimated and {len(gt)} true poses: need as many")
    if delta < 1:
        raise ValueError(f"delta must be >= 1 frame, got {delta}")
    if len(est) <= delta:
        return {"trans_rmse": 0.0, "rot_rmse_deg": 0.0}
    rel_est = np.linalg.inv(est[:-delta]) @ est[delta:]
    rel_gt = np.linalg.inv(gt[:-delta]) @ gt[delta:]
    e = np.linalg.inv(rel_gt) @ rel_est
    trans = np.linalg.norm(e[:, :3, 3], axis=1)
    cos = np.clip((np.trace(e[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    angle = np.degrees(np.arccos(cos))
    return {
        "trans_rmse": float(np.sqrt((trans**2).mean())),
        "rot_rmse_deg": float(np.sqrt((angle**2).mean())),
    }


def trajectory_errors(estimated: np.ndarray, true: np.ndarray) -> dict[str, float]:
    """ATE (aligned) and one-frame RPE in one flat dict, as ``summary.json`` reports them:
    ``ate_rmse``, ``ate_mean``, ``ate_max`` (m), ``rpe_trans_rmse`` (m), ``rpe_rot_rmse_deg``."""
    a, r = ate(estimated, true), rpe(estimated, true, 1)
    out = {f"ate_{k}": v for k, v in a.items() if k != "median"}
    out.update({f"rpe_{k}": v for k, v in r.items()})
    assert all(math.isfinite(v) for v in out.values())
    return out


def rotation_matrix(vector: np.ndarray) -> np.ndarray:
    """The ``[3, 3]`` rotation by the rotation vector ``vector`` (axis times angle, radians):
    Rodrigues' formula; the identity for a zero vector.

    Example:
        >>> bool(np.allclose(rotation_matrix(np.array([0.0, 0.0, np.pi / 2])) @ [1.0, 0, 0], [0, 1, 0]))
        True
    """
    angle = float(np.linalg.norm(vector))
    k = np.array(
        [[0, -vector[2], vector[1]], [vector[2], 0, -vector[0]], [-vector[1], vector[0], 0]]
    ) / max(angle, 1e-12)
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)
