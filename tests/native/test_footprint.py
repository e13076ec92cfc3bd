"""The neighbour footprint kernel (``native.cpu.footprint_tiles``) against its PyTorch
definition (``neighbor_footprint`` + ``sample_tiles``): the same tiles, or more at a tile edge,
never fewer."""

import math

import torch

from tests.helpers.cameras import ring_pose
from triags.losses.multiview import neighbor_footprint
from triags.native import cpu as kernels
from triags.render import pixel_tiles, sample_pixels, sample_tiles


def _depth(W, H, seed):
    g = torch.Generator().manual_seed(seed)
    d = 2.5 + 0.3 * torch.rand(1, 1, H // 8, W // 8, generator=g)
    d = torch.nn.functional.interpolate(d, size=(H, W), mode="bilinear", align_corners=False)[0, 0]
    d[torch.rand(H, W, generator=g) < 0.1] = 0.0  # holes: no depth, no footprint
    return d.contiguous()


class _Cam:
    def __init__(self, vm, K, W, H):
        self.viewmat, self.K, self.width, self.height = vm, K, W, H


def test_footprint_kernel_matches_the_pytorch_definition():
    W, H = 150, 110
    checked = 0
    for seed, (a, b) in enumerate([(0, 1), (2, 4), (5, 3)]):
        vm, K = ring_pose(a, W, H, cx_off=3.0, cy_off=-2.0)
        vn, Kn = ring_pose(b, W + 10, H - 6)
        ref, nb = _Cam(vm, K, W, H), _Cam(vn, Kn, W + 10, H - 6)
        D = _depth(W, H, seed)
        g = torch.Generator().manual_seed(10 + seed)
        pix = torch.stack(
            [torch.randint(0, W, (3000,), generator=g), torch.randint(0, H, (3000,), generator=g)],
            -1,
        )
        want = sample_tiles(neighbor_footprint(ref, D, nb, pix), nb.width, nb.height)
        got, got_px = kernels.footprint_tiles(
            pix, D, K, vm, Kn, vn, nb.width, nb.height, with_pixels=True
        )
        want_px = sample_pixels(neighbor_footprint(ref, D, nb, pix), nb.width, nb.height)
        assert not (want_px & ~got_px).any()  # never a tap fewer
        assert int((got_px & ~want_px).sum()) <= 0.01 * int(want_px.sum())
        assert torch.equal(got, pixel_tiles(got_px))
        assert got.shape == (math.ceil((H - 6) / 16), math.ceil((W + 10) / 16))
        assert 0 < int(want.sum()) < want.numel()  # some tiles reached, not all
        assert not (want & ~got).any()  # never a tile fewer
        assert int((got & ~want).sum()) <= 1  # at most an edge tile more
        checked += int(want.sum())
    assert checked > 20


def test_pixels_without_depth_or_behind_the_neighbour_mark_nothing():
    W, H = 64, 48
    vm, K = ring_pose(0, W, H)
    D = torch.zeros(H, W)
    pix = torch.tensor([[10, 10], [30, 20]])
    assert not kernels.footprint_tiles(pix, D, K, vm, K, vm, W, H).any()
    D[10, 10] = 2.0
    flip = torch.diag(torch.tensor([-1.0, 1.0, -1.0, 1.0])) @ vm  # the camera turned around
    assert not kernels.footprint_tiles(pix, D, K, vm, K, flip, W, H).any()
    assert int(kernels.footprint_tiles(pix, D, K, vm, K, vm, W, H).sum()) == 1
