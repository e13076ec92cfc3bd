"""Camera conventions: the one place in triags that defines them.

Everything in the project follows these rules; nothing else re-derives them.

* Axes are OpenCV's: x right, y down, z forward (the camera looks along +z).
* A pose is a world-to-camera 4x4 ``viewmat``: ``X_cam = R @ X_world + t``.
* ``K`` is the 3x3 pixel intrinsic matrix. The principal point ``(cx, cy)`` is honoured as given,
  never forced to the image centre.
* Pixel centres sit at ``+0.5`` (COLMAP's convention): the pixel with integer index ``(i, j)``
  (column ``i``, row ``j``) is the continuous image point ``(i + 0.5, j + 0.5)``, and a point
  projects to ``u = fx * x / z + cx`` in those continuous coordinates.
* Depth means z-depth (distance along the optical axis), not ray length.
* Downscaling an image by an integer factor ``s`` divides ``fx, fy, cx, cy`` by ``s``: with the
  +0.5 convention this is exact, since pixel edges stay aligned.

Quaternions are ``(w, x, y, z)`` as in COLMAP and gsplat.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import torch

__all__ = [
    "Camera",
    "qvec_to_rotmat",
    "rotmat_to_qvec",
    "look_at",
    "intrinsics_inverse",
    "pixel_centers",
    "project",
    "backproject_depth",
    "camera_center",
    "focus_point",
]


def _as_tensor(x, dtype=None) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x if dtype is None else x.to(dtype)
    return torch.as_tensor(np.asarray(x), dtype=dtype or torch.float64)


@dataclass
class Camera:
    """One pinhole view.

    Attributes:
        K: (3, 3) pixel intrinsics, pixel centres at +0.5.
        viewmat: (4, 4) world-to-camera transform (OpenCV axes).
        width, height: image size in pixels.
        name: image name (as in the dataset), used for messages and outputs.
        uid: index of the view within its scene (appearance embeddings, caches).
        image_path: file the image is read from, if any.
        mask_path: file of the foreground mask, if any.
    """

    K: torch.Tensor
    viewmat: torch.Tensor
    width: int
    height: int
    name: str = ""
    uid: int = 0
    image_path: str | None = None
    mask_path: str | None = None
    extras: dict = field(default_factory=dict)
    _converted: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self):
        self.K = _as_tensor(self.K, torch.float64 if not isinstance(self.K, torch.Tensor) else None)
        self.viewmat = _as_tensor(
            self.viewmat, torch.float64 if not isinstance(self.viewmat, torch.Tensor) else None
        )
        if self.K.shape != (3, 3):
            raise ValueError(f"camera {self.name!r}: K must be 3x3, got {tuple(self.K.shape)}")
        if self.viewmat.shape != (4, 4):
            raise ValueError(
                f"camera {self.name!r}: viewmat must be 4x4, got {tuple(self.viewmat.shape)}"
            )
        if not (torch.isfinite(self.K).all() and torch.isfinite(self.viewmat).all()):
            raise ValueError(f"camera {self.name!r}: intrinsics or pose contain NaN or inf")
        self.width = int(self.width)
        self.height = int(self.height)

    # -- accessors ---------------------------------------------------------------------------
    @property
    def R(self) -> torch.Tensor:
        """(3, 3) world-to-camera rotation."""
        return self.viewmat[:3, :3]

    @property
    def t(self) -> torch.Tensor:
        """(3,) world-to-camera translation."""
        return self.viewmat[:3, 3]

    @property
    def center(self) -> torch.Tensor:
        """(3,) camera centre in world coordinates."""
        return camera_center(self.viewmat)

    @property
    def forward(self) -> torch.Tensor:
        """(3,) optical axis (+z of the camera) in world coordinates."""
        return self.R[2]

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def projmat(self) -> torch.Tensor:
        """(3, 4) projection matrix ``K [R | t]``."""
        return self.K @ self.viewmat[:3, :]

    def tensors(self, device, dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """``(K, viewmat)`` as ``dtype`` on ``device``. The copies are kept while ``K`` and
        ``viewmat`` stay the same tensors, unmodified and without gradient: a training step
        reads a camera's float64 matrices in float32 a dozen times."""
        K, V = self.K, self.viewmat
        if K.requires_grad or V.requires_grad:  # in a graph: converted afresh each time
            return K.to(device, dtype), V.to(device, dtype)
        hit = self._converted.get((device, dtype))
        if hit is not None and hit[0] is K and hit[1] is V and hit[2] == (K._version, V._version):
            return hit[3], hit[4]
        Kc, Vc = K.to(device, dtype), V.to(device, dtype)
        self._converted[(device, dtype)] = (K, V, (K._version, V._version), Kc, Vc)
        return Kc, Vc

    def to(self, device=None, dtype=None) -> "Camera":
        return replace(
            self,
            K=self.K.to(device=device, dtype=dtype),
            viewmat=self.viewmat.to(device=device, dtype=dtype),
        )

    def scaled(self, factor: float) -> "Camera":
        """The same view with the image downscaled by ``factor`` (intrinsics divided by it)."""
        if factor <= 0:
            raise ValueError(f"downscale factor must be positive, got {factor}")
        S = torch.diag(torch.tensor([1.0 / factor, 1.0 / factor, 1.0], dtype=self.K.dtype))
        return replace(
            self,
            K=S @ self.K,
            width=int(round(self.width / factor)),
            height=int(round(self.height / factor)),
        )


