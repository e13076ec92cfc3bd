"""The CUDA kernels' own source, run on the CPU through a host-compiler emulation of CUDA
(``native/csrc/cuda/emu``), against the C++ CPU backend: forward within 1e-5, every gradient within
1e-4 relative. Catches indexing, barrier and recursion mistakes in ``pack.cu``, ``forward.cu``
and ``backward.cu`` without a GPU, and exercises the CUDA backend's autograd Function
(``render/cuda.py``) and wrappers (``native/cuda.py``). Binning runs binning.cu's own count/emit/ranges kernels (tiles.cuh) with
torch's scan and stable sort standing in for CUB's, and is checked against the CPU's tile lists.
Tiny scenes: one OS thread per emulated CUDA thread.
"""

import pytest
import torch

from tests.helpers.cameras import ring_pose
from tests.helpers.gaussians import random_gaussians
from triags.errors import BackendError
from triags.native.cpu import forward_buffers
from triags.render import available_backends, cuda, rasterize
from triags.render.projection import TILE, preprocess

# building the emulator takes ~10 s, each case 2-6 s (one OS thread per CUDA thread)
pytestmark = pytest.mark.slow

OUTS = ("color", "alpha", "depth", "median_depth", "normal")


@pytest.fixture(scope="module")
def emu():
    if "cpu" not in available_backends():
        pytest.skip("the C++ CPU extension does not build here")
    from triags.native import cuda_build

    try:
        return _EmuExt(cuda_build.load_emulator())
    except BackendError as exc:
        pytest.skip(str(exc))


