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