# -- rotations --------------------------------------------------------------------------------
def qvec_to_rotmat(q) -> torch.Tensor:
    """Quaternion(s) ``(..., 4)`` in ``(w, x, y, z)`` order to rotation matrices ``(..., 3, 3)``.

    The quaternion is normalised first.
    """
    q = _as_tensor(q)
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z),
        2 * (x * y - w * z),
        2 * (x * z + w * y),
        2 * (x * y + w * z),
        1 - 2 * (x * x + z * z),
        2 * (y * z - w * x),
        2 * (x * z - w * y),
        2 * (y * z + w * x),
        1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, dim=-1).reshape(q.shape[:-1] + (3, 3))


def rotmat_to_qvec(R) -> torch.Tensor:
    """Rotation matrix ``(3, 3)`` to a unit quaternion ``(w, x, y, z)`` with ``w >= 0``."""
    R = _as_tensor(R).double()
    m = R.cpu().numpy()
    # Shepperd's method via the symmetric 4x4 matrix whose top eigenvector is q (robust everywhere).
    Kq = (
        np.array(
            [
                [
                    m[0, 0] - m[1, 1] - m[2, 2],
                    m[1, 0] + m[0, 1],
                    m[2, 0] + m[0, 2],
                    m[2, 1] - m[1, 2],
                ],
                [
                    m[1, 0] + m[0, 1],
                    m[1, 1] - m[0, 0] - m[2, 2],
                    m[2, 1] + m[1, 2],
                    m[0, 2] - m[2, 0],
                ],
                [
                    m[2, 0] + m[0, 2],
                    m[2, 1] + m[1, 2],
                    m[2, 2] - m[0, 0] - m[1, 1],
                    m[1, 0] - m[0, 1],
                ],
                [
                    m[2, 1] - m[1, 2],
                    m[0, 2] - m[2, 0],
                    m[1, 0] - m[0, 1],
                    m[0, 0] + m[1, 1] + m[2, 2],
                ],
            ]
        )
        / 3.0
    )
    vals, vecs = np.linalg.eigh(Kq)
    x, y, z, w = vecs[:, np.argmax(vals)]
    q = np.array([w, x, y, z])
    if q[0] < 0:
        q = -q
    return torch.as_tensor(q, dtype=R.dtype)


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> torch.Tensor:
    """World-to-camera 4x4 for a camera at ``eye`` looking at ``target`` (OpenCV axes).

    ``up`` is the world direction that should appear upward in the image (image -y).
    """
    eye = _as_tensor(eye).double()
    target = _as_tensor(target).double()
    up = _as_tensor(up).double()
    z = target - eye
    z = z / z.norm()
    x = torch.linalg.cross(z, up)
    if x.norm() < 1e-9:  # looking along up: pick any perpendicular
        x = torch.linalg.cross(z, torch.tensor([1.0, 0.0, 0.0], dtype=z.dtype))
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    R = torch.stack([x, y, z])
    V = torch.eye(4, dtype=torch.float64)
    V[:3, :3] = R
    V[:3, 3] = -R @ eye
    return V


# -- projection -------------------------------------------------------------------------------
def camera_center(viewmat: torch.Tensor) -> torch.Tensor:
    """Camera centre(s) in world coordinates from world-to-camera matrices ``(..., 4, 4)``."""
    R = viewmat[..., :3, :3]
    t = viewmat[..., :3, 3:]
    return -(R.transpose(-1, -2) @ t)[..., 0]


