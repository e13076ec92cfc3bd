"""The kernel wrappers refuse a wrong shape, dtype or device with a message naming the kernel
and the argument, before any address reaches C++. (The values are held to the PyTorch
definitions by the tests of each caller: tests/render, tests/losses.)"""

import math

import pytest
import torch

from triags import native
from triags.native import cpu as kernels

pytestmark = pytest.mark.skipif(
    not native.available(), reason="the C++ extension does not build here"
)


def _depth_normal_inputs(H=6, W=5, M=2):
    g = torch.Generator().manual_seed(0)
    normal = torch.nn.functional.normalize(torch.randn(H, W, 3, generator=g), dim=-1)
    depths = 1.0 + torch.rand(M, H, W, generator=g)
    rays = torch.cat([torch.rand(H, W, 2, generator=g) - 0.5, torch.ones(H, W, 1)], -1)
    return normal, depths, rays


def test_wrong_shape_dtype_and_device_are_named():
    normal, depths, rays = _depth_normal_inputs()
    with pytest.raises(ValueError, match=r"depth_normal_forward: rays must have shape \(6, 5, 3\)"):
        kernels.depth_normal_forward(normal, depths, rays[:, :4])
    with pytest.raises(ValueError, match="depth_normal_forward: normal must be torch.float32"):
        kernels.depth_normal_forward(normal.double(), depths, rays)
    with pytest.raises(ValueError, match="consensus_solve: weights must have shape"):
        kernels.consensus_solve(
            torch.zeros(4, 3, 2),
            torch.zeros(3, 3, 4),
            torch.zeros(4, 2),
            torch.zeros(4, 3),
            torch.ones(4),
        )
    irls = (torch.zeros(4, 3, 2), torch.zeros(3, 3, 4), torch.ones(4, 3), torch.zeros(4, 3))
    with pytest.raises(ValueError, match=r"consensus_irls: Y must have shape \(4, 2, 3\)"):
        kernels.consensus_irls(*irls, torch.ones(4), torch.zeros(4, 3, 3), 0.1, 2)
    with pytest.raises(ValueError, match="consensus_irls: iters must be >= 0 and scale positive"):
        kernels.consensus_irls(*irls, torch.ones(4), torch.zeros(4, 2, 3), 0.0, 2)
    with pytest.raises(ValueError, match="plane_homographies: normal must have shape"):
        kernels.plane_homographies(
            torch.zeros(5, 2),
            torch.ones(5),
            torch.zeros(5, 2),
            torch.eye(3),
            torch.eye(4),
            torch.eye(3),
            torch.eye(4),
        )
    with pytest.raises(
        ValueError, match="sh_forward: means must be a tensor with a leading dimension"
    ):
        kernels.sh_forward([[0.0, 0.0, 0.0]], torch.zeros(1, 1, 3), torch.zeros(3), 0)
    if torch.cuda.is_available():
        with pytest.raises(ValueError, match="must be on the cpu"):
            kernels.depth_normal_forward(normal.cuda(), depths, rays)


def test_non_contiguous_inputs_give_the_contiguous_result():
    normal, depths, rays = _depth_normal_inputs()
    ref = kernels.depth_normal_forward(normal, depths, rays)
    strided = torch.empty(5, 6, 3).transpose(0, 1)  # (6, 5, 3), not contiguous
    strided.copy_(rays)
    assert not strided.is_contiguous()
    assert torch.equal(kernels.depth_normal_forward(normal, depths, strided), ref)
    assert ref.shape == (2, 6, 5) and torch.isfinite(ref).all()


