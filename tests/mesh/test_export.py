"""Mesh and Gaussian export: decimation, the UV atlas, texture baking from photographs, the OBJ /
GLB / PLY writers and the .splat layout."""

import json
import struct

import numpy as np
import open3d as o3d
import pytest
import trimesh

from tests.helpers import textured as ts
from triags.errors import ConfigError
from triags.mesh import export as ex
from triags.model.ply import read_gaussian_ply, write_gaussian_ply


# -- decimation --------------------------------------------------------------------------------
def _colour_of(P):
    return np.clip(0.5 + 0.4 * P, 0, 1)


def test_decimate_meets_the_face_budget_and_keeps_vertex_colours():
    s = trimesh.creation.icosphere(subdivisions=4)  # 5120 faces
    m = ex.colored_mesh(s.vertices, s.faces, _colour_of(s.vertices))
    for n in (2000, 500):
        d = ex.decimate(m, n)
        assert abs(len(d.faces) - n) <= 0.05 * n
        c = ex.vertex_colors(d)
        assert c is not None and len(c) == len(d.vertices)
        # colours follow their vertices (interpolated by the collapses; 8-bit and the smooth
        # colour field's curvature over a collapsed edge: measured max 0.02 at 500 faces)
        assert np.abs(c - _colour_of(d.vertices)).max() < 0.05
    assert ex.decimate(m, 10_000) is m  # already under budget
    for bad in (0, -3):
        with pytest.raises(ConfigError, match="positive"):
            ex.decimate(m, bad)


def _chamfer_to_unit_sphere(mesh, n=100_000, seed=0):
    """Symmetric Chamfer distance between a mesh and the analytic unit sphere, both terms
    exact point-to-surface distances (mesh samples to the sphere: | |p| - 1 |; sphere samples
    to the mesh: Open3D's point-triangle distance), averaged."""
    p, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    to_sphere = np.abs(np.linalg.norm(p, axis=1) - 1.0).mean()
    q = np.random.default_rng(seed).normal(size=(n, 3))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(
        o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)),
    )
    to_mesh = rc.compute_distance(o3d.core.Tensor(q.astype(np.float32))).numpy().mean()
    return 0.5 * (to_sphere + to_mesh)


