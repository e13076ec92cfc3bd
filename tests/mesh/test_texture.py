"""The texture fit: its linear model is the renderer's bilinear lookup, it sharpens a baked
texture for the photographs it was fitted to and for a view it never saw, and its damping
holds texels to the baked colours."""

import numpy as np
import open3d as o3d
import pytest

from tests.helpers import textured as ts
from triags.errors import ConfigError
from triags.mesh import export as ex
from triags.mesh.texture import _interior, fit_texture, texel_taps


@pytest.fixture(scope="module")
def scene():
    V, F, part = ts.scene_mesh()
    cams = ts.cameras()
    photos = [ts.photo(V, F, part, c)[0] for c in cams]
    V2, F2, uv, vmap = ex.uv_atlas(V, F, size=48)
    baked = ex.bake_texture(V2, F2, uv, cams, photos, 48, normals=ex.vertex_normals(V, F)[vmap])
    return V2, F2, uv, cams, photos, baked.texture


def _psnr(scene, texture, views):
    V, F, uv, cams, photos, _ = scene
    rc = ex._raycaster(V, F)
    out = []
    for i in views:
        r, ok = ts.render_textured(V, F, uv, texture, cams[i])
        out.append(ts.psnr(r, photos[i], ok & _interior(ex.mesh_depth(rc, cams[i]), 0.05)))
    return np.array(out)


def test_texel_taps_is_the_renderers_bilinear_lookup(scene):
    """A random texture rendered by the test renderer (its own bilinear code) equals the fit's
    model: ray hit -> UV -> four texels and weights."""
    V, F, uv, cams, _, _ = scene
    tex = np.random.default_rng(0).random((48, 48, 3)).astype(np.float32)
    cam = cams[2]
    want, ok = ts.render_textured(V, F, uv, tex, cam)
    hit = ex._raycaster(V, F).cast_rays(o3d.core.Tensor(ex._camera_rays(cam)))
    prim = hit["primitive_ids"].numpy()[ok].astype(np.int64)
    b = hit["primitive_uvs"].numpy()[ok].astype(np.float64)
    f = F[prim]
    p = (1 - b[:, :1] - b[:, 1:]) * uv[f[:, 0]] + b[:, :1] * uv[f[:, 1]] + b[:, 1:] * uv[f[:, 2]]
    idx, w = texel_taps(p, 48)
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-12)
    got = np.einsum("nk,nkc->nc", w, tex.reshape(-1, 3)[idx])
    np.testing.assert_allclose(got, want[ok], atol=2e-5)


@pytest.mark.slow
def test_fit_sharpens_the_bake_for_its_photos_and_for_an_unseen_view(scene):
    """Exact geometry, a coarse 48x48 texture (each texel spans ~2 pixels): the bake resamples
    the photos twice and renders back at 43-45 dB; fitted, 55-56 dB on the six photos and
    54.8 dB on view 0 when fitted to the other five (bake 44.7). Bounds halfway."""
    V, F, uv, cams, photos, baked = scene
    before = _psnr(scene, baked, range(6))
    assert before.max() < 46.5
    fit = fit_texture(V, F, uv, cams, photos, baked)
    assert fit.rms_after < 0.5 * fit.rms_before and fit.pixels > 6 * 3000
    assert _psnr(scene, fit.texture, range(6)).min() > 51.0
    held = fit_texture(V, F, uv, cams[1:], photos[1:], baked)
    assert _psnr(scene, held.texture, [0])[0] > before[0] + 5.0


def test_damping_holds_the_texture_and_inputs_are_checked(scene):
    V, F, uv, cams, photos, baked = scene
    stiff = fit_texture(V, F, uv, cams[:2], photos[:2], baked, damp=1e4, iterations=20)
    assert np.abs(stiff.texture - baked).max() < 1e-3
    assert stiff.rms_after == pytest.approx(stiff.rms_before, rel=1e-3)
    with pytest.raises(ConfigError, match="texture must be"):
        fit_texture(V, F, uv, cams, photos, baked[:, :10])
    with pytest.raises(ValueError, match="images for"):
        fit_texture(V, F, uv, cams, photos[:2], baked)
    with pytest.raises(ValueError, match="image of view"):
        fit_texture(V, F, uv, cams[:1], [photos[0][:10]], baked)
