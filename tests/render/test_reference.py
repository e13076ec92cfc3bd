"""The PyTorch reference: analytic cases, gradients against float64 finite differences, input
validation. It is the definition the C++ kernels are held to (test_cpu.py)."""

import math

import pytest
import torch

from tests.helpers.gaussians import random_gaussians
from triags.cameras import look_at, qvec_to_rotmat
from triags.errors import BackendError
from triags.render import RenderResult, rasterize

F64 = torch.float64


def _disk_setup(dtype):
    # One very flat Gaussian (a disk of radius ~0.5) tilted ~50 degrees to the view.
    ang = math.radians(50)
    q = torch.tensor([[math.cos(ang / 2), math.sin(ang / 2), 0.0, 0.0]], dtype=dtype)
    means = torch.tensor([[0.1, -0.05, 0.2]], dtype=dtype)
    scales = torch.tensor([[0.5, 0.4, 1e-4]], dtype=dtype)
    opac = torch.tensor([0.99], dtype=dtype)
    colors = torch.tensor([[0.2, 0.5, 0.9]], dtype=dtype)
    vm = look_at([0.0, -3.0, 0.5], [0.0, 0.0, 0.0]).to(dtype)
    K = torch.tensor([[70.0, 0, 30.0], [0, 75.0, 27.0], [0, 0, 1]], dtype=dtype)
    return means, q, scales, opac, colors, vm, K


@pytest.mark.parametrize(
    "backend,dtype", [("reference", F64), ("reference", torch.float32), ("cpu", torch.float32)]
)
def test_flat_disk_depth_is_ray_plane_intersection(backend, dtype):
    means, q, scales, opac, colors, vm, K = _disk_setup(dtype)
    W, H = 64, 56
    r = rasterize(means, q, scales, opac, colors, vm, K, W, H, backend=backend)
    # Exact plane: world normal = third column of R(q), through the mean; into camera space.
    R = vm[:3, :3].double()
    n_w = qvec_to_rotmat(q[0].double())[:, 2]
    n_c = R @ n_w
    mu_c = R @ means[0].double() + vm[:3, 3].double()
    if n_c @ mu_c > 0:
        n_c = -n_c
    u = torch.arange(W, dtype=F64) + 0.5
    v = torch.arange(H, dtype=F64) + 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    rays = torch.stack([uu, vv, torch.ones_like(uu)], -1) @ torch.linalg.inv(K.double()).T
    z_true = (n_c @ mu_c) / (rays @ n_c)
    dom = r.alpha[..., 0].double() > 0.5
    assert dom.sum() > 200  # the disk covers a good part of the image
    rel = ((r.depth[..., 0].double() - z_true).abs() / z_true)[dom]
    assert rel.max() < 1e-4
    med_rel = ((r.median_depth[..., 0].double() - z_true).abs() / z_true)[dom]
    assert med_rel.max() < 1e-4
    nerr = (r.normal.double() - n_c).norm(dim=-1)[dom]
    assert nerr.max() < 1e-4
    # Obliquity is real: depth varies by more than 10% across the disk.
    assert z_true[dom].max() / z_true[dom].min() > 1.1


def test_normal_matches_rade_gs_formula():
    """n = normalise(J_ray^T n_ray) of spec 2.3 equals our -Sigma_c^-1 mu_c direction."""
    means, quats, scales, opac, colors = (t.double() for t in _scene(30, 3))
    vm = look_at([0.0, -3.0, 0.4], [0, 0, 0]).double()
    from triags.render.projection import preprocess, quat_to_rotmat

    K = torch.tensor([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]], dtype=F64)
    p = preprocess(means, quats, scales, opac, colors, vm, K, 64, 48)
    Rw, tw = vm[:3, :3], vm[:3, 3]
    for i in range(30):
        t = Rw @ means[i] + tw
        Rq = quat_to_rotmat(quats[i : i + 1])[0]
        cov_c = Rw @ Rq @ torch.diag(scales[i] ** 2) @ Rq.T @ Rw.T
        u, v = t[0] / t[2], t[1] / t[2]
        rc = torch.stack([u, v, torch.ones_like(u)])
        m = torch.linalg.solve(cov_c, rc)
        m = m / m.norm()
        Nm = torch.stack(
            [
                torch.stack([v * v + 1, -u * v, -u]),
                torch.stack([-u * v, u * u + 1, -v]),
                torch.zeros(3, dtype=F64),
            ]
        )
        pv = Nm @ m / (m @ rc)
        l, nl = t.norm(), rc @ rc
        n_ray = torch.stack([-pv[0] * l / nl, -pv[1] * l / nl, -torch.ones((), dtype=F64)])
        J = torch.stack(
            [
                torch.stack([1 / t[2], torch.zeros((), dtype=F64), -t[0] / t[2] ** 2]),
                torch.stack([torch.zeros((), dtype=F64), 1 / t[2], -t[1] / t[2] ** 2]),
                t / l,
            ]
        )
        n = J.T @ n_ray
        n = n / n.norm()
        assert torch.allclose(n, p.normal[i], atol=1e-9)


