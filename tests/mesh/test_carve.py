"""Visual-hull carving (triags.mesh.carve): a blob outside the masks' hull goes, the object stays;
and end to end, a masked COLMAP scene's mesh lies inside the hull of its masks."""

import numpy as np
import open3d as o3d
import pytest
import torch

from tests.helpers.cameras import camera_at, ring_cameras
from tests.helpers.sphere import sphere_hits
from triags.cameras import project
from triags.mesh.carve import carve_mesh, dilate_mask, outside_hull

R = 0.5
BLOB = np.array([1.2, 0.0, 0.0])


def _object_and_blob():
    """A sphere of radius R at the origin plus a small sphere at BLOB; their vertex counts."""
    obj = o3d.geometry.TriangleMesh.create_sphere(R, resolution=20)
    blob = o3d.geometry.TriangleMesh.create_sphere(0.1, resolution=6).translate(BLOB)
    return obj + blob, len(obj.vertices), len(obj.triangles)


def _cams(n=6, **kw):
    # all round at 3 units, looking at the origin: the sphere's silhouette is its mask
    return ring_cameras(n, radius=3.0, elev=0.5, spread_deg=360, width=64, height=48, f=50.0, **kw)


def _masks(cams):
    return [sphere_hits(c, R)[2] for c in cams]


def test_blob_outside_the_hull_is_carved_and_the_object_kept():
    mesh, nv, nt = _object_and_blob()
    cams = _cams()
    n_blob = len(mesh.vertices) - nv
    assert carve_mesh(mesh, cams, _masks(cams)) == n_blob > 0
    v = np.asarray(mesh.vertices)
    assert len(v) == nv and len(mesh.triangles) == nt  # the sphere, whole
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), R, atol=1e-9)


def test_only_views_that_see_a_point_in_frame_and_in_front_vote():
    mesh, _, _ = _object_and_blob()
    # one view down the x axis: the blob sits in front of the sphere, inside its silhouette
    front = [camera_at((3.0, 0.0, 0.5), width=64, height=48, f=50.0)]
    assert carve_mesh(mesh, front, _masks(front)) == 0
    empty = [np.zeros((48, 64), bool)]  # with an empty mask, anything it sees is outside
    # out of frame: a narrow view from -y holds the origin, not the blob
    narrow = [camera_at((0.0, -3.0, 0.0), width=64, height=48, f=300.0)]
    uv, _ = project(torch.as_tensor(BLOB[None]), narrow[0].K, narrow[0].viewmat)
    assert not 0 <= float(uv[0, 0]) < 64
    assert not outside_hull(BLOB[None], narrow, empty).any()
    assert outside_hull(np.zeros((1, 3)), narrow, empty).all()
    # behind the camera
    assert not outside_hull(np.array([[6.0, 0.0, 0.5]]), front, empty).any()
    # min_views: the blob is outside in some of the six ring views, not in all
    cams = _cams()
    votes = sum(bool(outside_hull(BLOB[None], [c], [m])[0]) for c, m in zip(cams, _masks(cams)))
    assert 1 <= votes < len(cams)
    assert outside_hull(BLOB[None], cams, _masks(cams), min_views=votes).all()
    assert not outside_hull(BLOB[None], cams, _masks(cams), min_views=votes + 1).any()
    # views without a mask say nothing
    assert not outside_hull(BLOB[None], cams, [None] * len(cams)).any()


def test_dilate_mask_margin():
    m = np.zeros((9, 9), bool)
    m[4, 4] = True
    assert dilate_mask(m, 0).sum() == 1
    d = dilate_mask(m, 2.0)
    assert d[4, 2] and d[4, 6] and d[2, 4] and not d[2, 2] and not d[4, 1]
    assert dilate_mask(torch.from_numpy(m), 1.0).sum() == 5


def _in_hull(points, cams, masks, margin=2.0):
    """Whether each point projects inside every in-frame, in-front view's mask (+margin px)."""
    ok = np.ones(len(points), bool)
    for cam, mask in zip(cams, masks):
        m = dilate_mask(mask, margin)
        uv, z = project(torch.as_tensor(points), cam.K.double(), cam.viewmat.double())
        uv, z = uv.numpy(), z.numpy()
        px, py = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        seen = (z > 0) & (px >= 0) & (px < cam.width) & (py >= 0) & (py < cam.height)
        ok[seen] &= m[py[seen], px[seen]]
    return ok


@pytest.mark.slow
def test_masked_colmap_scene_mesh_stays_inside_the_mask_hull(tmp_path):
    """A DTU-like synthetic scene turned into a COLMAP one with a masks/ folder (the object
    only; the ground plane is background): trained in the auto mode (background) and meshed,
    every vertex lies inside the masks' visual hull."""
    from tests.helpers.datasets import copy_scene
    from triags.data import load_scene
    from triags.data.synthetic import make_scene
    from triags.mesh.extract import extract_mesh
    from triags.train.config import build_config
    from triags.train.trainer import Trainer

    src = make_scene(
        tmp_path / "syn",
        layout="dtu",
        seed=3,
        width=64,
        height=48,
        n_views=12,
        n_sparse_points=800,
        n_gt_points=5000,
        write_normals=False,
    )
    root = copy_scene(src, tmp_path / "colmap", drop=("cameras.npz",))
    (root / "mask").rename(root / "masks")
    scene = load_scene(root)
    assert scene.format == "colmap" and scene.has_masks()
    cfg = build_config(
        "3dgs",
        "none",
        # every part of the object is kept (its parts are separate clusters)
        overrides={
            "iterations": 300,
            "downscale": 1,
            "mesh": {"resolution": 128, "num_cluster": 50},
        },
    )
    trainer = Trainer(cfg, scene, None, progress=False)
    assert trainer.mask_mode == "background"
    model = trainer.train()
    mesh, info = extract_mesh(model, scene, cfg.mesh, use_filter_3d=cfg.filter_3d)
    v = np.asarray(mesh.vertices)
    assert info["masks"] and len(v) > 200
    cams = scene.train_cameras
    inside = _in_hull(v, cams, [scene.mask(c) for c in cams])
    assert inside.all(), f"{(~inside).sum()} of {len(v)} vertices outside the hull"
    # the object is there: the mesh spans its box and lies on its surface
    from scipy.spatial import cKDTree

    from triags.data.common import read_points_ply

    lo, hi = (np.array(b) for b in scene.gt["meta"]["object_bbox"])
    assert ((v.max(0) - v.min(0)) > 0.8 * (hi - lo)).all()
    d, _ = cKDTree(read_points_ply(root / "gt_points.ply")[0]).query(v)
    assert np.median(d) < 0.05 * np.linalg.norm(hi - lo)
