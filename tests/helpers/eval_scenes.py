"""Small analytic scenes for the evaluation tests: spheres, DTU and TnT GT folders.

Sizes are chosen so that every protocol runs in about a second on 2 cores.
"""

from __future__ import annotations

import os

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from tests.helpers.cameras import ring_cameras
from triags.cameras import Camera, look_at
from triags.eval import fixtures, geometry, tnt

# DTU-like sphere: radius 0.5 in the normalised frame, 20 mm/unit -> 10 mm radius in "world mm".
DTU_SCALE = np.array([[20.0, 0, 0, 10.0], [0, 20.0, 0, -5.0], [0, 0, 20.0, 300.0], [0, 0, 0, 1]])
DTU_RADIUS = 0.5


def write_mesh(path: str, V, F) -> str:
    m = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(V, np.float64)),
        o3d.utility.Vector3iVector(np.asarray(F, np.int32)),
    )
    o3d.io.write_triangle_mesh(path, m)
    return path


# ``ring_cameras`` options of the evaluation scenes: views all round the object, a centred
# principal point and DTU-style image names (000, 001, ...).
ALL_ROUND = dict(spread_deg=360, offset=(0.0, 0.0), name="{:03d}")


def make_dtu(tmp, scan=24, plane_norm=(0, 0, 1, 0.3), gt_seed=1):
    """A sphere scan: ``tmp/scan<id>`` (cameras.npz, masks, images) and ``tmp/Offical_DTU_Dataset``.
    Returns (scene_dir, gt_dir, cameras)."""
    V, F = fixtures.sphere_mesh(DTU_RADIUS, resolution=60)
    cams = ring_cameras(8, radius=2.5, elev=1.0, width=160, height=120, f=150.0, **ALL_ROUND)
    scene = os.path.join(tmp, f"scan{scan}")
    gt = os.path.join(tmp, "Offical_DTU_Dataset")
    fixtures.write_dtu_scene(scene, cams, DTU_SCALE, mask_mesh=(V, F))
    fixtures.write_dtu_gt(gt, scan, (V, F), DTU_SCALE, plane_norm=plane_norm, seed=gt_seed)
    return scene, gt, cams


def similarity(rotvec, s, t):
    T = np.eye(4)
    T[:3, :3] = s * Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def apply(T, p):
    return np.asarray(p) @ T[:3, :3].T + T[:3, 3]


def frame_trajectory(S, c2ws):
    """Camera-to-world poses re-expressed in the frame reached by similarity ``S``."""
    s = np.cbrt(np.linalg.det(S[:3, :3]))
    out = []
    for c in c2ws:
        m = np.eye(4)
        m[:3, :3] = S[:3, :3] @ c[:3, :3] / s
        m[:3, 3] = apply(S, c[None, :3, 3])[0]
        out.append(m)
    return out


# TnT-like: an ellipsoid with a step (no rotational symmetry left) in the COLMAP frame, mapped to the GT frame by TNT_TRANS.
TNT_TRANS = similarity([0.1, 0.2, 0.3], 1.5, [1.0, 2.0, 3.0])
TNT_TAU = 0.02


def make_tnt(tmp, scene="Toy"):
    """GT folder for an asymmetric ellipsoid 'scan'. Returns (gt_dir, reference c2ws, (V, F) in COLMAP frame)."""
    V, F = fixtures.sphere_mesh(0.3, resolution=80)
    V = V * np.array([1.0, 0.7, 0.5]) + np.array([0.0, 0.0, 0.02]) * (V[:, :1] > 0.2)
    col = geometry.sample_mesh(V, F, 60000, seed=0)
    c2ws = []
    for i in range(16):
        a = 2 * np.pi * i / 16
        eye = np.array([1.2 * np.cos(a), 1.2 * np.sin(a), 0.3 + 0.1 * np.sin(3 * a)])
        c2ws.append(
            fixtures.c2w_of(Camera(K=np.eye(3), viewmat=look_at(eye, [0, 0, 0]), width=8, height=8))
        )
    gt_dir = os.path.join(tmp, scene)
    lo = apply(TNT_TRANS, np.zeros((1, 3)))[0] - 0.6
    fixtures.write_tnt_gt(gt_dir, scene, apply(TNT_TRANS, col), c2ws, TNT_TRANS, lo, lo + 1.2)
    return gt_dir, c2ws, (V, F)


def write_recon(path, V, F, T=np.eye(4), n=40000, seed=1):
    pts = apply(T, geometry.sample_mesh(V, F, n, seed=seed))
    o3d.io.write_point_cloud(path, o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)))
    return path


def write_log(path, c2ws):
    tnt.write_trajectory(path, c2ws)
    return path
