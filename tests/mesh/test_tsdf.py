"""TSDF fusion on analytic depth maps of a sphere: the mesh must sit on the sphere."""

import numpy as np

from tests.helpers.cameras import sphere_cameras
from tests.helpers.sphere import sphere_hits
from triags.cameras import Camera
from triags.mesh.tsdf import canonical_order, clean_mesh, fuse, mesh_bounds

R_SPHERE = 0.5
W, H, F = 96, 72, 90.0


def _sphere_depth(cam: Camera) -> np.ndarray:
    """Exact z-depth of the origin-centred sphere seen by ``cam`` (0 where the ray misses)."""
    t, _, hit = sphere_hits(cam, R_SPHERE)
    return np.where(hit, t, 0.0)


def _cameras(n=24, dist=2.0, seed=0):
    # an off-centre principal point: the +0.5 / cx handling must still be exact
    return sphere_cameras(np.random.default_rng(seed), n, dist, W, H, F, offset=(3.0, -2.0))


def test_sphere_mesh_is_on_the_sphere():
    cams = _cameras()
    params = mesh_bounds(cams, center=[0, 0, 0], object_radius=R_SPHERE, resolution=64)
    assert abs(params.radius - 2.0) < 1e-9 and abs(params.depth_trunc - 4.0) < 1e-9
    frames = [(c, _sphere_depth(c), np.full((H, W, 3), 0.25)) for c in cams]
    mesh = clean_mesh(fuse(frames, params, color=True), num_cluster=1)
    v = np.asarray(mesh.vertices)
    assert len(mesh.triangles) > 1000
    err = np.linalg.norm(v, axis=1) - R_SPHERE
    # Open3D looks depth up at one pixel per voxel, so the error scale is the pixel footprint on
    # the surface (1.5 units away at focal 90: 0.017), not the voxel. Measured 2026-12-13: mean
    # 0.06, median |err| 0.09, 99th percentile 0.44 footprints; with the principal point off by
    # half a pixel (the bug this guards against) 0.14 / 0.28 / 0.95.
    footprint = (2.0 - R_SPHERE) / F
    assert abs(err.mean()) < 0.1 * footprint
    assert np.median(np.abs(err)) < 0.15 * footprint
    assert np.percentile(np.abs(err), 99) < 0.65 * footprint
    # the whole sphere is covered (normals all around), and colours came through
    assert (v.max(0) - v.min(0)).min() > 1.9 * R_SPHERE
    assert np.allclose(np.asarray(mesh.vertex_colors).mean(0), 0.25, atol=0.02)


def test_focus_sphere_drops_background_and_cleaning_keeps_largest():
    cams = _cameras(n=12)
    params = mesh_bounds(cams, center=[0, 0, 0], object_radius=R_SPHERE, resolution=96)
    frames = []
    for c in cams:
        d = _sphere_depth(c)
        d[d == 0] = 50.0  # a far "background" plane beyond the sphere and depth_trunc
        frames.append((c, d, None))
    mesh = fuse(frames, params, color=False)
    r = np.linalg.norm(np.asarray(mesh.vertices), axis=1)
    # the far plane (50 units) is outside the focus sphere (radius 2): nothing of it is fused
    assert len(r) > 0 and r.max() < R_SPHERE + 3 * params.voxel_size
    # add a small detached blob: cleaning to one cluster removes it
    import open3d as o3d

    mesh = clean_mesh(mesh, num_cluster=1)
    blob = o3d.geometry.TriangleMesh.create_sphere(radius=0.05).translate([1.2, 0, 0])
    both = mesh + blob
    assert len(both.triangles) == len(mesh.triangles) + len(blob.triangles)
    cleaned = clean_mesh(both, num_cluster=1)
    assert len(cleaned.triangles) == len(mesh.triangles)
    assert (
        np.linalg.norm(np.asarray(cleaned.vertices), axis=1).max()
        < R_SPHERE + 3 * params.voxel_size
    )


def test_empty_depth_gives_empty_mesh():
    cams = _cameras(n=3)
    params = mesh_bounds(cams, center=[0, 0, 0], object_radius=R_SPHERE, resolution=64)
    mesh = fuse([(c, np.zeros((H, W)), None) for c in cams], params, color=False)
    assert len(mesh.triangles) == 0
    assert len(clean_mesh(mesh).triangles) == 0


def test_contracted_tsdf_finds_the_sphere_and_round_trips_contraction():
    from triags.mesh.tsdf import contract, fuse_contracted, uncontract

    x = np.random.default_rng(0).normal(size=(100, 3)) * 3
    assert np.allclose(uncontract(contract(x)), x)
    assert np.linalg.norm(contract(x), axis=1).max() < 2
    cams = _cameras(n=12)
    # normalised frame: centre 0, unit radius 1, so the sphere (r 0.5) lies inside the
    # uncontracted unit ball and the cameras (at 2) in the contracted shell
    mesh = fuse_contracted(
        [(c, _sphere_depth(c), None) for c in cams], [0, 0, 0], 1.0, resolution=64
    )
    r = np.linalg.norm(np.asarray(mesh.vertices), axis=1)
    vox = 2 * 1.9 / 64  # contracted voxel in world units inside the unit ball
    assert len(mesh.triangles) > 500
    assert abs(np.median(r) - R_SPHERE) < 0.25 * vox
    assert np.percentile(np.abs(r - R_SPHERE), 95) < vox


def _triangle_set(mesh) -> set:
    """Each triangle as its three corner positions, rotated to start at the smallest corner:
    the surface and its orientation, independent of any indexing."""
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    out = set()
    for tri in v[f]:
        corners = [tuple(p) for p in tri]
        k = corners.index(min(corners))
        out.add(tuple(corners[k:] + corners[:k]))
    return out


def test_fused_mesh_order_does_not_depend_on_how_it_was_indexed():
    import open3d as o3d

    cams = _cameras(n=12)
    params = mesh_bounds(cams, center=[0, 0, 0], object_radius=R_SPHERE, resolution=48)
    mesh = fuse([(c, _sphere_depth(c), np.full((H, W, 3), 0.25)) for c in cams], params)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    assert len(f) > 500
    # the order a multi-threaded hash map might hand out: vertices shuffled, triangles shuffled
    # and each rotated
    rng = np.random.default_rng(3)
    perm = rng.permutation(len(v))
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(perm))
    g = inv[f][rng.permutation(len(f))]
    g = np.take_along_axis(g, (rng.integers(0, 3, len(g))[:, None] + np.arange(3)) % 3, 1)
    shuffled = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(v[perm]), o3d.utility.Vector3iVector(g.astype(np.int32))
    )
    shuffled.vertex_colors = o3d.utility.Vector3dVector(np.asarray(mesh.vertex_colors)[perm])
    again = canonical_order(shuffled)
    assert np.array_equal(np.asarray(again.vertices), v)
    assert np.array_equal(np.asarray(again.triangles), f)
    assert np.array_equal(np.asarray(again.vertex_colors), np.asarray(mesh.vertex_colors))
    assert _triangle_set(again) == _triangle_set(mesh)
    # sorted: the vertices by x, then y, then z
    assert np.all(np.diff(v[:, 0]) >= 0)