def _scene(n, seed, dtype=torch.float32):
    """Drawn in float32, then cast: the float64 cases keep the values they were tuned with."""
    g = random_gaussians(n, seed, scale_lo=0.03, scale_hi=0.18, opacity_lo=0.05, opacity_hi=0.95)
    return tuple(t.to(dtype) for t in g)


@pytest.mark.parametrize("backend", ["reference", "cpu"])
def test_opaque_front_gives_its_median_depth(backend):
    # Two fronto-parallel disks on the optical axis: an opaque one at z=2 before one at z=3.
    means = torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, 3.0]])
    quats = torch.tensor([[1.0, 0, 0, 0], [1.0, 0, 0, 0]])
    scales = torch.tensor([[0.4, 0.4, 1e-3], [0.8, 0.8, 1e-3]])
    opac = torch.tensor([0.99, 0.9])
    colors = torch.tensor([[1.0, 0, 0], [0, 1.0, 0]])
    vm = torch.eye(4)
    K = torch.tensor([[40.0, 0, 20], [0, 40.0, 20], [0, 0, 1]])
    r = rasterize(means, quats, scales, opac, colors, vm, K, 40, 40, backend=backend)
    c = r.median_depth[20, 20, 0]
    assert abs(c.item() - 2.0) < 1e-5
    # The expected depth mixes in the back disk (front alpha is capped at 0.99).
    # Pixel (20, 20) sits 0.5 px off both centres; sigmas are 0.4*40/2 and 0.8*40/3 px.
    a1 = 0.99 * math.exp(-0.25 / 8.0**2)
    a2 = 0.9 * math.exp(-0.25 / (0.8 * 40 / 3) ** 2)
    exp_d = (a1 * 2 + (1 - a1) * a2 * 3) / (a1 + (1 - a1) * a2)
    assert abs(r.depth[20, 20, 0].item() - exp_d) < 1e-4
    # Far outside the front disk's 3-sigma region only the back one is seen.
    assert abs(r.median_depth[20, 38, 0].item() - 3.0) < 1e-5
    assert torch.allclose(r.normal[20, 20], torch.tensor([0.0, 0, -1.0]), atol=1e-6)


@pytest.mark.parametrize("backend", ["reference", "cpu"])
def test_nothing_in_view_gives_background(backend):
    means, quats, scales, opac, colors = _scene(20, 1)
    vm = look_at([0, -3, 0], [0, 0, 0]).float()
    vm_away = look_at([0, -3, 0], [0, -6, 0]).float()  # looks away from the Gaussians
    K = torch.tensor([[50.0, 0, 20], [0, 50.0, 15], [0, 0, 1]])
    bg = torch.tensor([0.1, 0.2, 0.3])
    vm_behind = torch.eye(4)
    vm_behind[2, 3] = -2.0  # camera z of every Gaussian in [-2.6, -1.4]
    for v in (vm_away, vm_behind):
        r = rasterize(
            means, quats, scales, opac, colors, v, K, 40, 30, background=bg, backend=backend
        )
        assert torch.equal(r.color, bg.expand(30, 40, 3))
        assert torch.count_nonzero(r.alpha) == 0
        assert torch.count_nonzero(r.depth) == 0 and torch.count_nonzero(r.normal) == 0
        assert torch.count_nonzero(r.median_depth) == 0
    assert (
        rasterize(means, quats, scales, opac, colors, vm_away, K, 40, 30, backend=backend).radii
        == 0
    ).all()
    r = rasterize(means, quats, scales, opac, colors, vm, K, 40, 30, background=bg, backend=backend)
    assert (r.radii > 0).sum() > 10 and r.alpha.max() > 0.5


