"""Rasterizer benchmark: forward and forward+backward wall time of the C++ CPU backend.

Seeded scenes that resemble trained ones: N Gaussians on a surface in front of the camera (a
wavy height field with a bump), flat along the surface, sized like a kNN initialisation
(in-plane scale ~ the point spacing), opacities 0.3..1. Sizes 20k/100k/300k at 200x150,
400x300, 800x600, on 1 and 2 threads, plus the PyTorch reference at the smallest size.
Prints a Markdown table (and --out writes it) with the mean number of Gaussians evaluated and
composited per pixel, pairs per second and the measured peak of this machine.

    python bench/rasterizer.py [--quick] [--out bench/results/rasterizer.md]
"""

from __future__ import annotations

import argparse
import datetime
import platform
import statistics
import time

import torch

from triags.render import rasterize
from triags.render.scenes import builtin_camera, builtin_scene


def surface_scene(n: int, seed: int = 0):
    """The built-in scene of ``triags render --builtin`` (triags/render/scenes.py)."""
    return builtin_scene(n, seed)


def camera(width: int, height: int):
    return builtin_camera(width, height)


def timeit(fn, reps: int) -> float:
    fn()  # warm-up (first call also builds/loads the extension outside the timing)
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def run_case(n, W, H, backend="cpu", reps=5):
    means, quats, scales, opac, colors = surface_scene(n)
    vm, K = camera(W, H)
    params = [t.clone().requires_grad_() for t in (means, quats, scales, opac, colors)]

    def fwd():
        with torch.no_grad():
            return rasterize(*params, vm, K, W, H, backend=backend)

    def fwdbwd():
        r = rasterize(*params, vm, K, W, H, backend=backend)
        (
            r.color.sum() + r.depth.sum() + r.normal.sum() + r.alpha.sum() + r.median_depth.sum()
        ).backward()
        return r

    tf = timeit(fwd, reps)
    tb = timeit(fwdbwd, reps)
    return tf, tb


def cpu_time_1thread(n, W, H, reps=5):
    """Min over runs of the main thread's CPU time for forward+backward with 1 thread.

    With one thread all work runs on the calling thread, so this is what a quiet core would
    take, and it is far less disturbed by other processes than wall time on a shared machine.
    """
    torch.set_num_threads(1)
    means, quats, scales, opac, colors = surface_scene(n)
    vm, K = camera(W, H)
    params = [t.clone().requires_grad_() for t in (means, quats, scales, opac, colors)]
    best_f = best_b = float("inf")
    for _ in range(reps + 1):
        t0 = time.thread_time()
        r = rasterize(*params, vm, K, W, H, backend="cpu")
        t1 = time.thread_time()
        (
            r.color.sum() + r.depth.sum() + r.normal.sum() + r.alpha.sum() + r.median_depth.sum()
        ).backward()
        t2 = time.thread_time()
        best_f, best_b = min(best_f, t1 - t0), min(best_b, t2 - t0)
    return best_f, best_b


def pair_stats(n, W, H):
    """Per pixel: Gaussian-pixel lanes evaluated (16 a row, 8 a half row) and Gaussians
    composited (C++ counters); their ratio is the lane utilisation."""
    from triags.native import cpu as cpu_mod

    means, quats, scales, opac, colors = surface_scene(n)
    vm, K = camera(W, H)
    cpu_mod.STATS = {}
    try:
        with torch.no_grad():
            rasterize(means, quats, scales, opac, colors, vm, K, W, H, backend="cpu")
        st = cpu_mod.STATS
    finally:
        cpu_mod.STATS = None
    return st["evaluated"] / st["pixels"], st["composited"] / st["pixels"]


def peak_gflops(threads: int) -> float:
    """float32 matmul rate (MKL/oneDNN sgemm): a practical peak of this machine."""
    torch.set_num_threads(threads)
    a = torch.randn(2048, 2048)
    b = torch.randn(2048, 2048)
    t = timeit(lambda: a @ b, 5)
    return 2 * 2048**3 / t / 1e9


