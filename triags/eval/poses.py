"""Camera pose error after a similarity alignment (the usual SfM / pose-refinement protocol).

Estimated poses live in their own frame (SfM fixes position, rotation and scale only up to a
similarity), so they are first mapped onto the reference by the least-squares similarity between
the camera centres (Umeyama 1991), then each camera's rotation error is the angle of
``R_ref R_est'^T`` and its position error the distance between the aligned centres.
"""

from __future__ import annotations

import numpy as np

__all__ = ["umeyama", "align_poses", "pose_errors"]


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R, t) minimising sum |dst_i - (s R src_i + t)|^2 over (n, 3) point sets, n >= 3."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError(f"umeyama needs two (n>=3, 3) point sets, got {src.shape}, {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var = (xs**2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var) if var > 0 else 1.0
    return s, R, mu_d - s * R @ mu_s


def _centres(viewmats: np.ndarray) -> np.ndarray:
    R, t = viewmats[:, :3, :3], viewmats[:, :3, 3]
    return -np.einsum("nji,nj->ni", R, t)


def align_poses(est: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, float]:
    """``est`` (n, 4, 4) world-to-camera matrices mapped into ``ref``'s frame; returns the
    aligned matrices and the similarity's scale."""
    est, ref = np.asarray(est, np.float64), np.asarray(ref, np.float64)
    s, R, t = umeyama(_centres(est), _centres(ref))
    out = np.tile(np.eye(4), (len(est), 1, 1))
    Rc = est[:, :3, :3] @ R.T  # world rotation of the aligned frame
    c = s * _centres(est) @ R.T + t
    out[:, :3, :3] = Rc
    out[:, :3, 3] = -np.einsum("nij,nj->ni", Rc, c)
    return out, s


def pose_errors(est, ref) -> dict:
    """Rotation error (degrees) and centre error (reference units) per camera after alignment,
    with their medians and means."""
    aligned, s = align_poses(est, ref)
    ref = np.asarray(ref, np.float64)
    rel = ref[:, :3, :3] @ np.transpose(aligned[:, :3, :3], (0, 2, 1))
    cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    rot = np.degrees(np.arccos(cos))
    pos = np.linalg.norm(_centres(aligned) - _centres(ref), axis=1)
    return {
        "rotation_deg": rot,
        "position": pos,
        "median_rotation_deg": float(np.median(rot)),
        "mean_rotation_deg": float(rot.mean()),
        "median_position": float(np.median(pos)),
        "scale": s,
    }
