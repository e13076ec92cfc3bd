"""Camera pose error after a similarity alignment (the usual SfM / pose-refinement protocol).

Estimated poses live in their own frame (SfM fixes position, rotation and scale only up to a
similarity), so they are first mapped onto the reference by the least-squares similarity between
the camera centres (Umeyama 1991), then each camera's rotation error is the angle of
``R_ref R_est'^T`` and its position error the distance between the aligned centres.
"""

from __future__ import annotations

import numpy as np

__all__ = ["umeyama", "align_poses", "pose_errors", "reprojection_similarity", "map_viewmats"]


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


def map_viewmats(viewmats, similarity) -> np.ndarray:
    """(n, 4, 4) world-to-camera matrices carried by the world similarity ``X' = s R X + t``:
    each sees in the new world what it saw in the old one."""
    s, R, t = similarity
    V = np.asarray(viewmats, np.float64)
    out = np.tile(np.eye(4), (len(V), 1, 1))
    out[:, :3, :3] = V[:, :3, :3] @ np.asarray(R).T
    out[:, :3, 3] = s * V[:, :3, 3] - out[:, :3, :3] @ np.asarray(t)
    return out


def reprojection_similarity(
    est, ref, Ks, points, ref_Ks=None
) -> tuple[float, np.ndarray, np.ndarray]:
    """``(s, R, t)``, the world similarity ``X_ref = s R X_est + t`` after which the cameras
    ``est`` project the reference frame's ``points`` ((m, 3)) where the cameras ``ref`` do, in
    least squares over every camera and point (pixels; ``Ks`` (n, 3, 3) or one (3, 3): the
    intrinsics of ``est``, and of ``ref`` unless ``ref_Ks`` gives theirs, as for SfM cameras).

    The frame of a pose-refining run (or of SfM) is fixed only up to a similarity. Aligning by
    the camera centres (:func:`umeyama`) weighs the weakly observed part of each pose, a camera
    orbiting the object, as much as the rest; aligning by the images weighs what the geometry
    sees. Started from the centres' similarity, refined by Levenberg-Marquardt
    (``scipy.optimize.least_squares``)."""
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    est, ref = np.asarray(est, np.float64), np.asarray(ref, np.float64)
    P = np.asarray(points, np.float64)
    if est.shape != ref.shape or est.ndim != 3 or est.shape[1:] != (4, 4) or len(est) < 2:
        raise ValueError(f"need two (n>=2, 4, 4) pose stacks, got {est.shape}, {ref.shape}")
    if P.ndim != 2 or P.shape[1] != 3 or len(P) < 3:
        raise ValueError(f"points must be (m>=3, 3), got {P.shape}")
    K = np.broadcast_to(np.asarray(Ks, np.float64), (len(est), 3, 3))
    K_ref = K if ref_Ks is None else np.broadcast_to(np.asarray(ref_Ks, np.float64), K.shape)

    def project(V, K=K):
        x = np.einsum("nij,mj->nmi", V[:, :3, :3], P) + V[:, None, :3, 3]
        u = np.einsum("nij,nmj->nmi", K, x)
        return u[..., :2] / u[..., 2:]

    target = project(ref, K_ref)
    s0, R0, t0 = umeyama(_centres(est), _centres(ref))

    def unpack(x):
        return s0 * np.exp(x[6]), Rotation.from_rotvec(x[:3]).as_matrix() @ R0, t0 + x[3:6]

    def residual(x):
        return (project(map_viewmats(est, unpack(x))) - target).ravel()

    x = least_squares(residual, np.zeros(7), x_scale="jac").x
    return unpack(x)
