"""The CUDA backend against the C++ CPU kernels and the PyTorch reference (needs a GPU).

Same tolerances as the CPU kernels against the reference: forward max abs error < 1e-5 (float32),
the gradient of every input (and of the densification tap) within 1e-4 relative (max abs error
over max magnitude). Random scenes, several poses, off-centre principal points, non-square images,
plain features, SH colours, a channel count that takes the padding path, a 3D filter, and a scene
dense enough that tiles hold more than one 256-record batch. Skipped without a GPU;
``scripts/gpu_check.sh`` runs it on one.
"""

import pytest
import torch

from tests.helpers.cameras import ring_pose
from tests.helpers.gaussians import random_gaussians
from triags.render import available_backends, rasterize

pytestmark = pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs a CUDA GPU (scripts/gpu_check.sh runs these)"
)

OUTS = ("color", "alpha", "depth", "median_depth", "normal")
INPUTS = ("means", "quats", "scales", "opacities", "colors", "background", "filter_3d")


def _run(backend, device, case):
    """Render, backprop a fixed random weighting of every output; outputs and grads on CPU."""
    g = torch.Generator().manual_seed(case["seed"] + 100)
    leaves = {
        k: v.detach().clone().to(device).requires_grad_(True)
        for k, v in case["inputs"].items()
        if v is not None
    }
    W, H = case["size"]
    leaves["viewmat"] = case["vm"].clone().to(device).requires_grad_(True)  # pose gradients
    r = rasterize(
        leaves["means"],
        leaves["quats"],
        leaves["scales"],
        leaves["opacities"],
        leaves["colors"],
        leaves["viewmat"],
        case["K"].to(device),
        W,
        H,
        sh_degree=case.get("sh_degree"),
        background=leaves.get("background"),
        filter_3d=leaves.get("filter_3d"),
        backend=backend,
    )
    loss = 0.0
    outs = {}
    for name in OUTS:
        img = getattr(r, name)
        wgt = torch.randn(img.shape, generator=g).to(device)
        loss = loss + (img * wgt).sum()
        outs[name] = img.detach().cpu()
    loss.backward()
    grads = {k: v.grad.detach().cpu() for k, v in leaves.items()}
    grads["grad_tap"] = r.grad_tap.grad.detach().cpu()
    outs["radii"] = r.radii.cpu()
    return r.backend, outs, grads


def _case(
    seed,
    n,
    size,
    pose,
    cx_off=0.0,
    cy_off=0.0,
    C=3,
    sh_degree=None,
    bg=False,
    filt=False,
    scale_hi=0.15,
):
    means, quats, scales, opac, colors = random_gaussians(
        n=n, seed=seed, C=C, sh_degree=sh_degree, scale_hi=scale_hi
    )
    vm, K = ring_pose(pose=pose, width=size[0], height=size[1], cx_off=cx_off, cy_off=cy_off)
    g = torch.Generator().manual_seed(seed + 7)
    inputs = dict(
        means=means,
        quats=quats,
        scales=scales,
        opacities=opac,
        colors=colors,
        background=torch.rand(C if sh_degree is None else 3, generator=g) if bg else None,
        filter_3d=0.01 + 0.02 * torch.rand(n, generator=g) if filt else None,
    )
    return dict(seed=seed, inputs=inputs, vm=vm, K=K, size=size, sh_degree=sh_degree)


CASES = {
    "rgb": lambda: _case(0, 300, (64, 48), 0),
    "sh2_offcentre": lambda: _case(
        1, 300, (80, 40), 1, cx_off=5.0, cy_off=-3.0, sh_degree=2, bg=True
    ),
    "c5_padded_filter": lambda: _case(2, 400, (50, 70), 2, cx_off=-4.0, C=5, bg=True, filt=True),
    "c1": lambda: _case(3, 200, (40, 32), 3, C=1, bg=True),
    "dense_multibatch": lambda: _case(4, 4000, (96, 72), 0, scale_hi=0.08),
}


def _rel(a, b):
    return ((a - b).abs().max() / b.abs().max().clamp_min(1e-12)).item()


@pytest.fixture(scope="module")
def cpu_ok():
    if "cpu" not in available_backends():
        pytest.skip("the C++ CPU extension does not build here")
    return True


@pytest.mark.parametrize("name", list(CASES))
def test_cuda_matches_cpu_forward_and_every_gradient(name, cpu_ok):
    case = CASES[name]()
    b_gpu, o_gpu, g_gpu = _run("cuda", "cuda", case)
    b_cpu, o_cpu, g_cpu = _run("cpu", "cpu", case)
    assert (b_gpu, b_cpu) == ("cuda", "cpu")
    assert torch.equal(o_gpu["radii"], o_cpu["radii"])
    assert o_cpu["alpha"].max() > 0.5  # the scene is really in view
    for k in OUTS:
        err = (o_gpu[k] - o_cpu[k]).abs().max().item()
        assert err < 1e-5, f"{name}: forward {k} differs by {err:.3g}"
    assert set(g_gpu) == set(g_cpu)
    for k in g_cpu:
        assert g_cpu[k].abs().max() > 0, f"{name}: no gradient reached {k}"
        rel = _rel(g_gpu[k], g_cpu[k])
        assert rel < 1e-4, f"{name}: d/d{k} relative error {rel:.3g}"


@pytest.mark.parametrize("name", ["rgb", "sh2_offcentre", "c5_padded_filter"])
def test_cuda_matches_reference(name):
    case = CASES[name]()
    _, o_gpu, g_gpu = _run("cuda", "cuda", case)
    _, o_ref, g_ref = _run("reference", "cuda", case)  # the dense definition, on the GPU too
    for k in OUTS:
        err = (o_gpu[k] - o_ref[k]).abs().max().item()
        assert err < 1e-5, f"{name}: forward {k} differs from the reference by {err:.3g}"
    for k in g_ref:
        rel = _rel(g_gpu[k], g_ref[k])
        assert rel < 1e-4, f"{name}: d/d{k} relative error vs reference {rel:.3g}"


def test_auto_picks_cuda_for_cuda_tensors_and_nothing_in_view_is_background():
    case = _case(5, 50, (48, 32), 0, bg=True)
    inp = {k: (v.cuda() if v is not None else None) for k, v in case["inputs"].items()}
    vm = case["vm"].clone()
    vm[:3, 3] += torch.tensor([0.0, 0.0, -100.0])  # everything behind the camera
    r = rasterize(
        inp["means"],
        inp["quats"],
        inp["scales"],
        inp["opacities"],
        inp["colors"],
        vm.cuda(),
        case["K"].cuda(),
        48,
        32,
        background=inp["background"],
    )
    assert r.backend == "cuda"
    assert (r.radii == 0).all()
    assert torch.allclose(r.color, inp["background"].expand(32, 48, 3))
    assert (r.alpha == 0).all() and (r.depth == 0).all() and (r.normal == 0).all()
