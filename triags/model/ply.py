"""Gaussian models as the 3DGS PLY layout, which SuperSplat, the SIBR viewer and antimatter15's
splat viewer open.

One binary little-endian ``vertex`` element of float32 properties, in this order::

    x y z  nx ny nz  f_dc_0..2  f_rest_0..3(K-1)-1  opacity  scale_0..2  rot_0..3  [extras]

* ``scale_*`` are log-scales, ``opacity`` is the logit, ``rot_*`` a (w, x, y, z) quaternion
  (not necessarily normalised; viewers normalise).
* SH channel order as 3DGS: ``f_dc_c = sh[:, 0, c]``; the rest is ``sh[:, 1:, :]`` transposed to
  (N, 3, K-1) and flattened, so ``f_rest_{c * (K-1) + k - 1} = sh[:, k, c]``.
* Normals are written as zeros (the layout has them; nothing reads them).
* Extras (e.g. the 3D filter ``filter_3D``) are extra float properties after ``rot_3``.
  Property-aware viewers (SuperSplat, antimatter15) ignore them, but the SIBR viewer reads a
  fixed per-vertex struct for SH degree 3 and would misread a file with extras or another
  degree: ``write_viewer_ply`` writes that exact struct, with the 3D filter baked into the
  scales and opacities (as Mip-Splatting's fused export does) and SH zero-padded to degree 3.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DatasetError
from ..outputs import atomic_write

__all__ = ["write_gaussian_ply", "read_gaussian_ply", "write_viewer_ply", "bake_filter_3d"]

_BASE = ["x", "y", "z", "nx", "ny", "nz"]


def _np(a, name: str, shape_tail: tuple, n: int | None) -> np.ndarray:
    if hasattr(a, "detach"):
        a = a.detach().cpu().numpy()
    a = np.asarray(a, dtype=np.float32)
    if a.shape[1:] != shape_tail or (n is not None and a.shape[0] != n):
        want = ("N",) + shape_tail
        raise ValueError(
            f"write_gaussian_ply: {name} must have shape {want} with N = {n}, got {a.shape}"
        )
    return a


def write_gaussian_ply(path, means, log_scales, quats, opacity_logits, sh, extras=None) -> Path:
    """Write Gaussians to ``path`` (atomically, see :mod:`triags.outputs`).

    Args:
        means: (N, 3); log_scales: (N, 3); quats: (N, 4) (w, x, y, z); opacity_logits: (N,) or
        (N, 1); sh: (N, K, 3) with K = (degree + 1)^2; extras: dict name -> (N,) array.
        Tensors or arrays; written as float32.
    """
    from plyfile import PlyData, PlyElement

    means = _np(means, "means", (3,), None)
    n = len(means)
    log_scales = _np(log_scales, "log_scales", (3,), n)
    quats = _np(quats, "quats", (4,), n)
    opacity = (
        _np(opacity_logits, "opacity_logits", (), n)
        if np.ndim(opacity_logits) == 1
        else _np(opacity_logits, "opacity_logits", (1,), n)[:, 0]
    )
    sh = np.asarray(sh.detach().cpu().numpy() if hasattr(sh, "detach") else sh, np.float32)
    if sh.ndim != 3 or sh.shape[0] != n or sh.shape[2] != 3:
        raise ValueError(
            f"write_gaussian_ply: sh must have shape (N, K, 3) with N = {n}, got {sh.shape}"
        )
    K = sh.shape[1]
    if int(round(np.sqrt(K))) ** 2 != K:
        raise ValueError(f"write_gaussian_ply: sh has K = {K} coefficients, not (degree + 1)^2")
    rest = sh[:, 1:, :].transpose(0, 2, 1).reshape(n, -1)  # (N, 3 * (K - 1)), channel-major
    cols = [
        means,
        np.zeros((n, 3), np.float32),
        sh[:, 0, :],
        rest,
        opacity[:, None],
        log_scales,
        quats,
    ]
    names = (
        _BASE
        + [f"f_dc_{i}" for i in range(3)]
        + [f"f_rest_{i}" for i in range(rest.shape[1])]
        + ["opacity"]
        + [f"scale_{i}" for i in range(3)]
        + [f"rot_{i}" for i in range(4)]
    )
    for name, arr in (extras or {}).items():
        if name in names:
            raise ValueError(f"write_gaussian_ply: extra {name!r} clashes with a 3DGS property")
        cols.append(
            _np(
                np.reshape(
                    np.asarray(arr.detach().cpu() if hasattr(arr, "detach") else arr), (-1,)
                ),
                name,
                (),
                n,
            )[:, None]
        )
        names.append(name)
    data = np.concatenate(cols, axis=1)
    if not np.all(np.isfinite(data)):
        raise ValueError("write_gaussian_ply: non-finite values in the Gaussian parameters")
    rec = np.empty(n, dtype=[(nm, "<f4") for nm in names])
    for i, nm in enumerate(names):
        rec[nm] = data[:, i]
    el = PlyElement.describe(rec, "vertex")
    return atomic_write(
        path, lambda p: PlyData([el], text=False, byte_order="<").write(str(p)), "Gaussian PLY"
    )


def read_gaussian_ply(path) -> dict:
    """Read a 3DGS PLY. Returns numpy float32 arrays ``means`` (N, 3), ``log_scales`` (N, 3),
    ``quats`` (N, 4), ``opacity_logits`` (N,), ``sh`` (N, K, 3), and ``extras`` (name -> (N,)).

    Raises DatasetError naming the file and the first missing property when it is not a 3DGS
    Gaussian file.
    """
    from plyfile import PlyData

    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: Gaussian PLY not found")
    try:
        ply = PlyData.read(str(path))
    except Exception as e:
        raise DatasetError(f"{path}: not a readable PLY file ({e})") from None
    if "vertex" not in ply:
        raise DatasetError(f"{path}: PLY has no 'vertex' element, not a 3DGS Gaussian file")
    v = ply["vertex"].data
    names = v.dtype.names
    required = (
        ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity"]
        + [f"scale_{i}" for i in range(3)]
        + [f"rot_{i}" for i in range(4)]
    )
    for nm in required:
        if nm not in names:
            raise DatasetError(f"{path}: not a 3DGS Gaussian PLY (missing vertex property {nm!r})")
    rest_names = sorted(
        (nm for nm in names if nm.startswith("f_rest_")), key=lambda s: int(s.split("_")[-1])
    )
    n_rest = len(rest_names)
    if n_rest % 3 or int(round(np.sqrt(n_rest // 3 + 1))) ** 2 != n_rest // 3 + 1:
        raise DatasetError(f"{path}: {n_rest} f_rest properties do not make a whole SH degree")
    if rest_names != [f"f_rest_{i}" for i in range(n_rest)]:
        raise DatasetError(f"{path}: f_rest properties are not numbered 0..{n_rest - 1}")

    def col(*nms):
        return np.stack([np.asarray(v[nm], np.float32) for nm in nms], axis=1)

    n = len(v)
    K = n_rest // 3 + 1
    sh = np.empty((n, K, 3), np.float32)
    sh[:, 0, :] = col("f_dc_0", "f_dc_1", "f_dc_2")
    if K > 1:
        sh[:, 1:, :] = col(*rest_names).reshape(n, 3, K - 1).transpose(0, 2, 1)
    known = set(required) | set(rest_names) | {"nx", "ny", "nz"}
    extras = {nm: np.asarray(v[nm], np.float32) for nm in names if nm not in known}
    out = {
        "means": col("x", "y", "z"),
        "log_scales": col("scale_0", "scale_1", "scale_2"),
        "quats": col("rot_0", "rot_1", "rot_2", "rot_3"),
        "opacity_logits": np.asarray(v["opacity"], np.float32),
        "sh": sh,
        "extras": extras,
    }
    for key in ("means", "log_scales", "quats", "opacity_logits", "sh"):
        bad = ~np.isfinite(out[key].reshape(n, -1) if n else out[key].reshape(0, 1)).all(1)
        if bad.any():
            raise DatasetError(
                f"{path}: {int(bad.sum())} of {n} Gaussians have non-finite "
                f"{key} (NaN or inf; first at vertex {int(np.argmax(bad))})"
            )
    return out


def bake_filter_3d(log_scales, opacity_logits, filter_3d):
    """Fold a 3D smoothing filter into plain 3DGS parameters.

    The filtered Gaussian has covariance ``Sigma + f^2 I`` (so scales ``sqrt(s^2 + f^2)``) and
    opacity ``sigmoid(o) * sqrt(prod s^2 / prod (s^2 + f^2))``. Arrays (N, 3), (N,), (N,) ->
    (log_scales (N, 3), opacity_logits (N,)) float32.
    """
    ls = np.asarray(log_scales, np.float64)
    f2 = np.square(np.asarray(filter_3d, np.float64).reshape(-1, 1))
    s2 = np.exp(2 * ls)
    new_ls = 0.5 * np.log(s2 + f2)
    coef = np.sqrt(np.prod(s2 / (s2 + f2), axis=1))
    op = coef / (1 + np.exp(-np.asarray(opacity_logits, np.float64).reshape(-1)))
    op = np.clip(op, 1e-7, 1 - 1e-7)
    return new_ls.astype(np.float32), np.log(op / (1 - op)).astype(np.float32)


def write_viewer_ply(
    path, means, log_scales, quats, opacity_logits, sh, filter_3d=None, degree: int = 3
) -> Path:
    """A PLY for fixed-layout viewers (SIBR): exactly the 3DGS properties at SH ``degree``
    (zero-padded or truncated), the 3D filter baked in, no extras."""

    def np32(a):
        return np.asarray(a.detach().cpu().numpy() if hasattr(a, "detach") else a, np.float32)

    sh = np32(sh)
    log_scales, opacity_logits = np32(log_scales), np32(opacity_logits).reshape(-1)
    if filter_3d is not None:
        log_scales, opacity_logits = bake_filter_3d(log_scales, opacity_logits, np32(filter_3d))
    K = (degree + 1) ** 2
    out = np.zeros((sh.shape[0], K, 3), np.float32)
    out[:, : min(K, sh.shape[1])] = sh[:, :K]
    return write_gaussian_ply(path, np32(means), log_scales, np32(quats), opacity_logits, out)