@pytest.mark.parametrize("backend", ["reference", "cpu"])
def test_behind_camera_and_past_far_plane_contribute_nothing(backend):
    means, quats, scales, opac, colors = _scene(40, 2)
    vm = look_at([0, -3, 0], [0, 0, 0]).float()
    K = torch.tensor([[50.0, 0, 22], [0, 50.0, 14], [0, 0, 1]])
    base = rasterize(
        means, quats, scales, opac, colors, vm, K, 40, 30, far_plane=5.0, backend=backend
    )
    # Extra Gaussians: behind the camera (mirror of the scene) and past the far plane.
    eye = torch.tensor([0.0, -3.0, 0.0])
    behind = 2 * eye - means
    far = means + torch.tensor([0.0, 4.0, 0.0])  # camera z ~ 7 > 5
    cat = lambda *t: torch.cat(t)  # noqa: E731
    r = rasterize(
        cat(means, behind, far),
        cat(quats, quats, quats),
        cat(scales, scales * 3, scales * 3),
        cat(opac, opac, opac),
        cat(colors, colors, colors),
        vm,
        K,
        40,
        30,
        far_plane=5.0,
        backend=backend,
    )
    assert (r.radii[40:] == 0).all()
    for a, b in (
        (r.color, base.color),
        (r.alpha, base.alpha),
        (r.depth, base.depth),
        (r.median_depth, base.median_depth),
        (r.normal, base.normal),
    ):
        assert torch.equal(a, b)


def _fd_case(seed, **kw):
    means, quats, scales, opac, colors = _scene(10, seed, F64)
    means = means * 0.5
    vm = look_at([0.4, -2.5, 0.7], [0, 0, 0]).double()
    K = torch.tensor([[30.0, 0.3, 13.0], [0, 31.0, 9.5], [0, 0, 1]], dtype=F64)
    return means, quats, scales, opac, colors, vm, K


@pytest.mark.parametrize("seed", [0, 1])
def test_reference_gradients_match_finite_differences(seed):
    """Directional float64 central differences, three random directions per input."""
    means, quats, scales, opac, colors, vm, K = _fd_case(seed)
    g = torch.Generator().manual_seed(10 + seed)
    W, H = 24, 20
    wts = [torch.randn(H, W, c, generator=g, dtype=F64) for c in (3, 1, 1, 1, 3)]
    f3d = 0.02 * torch.rand(10, generator=g, dtype=F64)
    bg = torch.tensor([0.3, 0.1, 0.7], dtype=F64)

    def loss(means, quats, scales, opac, colors, vm, f3d, bg):
        r = rasterize(
            means,
            quats,
            scales,
            opac,
            colors,
            vm,
            K,
            W,
            H,
            filter_3d=f3d,
            background=bg,
            kernel_size=0.1,
            backend="reference",
        )
        outs = (r.color, r.alpha, r.depth, r.median_depth, r.normal)
        return sum((w * o).sum() for w, o in zip(wts, outs))

    x0 = [means, quats, scales, opac, colors, vm, f3d, bg]
    inputs = [t.clone().requires_grad_() for t in x0]
    grads = torch.autograd.grad(loss(*inputs), inputs)
    eps = 1e-6
    with torch.no_grad():
        for i, (x, gr) in enumerate(zip(x0, grads)):
            assert gr.abs().max() > 1e-3, i  # every input really matters in this scene
            for _ in range(3):
                d = torch.randn(x.shape, generator=g, dtype=F64)
                if i == 5:
                    d[3] = 0  # keep the last row of viewmat (0, 0, 0, 1)
                xp = [t + eps * d if j == i else t for j, t in enumerate(x0)]
                xm = [t - eps * d if j == i else t for j, t in enumerate(x0)]
                fd = (loss(*xp) - loss(*xm)) / (2 * eps)
                an = (gr * d).sum()
                assert abs(fd - an) <= 1e-5 * max(1.0, abs(an)), (i, fd.item(), an.item())


