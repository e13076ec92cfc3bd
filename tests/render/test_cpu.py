"""The C++ CPU kernels against the PyTorch reference: images to 1e-5 (float32), every gradient
to 1e-4 relative (max abs difference over max abs value, per input), on random scenes of a few
hundred Gaussians seen from several poses with off-centre principal points and non-square,
tile-misaligned images."""

import pytest
import torch

from triags.render import rasterize

OUTS = ("color", "alpha", "depth", "median_depth", "normal")


def _run(backend, args, kw, g_seed=7):
    args = [a.clone().requires_grad_() if i < 6 else a for i, a in enumerate(args)]
    kw = {
        k: (v.clone().requires_grad_() if isinstance(v, torch.Tensor) else v) for k, v in kw.items()
    }
    r = rasterize(*args, backend=backend, **kw)
    g = torch.Generator().manual_seed(g_seed)
    loss = sum((torch.randn(getattr(r, o).shape, generator=g) * getattr(r, o)).sum() for o in OUTS)
    leaves = args[:6] + [v for v in kw.values() if isinstance(v, torch.Tensor)] + [r.grad_tap]
    grads = torch.autograd.grad(loss, leaves)
    return r, grads


def _compare(args, kw):
    ref, g_ref = _run("reference", args, kw)
    cpu, g_cpu = _run("cpu", args, kw)
    assert torch.equal(ref.radii, cpu.radii)
    for o in OUTS:
        a, b = getattr(ref, o), getattr(cpu, o)
        assert a.shape == b.shape
        err = (a - b).abs().max().item()
        assert err < 1e-5, (o, err)
    assert ref.alpha.max() > 0.5  # the scene is really in view
    names = (
        ["means", "quats", "scales", "opacities", "colors", "viewmat"]
        + [k for k, v in kw.items() if isinstance(v, torch.Tensor)]
        + ["grad_tap"]
    )
    for name, a, b in zip(names, g_ref, g_cpu):
        assert a.abs().max() > 0, name
        rel = ((a - b).abs().max() / a.abs().max()).item()
        assert rel < 1e-4, (name, rel)


@pytest.mark.parametrize(
    "pose,size,off,skew",
    [
        (0, (72, 40), (7.0, -5.0), 0.0),
        (1, (50, 61), (-9.0, 4.0), 3.0),
        (2, (64, 48), (0.0, 11.0), 0.0),
    ],
)
def test_cpu_matches_reference_features(scene, camera, pose, size, off, skew):
    W, H = size
    means, quats, scales, opac, colors = scene(300, seed=pose)
    vm, K = camera(pose, W, H, cx_off=off[0], cy_off=off[1], skew=skew)
    bg = torch.tensor([0.2, 0.4, 0.1])
    _compare([means, quats, scales, opac, colors, vm, K, W, H], {"background": bg})


def test_cpu_matches_reference_sh_filters_lowpass(scene, camera):
    W, H = 56, 44
    means, quats, scales, opac, sh = scene(250, seed=5, sh_degree=3)
    vm, K = camera(3, W, H, cx_off=-4.0, cy_off=3.0)
    f3d = 0.01 + 0.02 * torch.rand(250, generator=torch.Generator().manual_seed(3))
    _compare(
        [means, quats, scales, opac, sh, vm, K, W, H],
        {"sh_degree": 3, "filter_3d": f3d, "kernel_size": 0.3},
    )


def test_cpu_reads_the_sh_pair_as_the_reference_reads_it_joined(scene, camera):
    """colors as the model's (DC, rest) pair: the CPU backend reads them apart, the reference
    joins them; the images and both tensors' gradients agree."""
    W, H = 56, 44
    means, quats, scales, opac, sh = scene(250, seed=8, sh_degree=3)
    vm, K = camera(2, W, H, cx_off=3.0)
    outs = []
    for backend in ("reference", "cpu"):
        dc = sh[:, :1].clone().requires_grad_(True)
        rest = sh[:, 1:].clone().requires_grad_(True)
        m = means.clone().requires_grad_(True)
        r = rasterize(m, quats, scales, opac, (dc, rest), vm, K, W, H, sh_degree=2, backend=backend)
        w = torch.randn(r.color.shape, generator=torch.Generator().manual_seed(1))
        outs.append((r.color.detach(), *torch.autograd.grad((w * r.color).sum(), [m, dc, rest])))
    assert outs[0][0].max() > 0.1
    for name, a, b in zip(("color", "means", "dc", "rest"), *outs):
        assert a.abs().max() > 0, name
        assert float((a - b).abs().max() / a.abs().max()) < 1e-4, name
    assert torch.equal(outs[1][3][:, 8:], torch.zeros_like(outs[1][3][:, 8:]))


@pytest.mark.parametrize("backend", ["reference", "cpu"])
def test_the_sh_rest_gets_no_gradient_at_degree_0(scene, camera, backend):
    """At degree 0 the rest is not read: it gets no gradient at all (not zeros), on every
    backend, so an optimiser leaves its state alone until the degree rises."""
    means, quats, scales, opac, sh = scene(100, seed=9, sh_degree=3)
    vm, K = camera(1, 40, 30)
    dc, rest = sh[:, :1].clone().requires_grad_(True), sh[:, 1:].clone().requires_grad_(True)
    r = rasterize(
        means, quats, scales, opac, (dc, rest), vm, K, 40, 30, sh_degree=0, backend=backend
    )
    r.color.sum().backward()
    assert rest.grad is None and float(dc.grad.abs().max()) > 0


def test_cpu_matches_reference_many_channels(scene, camera):
    W, H = 40, 36
    means, quats, scales, opac, feats = scene(200, seed=6, C=5)
    vm, K = camera(1, W, H, cx_off=3.0)
    _compare([means, quats, scales, opac, feats, vm, K, W, H], {})


def test_cpu_is_deterministic_and_thread_count_independent(scene, camera):
    W, H = 64, 48
    means, quats, scales, opac, colors = scene(300, seed=9)
    vm, K = camera(0, W, H)
    args = [means, quats, scales, opac, colors, vm, K, W, H]
    r1, g1 = _run("cpu", args, {})
    r2, g2 = _run("cpu", args, {})
    for a, b in zip(g1, g2):
        assert torch.equal(a, b)
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        r3, g3 = _run("cpu", args, {})
    finally:
        torch.set_num_threads(old)
    for o in OUTS:
        assert torch.equal(getattr(r1, o), getattr(r3, o))  # forward: no reductions across tiles
    for a, b in zip(g1, g3):  # per-pair records summed in a fixed order: bit-identical
        assert torch.equal(a, b)


def test_cpu_float64_inputs_are_rendered_in_float32(scene, camera):
    means, quats, scales, opac, colors = scene(50, seed=1, dtype=torch.float64)
    vm, K = camera(0, 32, 32, dtype=torch.float64)
    r = rasterize(means, quats, scales, opac, colors, vm, K, 32, 32, backend="cpu")
    assert r.color.dtype == torch.float32 and r.alpha.max() > 0
