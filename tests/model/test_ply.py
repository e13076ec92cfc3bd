"""Gaussian PLY I/O: round trip, the published 3DGS layout byte for byte, clear errors."""

import struct

import numpy as np
import pytest

from triags.errors import DatasetError
from triags.model.ply import bake_filter_3d, read_gaussian_ply, write_gaussian_ply, write_viewer_ply


def _gaussians(n=7, degree=3, seed=0):
    rng = np.random.default_rng(seed)
    K = (degree + 1) ** 2
    return dict(
        means=rng.normal(size=(n, 3)).astype(np.float32),
        log_scales=rng.normal(-3, 1, size=(n, 3)).astype(np.float32),
        quats=rng.normal(size=(n, 4)).astype(np.float32),
        opacity_logits=rng.normal(size=n).astype(np.float32),
        sh=rng.normal(size=(n, K, 3)).astype(np.float32),
    )


def _header(path):
    raw = path.read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    return raw[:end].decode("ascii").splitlines(), raw[end:]


@pytest.mark.parametrize("degree", [0, 1, 3])
def test_round_trip_with_extras(tmp_path, degree):
    g = _gaussians(degree=degree)
    f3d = np.linspace(0.1, 0.7, 7).astype(np.float32)
    p = write_gaussian_ply(tmp_path / "pc.ply", **g, extras={"filter_3D": f3d})
    back = read_gaussian_ply(p)
    for k, v in g.items():
        np.testing.assert_array_equal(back[k], v)
    np.testing.assert_array_equal(back["extras"]["filter_3D"], f3d)
    assert set(back["extras"]) == {"filter_3D"}
    assert not list(tmp_path.glob(".*tmp*"))  # atomic write leaves no temp file


def test_layout_matches_published_3dgs_order(tmp_path):
    """The header lists exactly the 3DGS property order, and f_rest is channel-major."""
    g = _gaussians(n=2, degree=1)
    p = write_gaussian_ply(tmp_path / "pc.ply", **g, extras={"filter_3D": np.ones(2)})
    lines, body = _header(p)
    assert lines[:3] == ["ply", "format binary_little_endian 1.0", "element vertex 2"]
    props = [ln.split()[-1] for ln in lines if ln.startswith("property")]
    assert all(ln.split()[1] == "float" for ln in lines if ln.startswith("property"))
    expected = (
        ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
        + [f"f_rest_{i}" for i in range(9)]
        + ["opacity"]
        + [f"scale_{i}" for i in range(3)]
        + [f"rot_{i}" for i in range(4)]
        + ["filter_3D"]
    )
    assert props == expected
    row = np.frombuffer(body, dtype="<f4").reshape(2, len(expected))
    np.testing.assert_array_equal(row[:, 3:6], 0.0)  # normals are zeros
    # f_rest_{c*(K-1) + k-1} = sh[:, k, c]; K-1 = 3 here: f_rest_4 is channel 1 of coefficient 2
    assert row[0, 9 + 4] == g["sh"][0, 2, 1]
    assert row[1, 9 + 0] == g["sh"][1, 1, 0]
    assert row[1, 9 + 8] == g["sh"][1, 3, 2]


def test_reads_a_hand_written_3dgs_file(tmp_path):
    """A file written by hand to the published layout (degree 1, as the 3DGS trainer writes)."""
    names = (
        ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
        + [f"f_rest_{i}" for i in range(9)]
        + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    )
    header = (
        "ply\nformat binary_little_endian 1.0\nelement vertex 1\n"
        + "".join(f"property float {n}\n" for n in names)
        + "end_header\n"
    )
    vals = (
        [1.0, 2.0, 3.0, 0, 0, 0, 0.1, 0.2, 0.3]
        + [10, 11, 12, 20, 21, 22, 30, 31, 32]  # R: k=1..3, then G, then B
        + [-2.5, -4.0, -5.0, -6.0, 0.9, 0.1, 0.2, 0.3]
    )
    p = tmp_path / "hand.ply"
    p.write_bytes(header.encode() + struct.pack("<" + "f" * len(vals), *vals))
    g = read_gaussian_ply(p)
    np.testing.assert_allclose(g["means"], [[1, 2, 3]])
    np.testing.assert_allclose(g["sh"][0, 0], [0.1, 0.2, 0.3], rtol=1e-6)
    np.testing.assert_allclose(g["sh"][0, 1:], [[10, 20, 30], [11, 21, 31], [12, 22, 32]])
    np.testing.assert_allclose(g["opacity_logits"], [-2.5])
    np.testing.assert_allclose(g["log_scales"], [[-4, -5, -6]])
    np.testing.assert_allclose(g["quats"], [[0.9, 0.1, 0.2, 0.3]], rtol=1e-6)
    assert g["extras"] == {}


def test_not_a_gaussian_file_names_missing_property(tmp_path):
    p = tmp_path / "points.ply"
    p.write_bytes(
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
        b"property float z\nend_header\n0 0 0\n"
    )
    with pytest.raises(DatasetError, match=r"points\.ply.*f_dc_0"):
        read_gaussian_ply(p)
    bad = tmp_path / "junk.ply"
    bad.write_bytes(b"not a ply at all")
    with pytest.raises(DatasetError, match="junk.ply"):
        read_gaussian_ply(bad)
    with pytest.raises(DatasetError, match="not found"):
        read_gaussian_ply(tmp_path / "absent.ply")


def test_shape_errors(tmp_path):
    g = _gaussians()
    g["sh"] = g["sh"][:, :5]
    with pytest.raises(ValueError, match="degree"):
        write_gaussian_ply(tmp_path / "x.ply", **g)


def test_viewer_export_bakes_filter_and_pads_degree(tmp_path):
    g = _gaussians(n=5, degree=1)
    f = np.array([0.0, 0.01, 0.05, 0.1, 0.2], np.float32)
    p = write_viewer_ply(tmp_path / "v.ply", **g, filter_3d=f)
    lines, body = _header(p)
    props = [ln.split()[-1] for ln in lines if ln.startswith("property")]
    assert len(props) == 62 and props[-1] == "rot_3"  # SIBR's degree-3 struct, nothing more
    assert len(body) == 5 * 62 * 4
    v = read_gaussian_ply(p)
    np.testing.assert_array_equal(v["sh"][:, :4], g["sh"])
    np.testing.assert_array_equal(v["sh"][:, 4:], 0.0)
    # the baked Gaussian's covariance and opacity, written out by hand
    s2 = np.exp(2 * g["log_scales"].astype(np.float64))
    np.testing.assert_allclose(np.exp(2 * v["log_scales"]), s2 + f[:, None] ** 2, rtol=1e-5)
    a0 = 1 / (1 + np.exp(-g["opacity_logits"].astype(np.float64)))
    a1 = 1 / (1 + np.exp(-v["opacity_logits"].astype(np.float64)))
    np.testing.assert_allclose(a1, a0 * np.sqrt(np.prod(s2 / (s2 + f[:, None] ** 2), 1)), rtol=1e-5)
    # no filter: unchanged
    ls, op = bake_filter_3d(g["log_scales"], g["opacity_logits"], np.zeros(5))
    np.testing.assert_allclose(ls, g["log_scales"], atol=1e-6)
    np.testing.assert_allclose(op, g["opacity_logits"], atol=1e-4)