def test_median_gradient_reaches_only_its_gaussian_plane():
    means = torch.tensor([[0.0, 0.0, 2.0], [0.02, 0.0, 3.0]], dtype=F64, requires_grad=True)
    quats = torch.tensor([[1.0, 0.1, 0, 0], [1.0, 0, 0.1, 0]], dtype=F64)
    scales = torch.tensor([[0.3, 0.3, 1e-2], [0.6, 0.6, 1e-2]], dtype=F64)
    opac = torch.tensor([0.9, 0.9], dtype=F64, requires_grad=True)
    colors = torch.rand(2, 3, dtype=F64)
    K = torch.tensor([[30.0, 0, 15], [0, 30.0, 15], [0, 0, 1]], dtype=F64)
    r = rasterize(
        means, quats, scales, opac, colors, torch.eye(4, dtype=F64), K, 30, 30, backend="reference"
    )
    r.median_depth[15, 15, 0].backward()
    assert opac.grad is None or opac.grad.abs().max() == 0  # no opacity gradient
    assert means.grad[1].abs().max() == 0  # the back Gaussian does not define it
    assert means.grad[0, 2] > 0  # moving the front one back moves the median back


def test_grad_tap_abs_dominates_plain():
    means, quats, scales, opac, colors = _scene(30, 4)
    means.requires_grad_()
    vm = look_at([0, -3, 0.5], [0, 0, 0]).float()
    K = torch.tensor([[40.0, 0, 20], [0, 40.0, 16], [0, 0, 1]])
    r = rasterize(means, quats, scales, opac, colors, vm, K, 40, 32, backend="reference")
    assert isinstance(r, RenderResult) and r.grad_tap is not None
    (r.color * torch.linspace(-1, 1, 40)[None, :, None]).sum().backward()
    g = r.grad_tap.grad
    assert (g[:, 2] >= g[:, :2].abs().sum(1) - 1e-5).all()
    assert (g[r.radii == 0] == 0).all() and g[:, 2].max() > 0


ARGS = ["means", "quats", "scales", "opacities", "colors", "viewmat", "K"]


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
@pytest.mark.parametrize("which", range(7))
def test_nonfinite_input_raises_value_error_naming_it(which, bad):
    means, quats, scales, opac, colors = _scene(5, 0)
    vm = look_at([0, -3, 0], [0, 0, 0]).float()
    K = torch.tensor([[50.0, 0, 20], [0, 50.0, 15], [0, 0, 1]])
    args = [means, quats, scales, opac, colors, vm, K]
    args[which] = args[which].clone()
    args[which].view(-1)[0] = bad
    with pytest.raises(ValueError, match=ARGS[which]):
        rasterize(*args, 40, 30, backend="reference")


def test_bad_shapes_and_backends():
    means, quats, scales, opac, colors = _scene(5, 0)
    vm = torch.eye(4)
    K = torch.tensor([[50.0, 0, 20], [0, 50.0, 15], [0, 0, 1]])
    with pytest.raises(ValueError, match="quats"):
        rasterize(means, quats[:, :3], scales, opac, colors, vm, K, 40, 30)
    with pytest.raises(ValueError, match="sh_degree"):
        rasterize(
            means, quats, scales, opac, colors[:, None].expand(5, 4, 3), vm, K, 40, 30, sh_degree=2
        )
    with pytest.raises(ValueError, match="background"):
        rasterize(means, quats, scales, opac, colors, vm, K, 40, 30, background=torch.zeros(4))
    with pytest.raises(BackendError, match="CUDA"):
        rasterize(means, quats, scales, opac, colors, vm, K, 40, 30, backend="cuda")
    with pytest.raises(BackendError, match="unknown backend"):
        rasterize(means, quats, scales, opac, colors, vm, K, 40, 30, backend="gpu")


def test_check_finite_off_skips_only_the_value_scans():
    means, quats, scales, opac, colors = _scene(5, 0)
    vm = look_at([0, -3, 0], [0, 0, 0]).float()
    K = torch.tensor([[50.0, 0, 20], [0, 50.0, 15], [0, 0, 1]])
    good = rasterize(means, quats, scales, opac, colors, vm, K, 40, 30, backend="reference")
    again = rasterize(
        means, quats, scales, opac, colors, vm, K, 40, 30, backend="reference", check_finite=False
    )
    assert torch.equal(good.color, again.color)
    bad = means.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="means"):
        rasterize(bad, quats, scales, opac, colors, vm, K, 40, 30, backend="reference")
    # the caller vouched for the values: no scan, a NaN goes through (it renders, unchecked)
    rasterize(
        bad, quats, scales, opac, colors, vm, K, 40, 30, backend="reference", check_finite=False
    )
    # shapes are still checked
    with pytest.raises(ValueError, match="quats"):
        rasterize(means, quats[:, :3], scales, opac, colors, vm, K, 40, 30, check_finite=False)