def camera_tensors(cam, device, dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """``(K, viewmat)`` of ``cam`` as ``dtype`` on ``device``: :meth:`Camera.tensors` for a
    :class:`Camera`, a plain conversion for any other object with ``K`` and ``viewmat``."""
    if isinstance(cam, Camera):
        return cam.tensors(device, dtype)
    return cam.K.to(device, dtype), cam.viewmat.to(device, dtype)


def intrinsics_inverse(K: torch.Tensor) -> torch.Tensor:
    """``K^-1`` of a (3, 3) pinhole matrix, in ``K``'s dtype and device. The upper-triangular
    form ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` is inverted in closed form from float64
    scalars (a LAPACK call costs ~0.1 ms on the CPU, every render); any other matrix by
    ``torch.linalg.inv``. The closed form carries no gradient to ``K``: for the kernels'
    constants (a refined focal length takes the PyTorch projection's path)."""
    k = K.detach().reshape(-1).tolist()  # Python floats: float64, exact for a float32 K
    if k[3] != 0.0 or k[6] != 0.0 or k[7] != 0.0 or k[8] != 1.0 or k[0] == 0.0 or k[4] == 0.0:
        return torch.linalg.inv(K)
    fx, s, cx, fy, cy = k[0], k[1], k[2], k[4], k[5]
    inv = [
        [1.0 / fx, -s / (fx * fy), (s * cy - cx * fy) / (fx * fy)],
        [0.0, 1.0 / fy, -cy / fy],
        [0.0, 0.0, 1.0],
    ]
    return torch.tensor(inv, dtype=K.dtype, device=K.device)  # rounded once, from float64


def pixel_centers(width: int, height: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """(H, W, 2) continuous image coordinates ``(u, v)`` of the pixel centres (``+0.5``)."""
    u = torch.arange(width, dtype=dtype, device=device) + 0.5
    v = torch.arange(height, dtype=dtype, device=device) + 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([uu, vv], dim=-1)


def pixel_rays(cam, dtype=torch.float64) -> torch.Tensor:
    """(H, W, 3) world directions of the rays through ``cam``'s pixel centres, scaled to unit
    camera z (a ray parameter is then the z-depth); they start at ``cam.center``."""
    K, V = cam.K.to(dtype).cpu(), cam.viewmat.to(dtype).cpu()
    ones = torch.ones(cam.height, cam.width, dtype=dtype)
    return backproject_depth(ones, K, V) - cam.center.to(dtype).cpu()


def project(points: torch.Tensor, K: torch.Tensor, viewmat: torch.Tensor):
    """Project world points ``(..., 3)``.

    Returns:
        uv: (..., 2) continuous image coordinates (pixel centres at +0.5).
        z: (...,) camera z-depth (may be <= 0 for points behind the camera).
    """
    Xc = points @ viewmat[:3, :3].T + viewmat[:3, 3]
    z = Xc[..., 2]
    zs = torch.where(z.abs() < 1e-12, torch.full_like(z, 1e-12), z)
    u = K[0, 0] * Xc[..., 0] / zs + K[0, 1] * Xc[..., 1] / zs + K[0, 2]
    v = K[1, 1] * Xc[..., 1] / zs + K[1, 2]
    return torch.stack([u, v], dim=-1), z


def backproject_depth(
    depth: torch.Tensor, K: torch.Tensor, viewmat: torch.Tensor, uv: torch.Tensor | None = None
) -> torch.Tensor:
    """World points from z-depth.

    Args:
        depth: (H, W) or (H, W, 1) z-depth map, or (...,) depths at the points ``uv``.
        K, viewmat: the view's intrinsics and world-to-camera pose.
        uv: (..., 2) continuous image coordinates; default: every pixel centre of ``depth``.
    Returns:
        (..., 3) world points (``(H, W, 3)`` for a full map).
    """
    if uv is None:
        if depth.dim() == 3:
            depth = depth[..., 0]
        H, W = depth.shape
        uv = pixel_centers(W, H, dtype=depth.dtype, device=depth.device)
    fx, fy, cx, cy, skew = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    y = (uv[..., 1] - cy) / fy
    x = (uv[..., 0] - cx - skew * y) / fx
    rays = torch.stack([x, y, torch.ones_like(x)], dim=-1)
    Xc = rays * depth[..., None]
    R = viewmat[:3, :3]
    t = viewmat[:3, 3]
    return (Xc - t) @ R


def focus_point(viewmats: torch.Tensor) -> torch.Tensor:
    """Least-squares point nearest to all optical axes ``(N, 4, 4) -> (3,)``.

    Used to centre object scenes (TSDF bounds, scene extent).
    """
    vm = viewmats.double()
    centers = camera_center(vm)
    dirs = vm[:, 2, :3]
    A = torch.eye(3, dtype=vm.dtype)[None] - dirs[:, :, None] * dirs[:, None, :]
    b = (A @ centers[:, :, None])[..., 0]
    return torch.linalg.lstsq(A.sum(0), b.sum(0)[:, None]).solution[:, 0]