def test_decimating_a_sphere_to_a_tenth_keeps_its_chamfer():
    """A reconstructed sphere (81920 faces, radial noise of 0.2% of the radius, about what a
    TSDF mesh carries) decimated to 10% of its faces is as close to the true sphere as the full
    mesh: Chamfer ratio <= 1.1. Measured: full 1.10e-3, decimated 0.93e-3, ratio 0.84 (the
    quadric fit averages the noise). Without noise the full mesh's error is tessellation alone
    (4.5e-5) and the ratio means little (17: the error of a tessellated sphere grows as 1 /
    faces), so there the bound is absolute: measured 7.7e-4 at 8192 faces."""
    s = trimesh.creation.icosphere(subdivisions=6)
    rng = np.random.default_rng(1)
    noisy = s.vertices * (1 + 0.002 * rng.normal(size=(len(s.vertices), 1)))
    full = ex.colored_mesh(noisy, s.faces)
    dec = ex.decimate(full, len(s.faces) // 10)
    assert abs(len(dec.faces) - len(s.faces) // 10) <= 0.05 * len(s.faces) // 10
    c_full, c_dec = _chamfer_to_unit_sphere(full), _chamfer_to_unit_sphere(dec)
    assert c_dec <= 1.1 * c_full, (c_full, c_dec)
    clean = ex.decimate(ex.colored_mesh(s.vertices, s.faces), len(s.faces) // 10)
    assert _chamfer_to_unit_sphere(clean) < 1e-3


# -- atlas and texture-space rasterisation ------------------------------------------------------
def test_rasterize_uv_covers_the_square_and_recovers_each_texel_centre():
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    F = np.array([[0, 1, 2], [0, 2, 3]])
    S = 37
    tri, bary = ex.rasterize_uv(uv, F, S, chunk=300)  # several chunks
    assert (tri >= 0).all()
    p = np.einsum("hwk,hwkd->hwd", bary.astype(np.float64), uv[F[tri]])
    j, i = np.mgrid[0:S, 0:S]
    # row 0 is the top of the image: v = 1 - (row + 0.5) / S
    assert np.allclose(p[..., 0], (i + 0.5) / S, atol=1e-6)
    assert np.allclose(p[..., 1], 1 - (j + 0.5) / S, atol=1e-6)
    # a triangle over the lower-left half only: the other half stays empty
    tri2, _ = ex.rasterize_uv(uv, F[:1], S)
    assert 0.45 < (tri2 >= 0).mean() < 0.56


def test_uv_atlas_keeps_the_faces_and_maps_back_to_the_input():
    s = trimesh.creation.icosphere(subdivisions=3)
    V, F, uv, vmap = ex.uv_atlas(s.vertices, s.faces, size=256)
    assert F.shape == s.faces.shape and len(uv) == len(V) == len(vmap)
    assert np.array_equal(V, s.vertices[vmap])
    assert np.array_equal(vmap[F], s.faces)  # face j is input face j, corner for corner
    assert uv.min() >= 0 and uv.max() <= 1
    tri, _ = ex.rasterize_uv(uv, F, 256)
    assert (tri >= 0).mean() > 0.4  # charts fill a good part of the square


# -- baking ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def scene():
    V, F, part = ts.scene_mesh()
    cams = ts.cameras()
    shots = [ts.photo(V, F, part, c) for c in cams]
    return V, F, part, cams, [s[0] for s in shots], [s[1] for s in shots]


def _bake(scene, size=512, **kw):
    V, F, _, cams, photos, _ = scene
    V2, F2, uv, vmap = ex.uv_atlas(V, F, size=size)
    red = np.tile([0.9, 0.1, 0.1], (len(V2), 1))
    baked = ex.bake_texture(
        V2,
        F2,
        uv,
        cams,
        photos,
        size,
        normals=ex.vertex_normals(V, F)[vmap],
        vertex_colors=red,
        **kw,
    )
    return V2, F2, uv, baked


def _psnrs(scene, V, F, uv, texture):
    _, _, _, cams, photos, hits = scene
    out = []
    for cam, img, hit in zip(cams, photos, hits):
        r, ok = ts.render_textured(V, F, uv, texture, cam)
        assert (ok == hit).all()
        out.append(ts.psnr(r, img, ok))
    return np.array(out)


@pytest.mark.slow
def test_baked_texture_renders_back_the_photographs(scene, tmp_path):
    """The sphere over the ground, 6 photographs at 128x96, a 512 texture: the textured mesh,
    written as OBJ and as GLB and read back by trimesh, rendered from every training camera
    matches its photograph. Measured 54.9-58.1 dB through the 8-bit PNG (55.9-60.4 dB from
    the float texture; the rest is the photos' bilinear resampling, median error 4e-4); without the depth test (colour taken through the sphere
    for the ground behind it) 36-39 dB, without the gutter (render-back samples at chart
    borders reaching empty texels) 41-45 dB. The bound, 50 dB, sits between."""
    V2, F2, uv, baked = _bake(scene)
    # texels no view sees (the ground under the sphere, its underside) hold the vertex colour
    hidden = baked.covered & ~baked.seen
    assert hidden.sum() > 100 and 0.9 < baked.seen_fraction < 0.99
    assert np.allclose(baked.texture[hidden], [0.9, 0.1, 0.1], atol=1e-6)
    # the gutter: no texel next to a chart is left empty (they take chart colours, not black)
    assert (baked.texture.sum(-1) > 0.05).all()

    m = ex.textured_mesh(V2, F2, uv, baked.texture, normals=ex.vertex_normals(V2, F2))
    ex.write_obj(tmp_path / "t.obj", m)
    ex.write_glb(tmp_path / "t.glb", m)
    for name in ("t.obj", "t.glb"):
        back = trimesh.load(tmp_path / name, process=False, force="mesh")
        mat = back.visual.material
        img = mat.baseColorTexture if hasattr(mat, "baseColorTexture") else mat.image
        tex = np.asarray(img.convert("RGB"), np.float32) / 255
        ps = _psnrs(scene, np.asarray(back.vertices), np.asarray(back.faces), back.visual.uv, tex)
        assert ps.min() > 50.0, (name, ps)

    _, _, _, blind = _bake(scene, depth_tol=np.inf)
    assert _psnrs(scene, V2, F2, uv, blind.texture).min() < 45.0


def test_bake_checks_its_inputs(scene):
    V, F, _, cams, photos, _ = scene
    uv = np.zeros((len(V), 2))
    with pytest.raises(ValueError, match="images for"):
        ex.bake_texture(V, F, uv, cams, photos[:2], 16)
    with pytest.raises(ValueError, match="image of view"):
        ex.bake_texture(V, F, uv, cams[:1], [photos[0][:10]], 16)
    with pytest.raises(ConfigError):
        ex.bake_texture(V, F, uv, cams, photos, 0)


# -- writers -----------------------------------------------------------------------------------
def _glb_json(path):
    b = path.read_bytes()
    n = struct.unpack("<I", b[12:16])[0]
    return json.loads(b[20 : 20 + n])


def test_decimated_textured_obj_and_glb_reopen_in_trimesh_and_open3d(scene, tmp_path):
    V, F, _, cams, photos, _ = scene
    dec = ex.decimate(ex.colored_mesh(V, F, np.full((len(V), 3), 0.5)), 2000)
    V2, F2, uv, vmap = ex.uv_atlas(dec.vertices, dec.faces, size=128)
    baked = ex.bake_texture(V2, F2, uv, cams, lambda c: photos[int(c.uid)], 128)
    m = ex.textured_mesh(V2, F2, uv, baked.texture)
    files = ex.write_obj(tmp_path / "d.obj", m)
    assert [f.name for f in files] == ["d.png", "d.mtl", "d.obj"]
    assert "map_Kd d.png" in (tmp_path / "d.mtl").read_text()
    head = (tmp_path / "d.obj").read_text().splitlines()[:3]
    assert head[0].startswith("# triags") and "world frame" in head[1]
    assert head[2] == "mtllib d.mtl"
    ex.write_glb(tmp_path / "d.glb", m, extras={"views": 6})
    info = _glb_json(tmp_path / "d.glb")["scenes"][0]["extras"]["triags"]
    assert "not rotated" in info["axes"] and "+Y" in info["up"] and info["views"] == 6
    for name in ("d.obj", "d.glb"):
        t = trimesh.load(tmp_path / name, process=False, force="mesh")
        o = o3d.io.read_triangle_mesh(str(tmp_path / name), True)
        for n in (len(t.faces), len(o.triangles)):
            assert abs(n - 2000) <= 100, (name, n)
        assert t.visual.kind == "texture" and o.has_textures() and o.has_triangle_uvs()
    assert not list(tmp_path.glob(".*tmp*"))  # no temporaries left behind


def test_ply_keeps_vertex_colours_and_says_its_axes(tmp_path):
    s = trimesh.creation.icosphere(subdivisions=2)
    m = ex.colored_mesh(s.vertices, s.faces, _colour_of(s.vertices))
    ex.write_ply(tmp_path / "c.ply", m)
    header = (tmp_path / "c.ply").read_bytes().split(b"end_header")[0].decode()
    assert "comment triags: coordinates are the scene's own world frame" in header
    o = o3d.io.read_triangle_mesh(str(tmp_path / "c.ply"))
    assert len(o.triangles) == len(s.faces) and o.has_vertex_colors()
    assert np.abs(np.asarray(o.vertex_colors) - _colour_of(s.vertices)).max() <= 0.5 / 255 + 1e-6
    # untextured OBJ carries the colours on its v lines
    ex.write_obj(tmp_path / "c.obj", m)
    back = trimesh.load(tmp_path / "c.obj", process=False, force="mesh")
    assert np.abs(ex.vertex_colors(back) - _colour_of(s.vertices)).max() <= 1 / 255 + 1e-6
    assert [p.name for p in tmp_path.iterdir() if p.suffix in (".mtl", ".png")] == []


# -- .splat ------------------------------------------------------------------------------------
def _gaussians(n=300, seed=0, filt=None):
    rng = np.random.default_rng(seed)
    return {
        "means": rng.normal(size=(n, 3)).astype(np.float32),
        "log_scales": rng.normal(-3, 0.7, (n, 3)).astype(np.float32),
        "quats": rng.normal(size=(n, 4)).astype(np.float32),
        "opacity_logits": rng.normal(0, 2, n).astype(np.float32),
        "sh": rng.normal(0, 0.8, (n, 4, 3)).astype(np.float32),
        "extras": {} if filt is None else {"filter_3D": np.full(n, filt, np.float32)},
    }


def test_splat_layout_round_trip(tmp_path):
    g = _gaussians()
    ply = tmp_path / "g.ply"
    write_gaussian_ply(ply, g["means"], g["log_scales"], g["quats"], g["opacity_logits"], g["sh"])
    g = read_gaussian_ply(ply)
    n = len(g["means"])
    out = ex.write_splat(tmp_path / "g.splat", g)
    assert out.stat().st_size == 32 * n and ex.SPLAT_DTYPE.itemsize == 32
    s = ex.read_splat(out)
    # records are sorted, largest size * opacity first; find each record's Gaussian
    order = np.argsort(
        -(np.exp(g["log_scales"].astype(np.float64)).prod(1))
        / (1 + np.exp(-g["opacity_logits"].astype(np.float64))),
        kind="stable",
    )
    assert np.array_equal(s["means"], g["means"][order])
    assert np.allclose(s["scales"], np.exp(g["log_scales"][order]), rtol=1e-6)
    rgb = np.clip(0.5 + 0.28209479177387814 * g["sh"][order, 0], 0, 1)
    alpha = 1 / (1 + np.exp(-g["opacity_logits"][order]))
    assert np.abs(s["rgba"][:, :3] - rgb).max() <= 0.5 / 255 + 1e-6
    assert np.abs(s["rgba"][:, 3] - alpha).max() <= 0.5 / 255 + 1e-6
    q = g["quats"][order] / np.linalg.norm(g["quats"][order], axis=1, keepdims=True)
    assert np.abs(s["quats"] - np.clip(q, -1, 127 / 128)).max() <= 0.5 / 128 + 1e-6
    key = s["scales"].astype(np.float64).prod(1) * alpha
    assert (np.diff(key) <= 1e-12).all()


def test_splat_bakes_the_3d_filter():
    g = _gaussians(filt=0.05)
    plain = ex.splat_records(g, bake_filter=False)
    baked = ex.splat_records(g)
    assert (baked["scale"].min() >= 0.05 - 1e-6) and plain["scale"].min() < 0.01
    # the filter widens each Gaussian to sqrt(s^2 + f^2) and lowers its opacity to match
    s = np.exp(g["log_scales"].astype(np.float64))
    want = np.sort(np.sqrt(s**2 + 0.05**2).prod(1))
    assert np.allclose(np.sort(baked["scale"].astype(np.float64).prod(1)), want, rtol=1e-5)
    assert baked["rgba"][:, 3].astype(int).sum() < plain["rgba"][:, 3].astype(int).sum()