def _bin(depths, radii, rect, width, height):
    """(ntiles, 2) [start, end) ranges and the list, each tile's Gaussians by (depth, index)."""
    gx, gy = (width + TILE - 1) // TILE, (height + TILE - 1) // TILE
    vis = torch.nonzero(radii > 0)[:, 0]
    order = vis[torch.sort(depths[vis], stable=True).indices]
    r = rect[order].long()
    w, h = r[:, 2] - r[:, 0], r[:, 3] - r[:, 1]
    cnt = w * h
    rep = torch.repeat_interleave(torch.arange(len(order)), cnt)
    start = torch.cumsum(cnt, 0) - cnt
    local = torch.arange(int(cnt.sum())) - start[rep]
    tile = (r[rep, 1] + local // w[rep]) * gx + r[rep, 0] + local % w[rep]
    idx = torch.sort(tile, stable=True).indices
    lst = order[rep][idx].to(torch.int32).contiguous()
    per = torch.bincount(tile, minlength=gx * gy)
    end = torch.cumsum(per, 0)
    ranges = torch.stack([end - per, end], -1).to(torch.int32).contiguous()
    return ranges, lst


class _EmuExt:
    """The CUDA bindings' tensor protocol (bindings.cpp) on the emulated kernels."""

    def __init__(self, m):
        self.m = m

    @staticmethod
    def _aligned(splats):
        return (splats.data_ptr() + 63) // 64 * 64

    def _pad(self, t, cp):
        if t.shape[-1] == cp:
            return t.contiguous()
        out = t.new_zeros(*t.shape[:-1], cp)
        out[..., : t.shape[-1]] = t
        return out

    def forward(
        self,
        means2d,
        conic,
        opac,
        plane,
        bounds,
        normal,
        colors,
        bg,
        depths,
        radii,
        rect,
        width,
        height,
        nthreads,
    ):
        m = self.m
        n, C = colors.shape
        cp = m.padded_channels(C)
        colors_p, bg_p = self._pad(colors, cp), self._pad(bg, cp)
        splats = torch.empty(n * m.SPLAT_BYTES + 64, dtype=torch.uint8)
        sp = self._aligned(splats)
        m.pack(
            n,
            means2d.data_ptr(),
            conic.data_ptr(),
            opac.data_ptr(),
            plane.data_ptr(),
            bounds.data_ptr(),
            normal.data_ptr(),
            sp,
        )
        ranges, lst = self._bin_emulated(n, sp, depths, radii, rect, width, height)
        color, alpha, depth, median, nimg, t_final, nnorm, last, medpos = forward_buffers(
            width, height, cp
        )
        m.forward(
            sp,
            colors_p.data_ptr(),
            cp,
            bg_p.data_ptr(),
            ranges.data_ptr(),
            lst.data_ptr(),
            width,
            height,
            color.data_ptr(),
            alpha.data_ptr(),
            depth.data_ptr(),
            median.data_ptr(),
            nimg.data_ptr(),
            t_final.data_ptr(),
            nnorm.data_ptr(),
            last.data_ptr(),
            medpos.data_ptr(),
        )
        color = color[..., :C].contiguous()
        return [
            color,
            alpha,
            depth,
            median,
            nimg,
            t_final,
            nnorm,
            last,
            medpos,
            splats,
            ranges,
            lst,
        ]

    def _bin_emulated(self, n, sp, depths, radii, rect, width, height):
        """binning.cu's kernels (emulated) around torch's scan and stable sort in CUB's place."""
        m = self.m
        gx, gy = (width + TILE - 1) // TILE, (height + TILE - 1) // TILE
        counts = torch.empty(n, dtype=torch.int64)
        m.count(n, sp, radii.data_ptr(), rect.data_ptr(), counts.data_ptr())
        offsets = torch.cumsum(counts, 0)
        npairs = int(offsets[-1]) if n else 0
        keys = torch.empty(npairs, dtype=torch.int64)
        vals = torch.empty(npairs, dtype=torch.int32)
        m.emit(
            n,
            sp,
            depths.data_ptr(),
            radii.data_ptr(),
            rect.data_ptr(),
            gx,
            offsets.data_ptr(),
            keys.data_ptr(),
            vals.data_ptr(),
        )
        skeys, idx = torch.sort(keys, stable=True)  # tile < 2^31: the keys are positive int64
        lst = vals[idx].contiguous()
        ranges = torch.zeros(gx * gy, 2, dtype=torch.int32)
        m.ranges(npairs, skeys.data_ptr(), ranges.data_ptr())
        self.bins = (ranges, lst, _bin(depths, radii, rect, width, height))
        return ranges, lst

    def backward(
        self,
        splats,
        colors,
        bg,
        ranges,
        lst,
        width,
        height,
        nthreads,
        alpha,
        depth,
        nimg,
        t_final,
        nnorm,
        last,
        medpos,
        g_color,
        g_alpha,
        g_depth,
        g_median,
        g_normal,
    ):
        m = self.m
        n, C = colors.shape
        cp = m.padded_channels(C)
        colors_p, bg_p, gc = (self._pad(t, cp) for t in (colors, bg, g_color))
        grads = torch.zeros(n, m.GRAD_FIXED + cp)
        m.backward(
            self._aligned(splats),
            colors_p.data_ptr(),
            cp,
            bg_p.data_ptr(),
            ranges.data_ptr(),
            lst.data_ptr(),
            width,
            height,
            alpha.data_ptr(),
            depth.data_ptr(),
            nimg.data_ptr(),
            t_final.data_ptr(),
            nnorm.data_ptr(),
            last.data_ptr(),
            medpos.data_ptr(),
            gc.data_ptr(),
            g_alpha.data_ptr(),
            g_depth.data_ptr(),
            g_median.data_ptr(),
            g_normal.data_ptr(),
            grads.data_ptr(),
        )
        return grads[:, : m.GRAD_FIXED + C].contiguous()


def _render(emu, inputs, vm, K, W, H, sh_degree):
    """(outputs, grads) of a fixed random weighting of every output; emu=None: the CPU backend."""
    leaves = {
        k: v.detach().clone().requires_grad_(True) for k, v in inputs.items() if v is not None
    }
    leaves["viewmat"] = vm.clone().requires_grad_(True)  # pose gradients pass through too
    vm = leaves["viewmat"]
    bg = leaves.get("background")
    if emu is None:
        r = rasterize(
            leaves["means"],
            leaves["quats"],
            leaves["scales"],
            leaves["opacities"],
            leaves["colors"],
            vm,
            K,
            W,
            H,
            sh_degree=sh_degree,
            background=bg,
            filter_3d=leaves.get("filter_3d"),
            backend="cpu",
        )
        imgs, tap = [getattr(r, k) for k in OUTS], r.grad_tap
    else:
        n = leaves["means"].shape[0]
        tap = torch.zeros(n, 3, requires_grad=True)
        p = preprocess(
            leaves["means"],
            leaves["quats"],
            leaves["scales"],
            leaves["opacities"],
            leaves["colors"],
            vm,
            K,
            W,
            H,
            sh_degree=sh_degree,
            filter_3d=leaves.get("filter_3d"),
        )
        if bg is None:
            bg = torch.zeros(p.colors.shape[1])
        imgs = list(cuda.composite(p, W, H, bg, tap, ext=emu))
    g = torch.Generator().manual_seed(123)
    loss = sum((img * torch.randn(img.shape, generator=g)).sum() for img in imgs)
    loss.backward()
    grads = {k: v.grad.clone() for k, v in leaves.items()}
    grads["grad_tap"] = tap.grad.clone()
    return [img.detach() for img in imgs], grads


@pytest.mark.parametrize(
    "seed,n,size,pose,C,sh,extra",
    [
        (0, 150, (40, 24), 0, 3, None, False),
        (1, 150, (24, 40), 1, 5, None, True),  # padded channels, background, 3D filter
        (2, 600, (32, 32), 2, 3, 1, True),  # SH colours, > 256 records per tile
    ],
)
def test_emulated_cuda_kernels_match_cpu(emu, seed, n, size, pose, C, sh, extra):
    W, H = size
    means, quats, scales, opac, colors = random_gaussians(n=n, seed=seed, C=C, sh_degree=sh)
    vm, K = ring_pose(pose=pose, width=W, height=H, cx_off=2.0 * pose, cy_off=-1.5)
    g = torch.Generator().manual_seed(seed)
    nc = C if sh is None else 3
    inputs = dict(
        means=means,
        quats=quats,
        scales=scales,
        opacities=opac,
        colors=colors,
        background=torch.rand(nc, generator=g) if extra else None,
        filter_3d=0.01 + 0.02 * torch.rand(n, generator=g) if extra else None,
    )
    out_e, g_e = _render(emu, inputs, vm, K, W, H, sh)
    out_c, g_c = _render(None, inputs, vm, K, W, H, sh)
    # The CUDA binning's tile lists are the full-rectangle lists (the CPU's) minus the pairs
    # its alpha-extent cut drops, in the same (depth, index) order.
    (ranges, lst), (fr, fl) = emu.bins[:2], emu.bins[2]
    assert 0 < len(lst) <= len(fl)
    for t in range(ranges.shape[0]):
        sub = lst[ranges[t, 0] : ranges[t, 1]].tolist()
        full = iter(fl[fr[t, 0] : fr[t, 1]].tolist())
        assert all(g in full for g in sub), f"tile {t}: not an ordered subsequence"
    assert out_c[1].max() > 0.5
    for name, a, b in zip(OUTS, out_e, out_c):
        err = (a - b).abs().max().item()
        assert err < 1e-5, f"forward {name} differs by {err:.3g}"
    assert set(g_e) == set(g_c)
    for k in g_c:
        assert g_c[k].abs().max() > 0, k
        rel = ((g_e[k] - g_c[k]).abs().max() / g_c[k].abs().max()).item()
        assert rel < 1e-4, f"d/d{k}: relative error {rel:.3g}"
