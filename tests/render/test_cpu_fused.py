"""The C++ SH colour kernel (csrc/cpu/sh.cpp) against its PyTorch definition."""

import pytest
import torch

from triags.render import cpu
from triags.render.projection import view_colors


def _grads(out, w, inputs):
    return torch.autograd.grad((out * w).sum(), inputs, allow_unused=True, materialize_grads=True)


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_sh_colors_match_pytorch(scene, camera, degree):
    means, _, _, _, colors = scene(300, seed=degree, sh_degree=3)
    colors[:40, 0] -= 2.0  # some colours below zero: the clamp's zero-gradient branch runs
    vm, _ = camera(1)
    means, colors, vm = (t.clone().requires_grad_(True) for t in (means, colors, vm))
    coeffs = colors[:, : (degree + 1) ** 2]  # a strided view, as the trainer passes
    ref = view_colors(means, coeffs, vm, degree)
    ours = cpu.sh_colors(means, coeffs, vm, degree)
    assert (ref == 0).any() and (ref > 0).any()
    torch.testing.assert_close(ours, ref, atol=2e-6, rtol=1e-5)
    w = torch.randn_like(ref)
    g_ours = _grads(ours, w, [means, colors, vm])
    for g_r, g_o, name in zip(
        _grads(ref, w, [means, colors, vm]), g_ours, ["means", "sh", "viewmat"]
    ):
        scale = g_r.abs().max().clamp_min(1e-6)
        assert float((g_o - g_r).abs().max() / scale) < 1e-4, name
    if degree > 0:
        assert float(g_ours[0].abs().max()) > 0  # the view direction matters


def test_sh_colors_thread_count_independent(scene, camera):
    means, _, _, _, colors = scene(500, seed=3, sh_degree=3)
    vm, _ = camera(2)
    means.requires_grad_(True)
    colors.requires_grad_(True)
    outs = []
    n0 = torch.get_num_threads()
    try:
        for nt in (1, 2):
            torch.set_num_threads(nt)
            out = cpu.sh_colors(means, colors, vm, 3)
            outs.append((out.detach(), *torch.autograd.grad(out.sum(), [means, colors])))
    finally:
        torch.set_num_threads(n0)
    for a, b in zip(*outs):
        assert torch.equal(a, b)


@pytest.mark.parametrize("degree", [0, 1, 3])
def test_sh_colors_read_dc_and_rest_apart(scene, camera, degree):
    """The model's separate DC and rest tensors give the joined tensor's colours and its
    gradients, split; the rest rows above the degree get zeros."""
    means, _, _, _, colors = scene(300, seed=10 + degree, sh_degree=3)
    colors[:40, 0] -= 2.0
    vm, _ = camera(2)
    dc = colors[:, :1].clone().requires_grad_(True)
    rest = colors[:, 1:].clone().requires_grad_(True)
    joined = colors.clone().requires_grad_(True)
    means = means.requires_grad_(True)
    ref = view_colors(means, joined[:, : (degree + 1) ** 2], vm, degree)
    ours = cpu.sh_colors(means, (dc, rest), vm, degree)
    torch.testing.assert_close(ours, ref, atol=2e-6, rtol=1e-5)
    w = torch.randn_like(ref)
    if degree == 0:  # the rest is not read: no gradient at all, as before the degree rises
        g = torch.autograd.grad(ours.sum(), [rest], allow_unused=True, retain_graph=True)
        assert g == (None,)
    g_ref = _grads(ref, w, [means, joined])
    g_ours = _grads(ours, w, [means, dc, rest])
    torch.testing.assert_close(g_ours[0], g_ref[0], atol=1e-6, rtol=1e-4)
    torch.testing.assert_close(torch.cat(g_ours[1:], 1), g_ref[1], atol=1e-6, rtol=1e-4)
    assert float(g_ours[1].abs().max()) > 0
    nb = (degree + 1) ** 2
    assert torch.equal(g_ours[2][:, nb - 1 :], torch.zeros_like(g_ours[2][:, nb - 1 :]))
    if degree > 0:
        assert float(g_ours[2][:, : nb - 1].abs().max()) > 0