def test_projection_backward_reads_strided_and_missing_gradients():
    """The projection's backward takes its five incoming gradients as autograd hands them
    over: strided columns of one record, an expanded view, or None (zero), each giving what
    its contiguous copy gives."""
    g = torch.Generator().manual_seed(4)
    n = 300
    means = torch.randn(n, 3, generator=g) * 0.3 + torch.tensor([0.0, 0.0, 3.0])
    quats = torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1)
    scales = 0.02 + 0.05 * torch.rand(n, 3, generator=g)
    opac = 0.2 + 0.7 * torch.rand(n, generator=g)
    vm, K = torch.eye(4), torch.tensor([[80.0, 0.0, 32.0], [0.0, 80.0, 24.0], [0.0, 0.0, 1.0]])
    Kinv = torch.linalg.inv(K)
    cam = (64, 48, 0.01, 100.0, 0.0)
    radii = kernels.preprocess(means, quats, scales, opac, vm, K, Kinv, *cam)[7]
    assert (radii > 0).sum() > n // 2
    record = torch.randn(n, 16, generator=g)  # as the composite's (N, 13 + C) gradient record
    parts = [record[:, 0:2], record[:, 2:5], record[:, 5], record[:, 6:9], record[:, 9:12]]
    assert not parts[0].is_contiguous()
    args = (means, quats, scales, opac, radii, vm, K, Kinv, *cam)
    strided = kernels.preprocess_backward(*args, *parts)
    contiguous = kernels.preprocess_backward(*args, *[p.contiguous() for p in parts])
    for a, b in zip(strided, contiguous):
        assert torch.equal(a, b)
    assert float(strided[0].abs().max()) > 0
    # None reads as zeros; a broadcast (stride 0) view as its copy
    expanded = torch.tensor([0.3, -0.2, 0.5]).expand(n, 3)
    with_none = kernels.preprocess_backward(*args, parts[0], None, parts[2], expanded, None)
    zeros = kernels.preprocess_backward(
        *args, parts[0], torch.zeros(n, 3), parts[2], expanded.contiguous(), torch.zeros(n, 3)
    )
    for a, b in zip(with_none, zeros):
        assert torch.equal(a, b)
    with pytest.raises(ValueError, match=r"preprocess_backward: g_plane must have shape"):
        kernels.preprocess_backward(*args, None, None, None, torch.zeros(n, 2), None)


def test_projection_with_a_tile_mask_skips_only_gaussians_that_miss_its_tiles():
    """With a tile mask the projection leaves out (radius 0) exactly the Gaussians whose tile
    rectangle holds no kept tile; every Gaussian the full projection puts on a kept tile comes
    out exactly as without the mask."""
    g = torch.Generator().manual_seed(11)
    n = 3997  # not a whole number of 16-Gaussian blocks
    means = torch.randn(n, 3, generator=g) * torch.tensor([1.5, 1.2, 0.8])
    means[:, 2] += 4.0
    quats = torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1)
    # needles and discs as well as round blobs: the bound must hold for every shape
    scales = torch.exp(torch.randn(n, 3, generator=g) * 0.9 - 3.5)
    opac = 0.1 + 0.8 * torch.rand(n, generator=g)
    angle = 0.4
    vm = torch.eye(4)
    vm[:3, :3] = torch.tensor(
        [
            [math.cos(angle), 0.0, math.sin(angle)],
            [0.0, 1.0, 0.0],
            [-math.sin(angle), 0.0, math.cos(angle)],
        ]
    )
    vm[:3, 3] = torch.tensor([0.3, -0.1, 0.5])
    K = torch.tensor([[140.0, 2.0, 61.0], [0.0, 150.0, 43.0], [0.0, 0.0, 1.0]])
    Kinv = torch.linalg.inv(K)
    W, H = 130, 90
    for kernel in (0.0, 0.3):
        cam = (W, H, 0.01, 100.0, kernel)
        full = kernels.preprocess(means, quats, scales, opac, vm, K, Kinv, *cam)
        for seed in range(3):
            mask = torch.rand(6, 9, generator=torch.Generator().manual_seed(seed)) < 0.25
            part = kernels.preprocess(means, quats, scales, opac, vm, K, Kinv, *cam, mask)
            r = full[8].long()
            kept = torch.zeros(n, dtype=torch.bool)
            for i in torch.nonzero(full[7] > 0)[:, 0].tolist():
                x0, y0, x1, y1 = r[i].tolist()
                kept[i] = bool(mask[y0:y1, x0:x1].any())
            skipped = part[7] == 0
            assert not (kept & skipped).any(), "a Gaussian on a kept tile was left out"
            assert torch.equal(skipped, ~kept)  # and every other one is
            assert int((skipped & (full[7] > 0)).sum()) > n // 10
            for a, b in zip(full, part):
                assert torch.equal(a[kept], b[kept])
            assert torch.equal(part[0][skipped], full[0][skipped])  # centre and depth
            assert torch.equal(part[6][skipped], full[6][skipped])