# Floating-point operations per evaluated Gaussian-pixel pair (one SIMD lane of the inner
# loops in csrc/cpu/forward.cpp and backward.cpp; an FMA counts 2, a compare/select 1):
# forward: falloff 6, exp 25, alpha 2, tests 4, transmittance 3, plane depth + rcp 7,
# accumulation (alpha, depth, normal, 3 colours) 15, median/last/T selects 5 -> 67.
# backward: falloff+exp+alpha+tests 37, T recovery 5, plane depth 7, f (depth, normal, colour,
# alpha) 16, colour/normal/plane gradients 21, rest update 4, opacity and falloff gradients 12,
# mean/conic gradients 14, absolute gradient 5 -> 121.
FLOP_FWD, FLOP_BWD = 67, 121


def taylor_vs_exact(n=20_000, W=200, H=150):
    """Exact ray-plane depth (ours) against RaDe-GS's first-order ray distance.

    Over every Gaussian-pixel pair with alpha >= 1/255 of the benchmark scene: the relative
    difference |z_taylor - z_exact| / z_exact, alpha-weighted quantiles.
    """
    from triags.render.projection import preprocess, quat_to_rotmat

    means, quats, scales, opac, colors = surface_scene(n)
    vm, K = camera(W, H)
    with torch.no_grad():
        p = preprocess(
            means.double(),
            quats.double(),
            scales.double(),
            opac.double(),
            colors.double(),
            vm.double(),
            K.double(),
            W,
            H,
        )
        vis = torch.nonzero(p.radii > 0)[:, 0]
        Rw, tw = vm.double()[:3, :3], vm.double()[:3, 3]
        t = means.double()[vis] @ Rw.T + tw
        Rq = quat_to_rotmat(quats.double()[vis])
        M = Rw @ Rq
        inv = (M / scales.double()[vis, None, :] ** 2) @ M.transpose(1, 2)
        u, v = t[:, 0] / t[:, 2], t[:, 1] / t[:, 2]
        rc = torch.stack([u, v, torch.ones_like(u)], -1)
        m = (inv @ rc[:, :, None])[..., 0]
        m = m / m.norm(dim=-1, keepdim=True)
        vbn = (m * rc).sum(-1)
        p0 = ((v * v + 1) * m[:, 0] - u * v * m[:, 1] - u * m[:, 2]) / vbn
        p1 = (-u * v * m[:, 0] + (u * u + 1) * m[:, 1] - v * m[:, 2]) / vbn
        ell, nl = t.norm(dim=-1), (rc * rc).sum(-1)
        fx, fy, cx, cy = K[0, 0].item(), K[1, 1].item(), K[0, 2].item(), K[1, 2].item()
        gx, gy = p0 * ell / nl / fx, p1 * ell / nl / fy
        rel_all, w_all = [], []
        uu, vv = torch.meshgrid(
            torch.arange(W, dtype=torch.float64) + 0.5,
            torch.arange(H, dtype=torch.float64) + 0.5,
            indexing="xy",
        )
        for chunk in torch.split(torch.arange(len(vis)), 2000):
            g = vis[chunk]
            dx = uu.reshape(-1, 1) - p.means2d[g, 0]
            dy = vv.reshape(-1, 1) - p.means2d[g, 1]
            A, B, C = p.conic[g].unbind(-1)
            power = -0.5 * (A * dx * dx + C * dy * dy) - B * dx * dy
            alpha = (p.opacity[g] * torch.exp(power)).clamp_max(0.99)
            ok = (power <= 0) & (alpha >= 1 / 255)
            z_ex = 1 / (
                uu.reshape(-1, 1) * p.plane[g, 0]
                + vv.reshape(-1, 1) * p.plane[g, 1]
                + p.plane[g, 2]
            )
            t_ray = ell[chunk] - gx[chunk] * dx - gy[chunk] * dy  # t + g . (mu_pix - pix)
            ln = torch.sqrt(
                ((uu.reshape(-1, 1) - cx) / fx) ** 2 + ((vv.reshape(-1, 1) - cy) / fy) ** 2 + 1
            )
            z_tay = t_ray / ln
            rel_all.append(((z_tay - z_ex).abs() / z_ex)[ok])
            w_all.append(alpha[ok])
        rel, w = torch.cat(rel_all), torch.cat(w_all)
        order = torch.argsort(rel)
        cw = torch.cumsum(w[order], 0) / w.sum()
        q = {
            k: rel[order][torch.searchsorted(cw, torch.tensor(k, dtype=cw.dtype))].item()
            for k in (0.5, 0.9, 0.99)
        }
    return q, rel.max().item(), len(rel)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="only 20k Gaussians at 200x150")
    ap.add_argument("--out", help="write the Markdown results here")
    ap.add_argument("--reps", type=int, default=5)
    args = ap.parse_args()
    from triags import native as _ext

    _ext.load()  # build (if needed) outside every timing
    sizes = [(200, 150), (400, 300), (800, 600)]
    counts = [20_000, 100_000, 300_000]
    if args.quick:
        sizes, counts = sizes[:1], counts[:1]
    lines = []
    out = lines.append
    cpu_name = "?"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu_name = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    out(
        f"Run {now} on {platform.node()}: {cpu_name}, {torch.get_num_threads()} threads "
        f"available, torch {torch.__version__}. Times are medians of {args.reps} runs after a "
        "warm-up; forward+backward includes the loss backward of all five images."
    )
    out("")
    peaks = {t: peak_gflops(t) for t in (1, 2)}
    out(
        f"Measured float32 peak (2048^3 sgemm): {peaks[1]:.0f} GFLOP/s on 1 thread, "
        f"{peaks[2]:.0f} GFLOP/s on 2 threads."
    )
    out("")
    out(
        "| Gaussians | image | threads | fwd ms | fwd+bwd ms | evaluated/px | composited/px "
        "| lane use | fwd Mpairs/s | fwd+bwd Mpairs/s | % of peak (fwd, fwd+bwd) |"
    )
    out("|---|---|---|---|---|---|---|---|---|---|---|")
    cpu_rows = []
    for W, H in sizes:
        for n in counts:
            ev, comp = pair_stats(n, W, H)
            pairs = ev * W * H
            for t in (1, 2):
                torch.set_num_threads(t)
                tf, tb = run_case(n, W, H, reps=args.reps)
                rf, rb = pairs / tf / 1e6, pairs / tb / 1e6
                pf = 100 * rf * 1e6 * FLOP_FWD / (peaks[t] * 1e9)
                pb = 100 * rb * 1e6 * (FLOP_FWD + FLOP_BWD) / (peaks[t] * 1e9)
                out(
                    f"| {n // 1000}k | {W}x{H} | {t} | {1e3 * tf:.1f} | {1e3 * tb:.1f} | "
                    f"{ev:.1f} | {comp:.1f} | {100 * comp / ev:.0f}% | {rf:.0f} | {rb:.0f} | "
                    f"{pf:.1f}, {pb:.1f} |"
                )
                print(lines[-1], flush=True)
            cf, cb = cpu_time_1thread(n, W, H, reps=args.reps)
            cpu_rows.append(
                f"| {n // 1000}k | {W}x{H} | {1e3 * cf:.1f} | {1e3 * cb:.1f} | "
                f"{pairs / cb / 1e6:.0f} | "
                f"{100 * pairs / cb * (FLOP_FWD + FLOP_BWD) / (peaks[1] * 1e9):.1f} |"
            )
            print(cpu_rows[-1], flush=True)
    out("")
    out(
        "Single-thread CPU time (min over runs, main-thread CPU clock: insensitive to other "
        "processes):"
    )
    out("")
    out("| Gaussians | image | fwd CPU ms | fwd+bwd CPU ms | fwd+bwd Mpairs/s | % of 1-core peak |")
    out("|---|---|---|---|---|---|")
    lines.extend(cpu_rows)
    torch.set_num_threads(2)
    W, H = sizes[0]
    n = counts[0]
    tf_ref, tb_ref = run_case(n, W, H, backend="reference", reps=1)
    tf_cpu, tb_cpu = run_case(n, W, H, reps=args.reps)
    out("")
    out(
        f"PyTorch reference, {n // 1000}k Gaussians at {W}x{H}, 2 threads: forward "
        f"{tf_ref:.2f} s, forward+backward {tb_ref:.2f} s; the C++ backend is "
        f"{tf_ref / tf_cpu:.0f}x (forward) and {tb_ref / tb_cpu:.0f}x (forward+backward) faster."
    )
    q, mx, npairs = taylor_vs_exact(n, W, H)
    out("")
    out(
        f"Exact ray-plane depth vs RaDe-GS's first-order ray distance, {n // 1000}k Gaussians at "
        f"{W}x{H}, over the {npairs} pairs with alpha >= 1/255: relative difference "
        f"(alpha-weighted) median {q[0.5]:.1e}, 90% {q[0.9]:.1e}, 99% {q[0.99]:.1e}, "
        f"max {mx:.1e}."
    )
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)


if __name__ == "__main__":
    main()
