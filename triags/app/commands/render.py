"""``triags render``: render views to PNG.

Two sources: a trained run (``triags render RUN_DIR [-o OUT]``: its test views, or its training
views when the scene has no test split, rendered and scored by
:func:`triags.app.pipeline.render_run`), or ``--builtin OUT.png``, a small built-in Gaussian scene
(a wavy surface with a bump) written as colour | depth | normal side by side.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from triags.errors import ConfigError
from triags.outputs import atomic_write
from triags.render.scenes import builtin_camera, builtin_scene


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", nargs="?", help="a trained run folder (from `triags train`)")
    p.add_argument("-o", "--out", help="where renders/ goes for a run (default: the run folder)")
    p.add_argument(
        "--device",
        default=None,
        choices=["cpu", "cuda"],
        help="device for a run (default: the one it was trained on, if present)",
    )
    p.add_argument("--builtin", metavar="OUT.png", help="render the built-in test scene here")
    p.add_argument("--width", type=int, default=400)
    p.add_argument("--height", type=int, default=300)
    p.add_argument("--backend", default="auto", choices=["auto", "cpu", "reference", "cuda"])
    p.add_argument("--gaussians", type=int, default=20000, help="size of the built-in scene")


def panel(res) -> np.ndarray:
    """(H, 3W, 3) uint8: colour | depth (near bright) | normal ((n + 1) / 2)."""
    color = res.color[..., :3].clamp(0, 1)
    d = res.depth[..., 0]
    valid = res.alpha[..., 0] > 0.5
    if valid.any():
        lo, hi = d[valid].min(), d[valid].max()
        dn = torch.where(valid, 1 - (d - lo) / (hi - lo + 1e-9), torch.zeros_like(d))
    else:
        dn = torch.zeros_like(d)
    depth = dn[..., None].expand(-1, -1, 3)
    normal = (res.normal * torch.tensor([1.0, -1.0, -1.0]) + 1) / 2 * res.alpha
    img = torch.cat([color, depth, normal.clamp(0, 1)], dim=1)
    return (img.detach().cpu().numpy() * 255 + 0.5).astype(np.uint8)


def run(args) -> int:
    if args.run is not None:
        if args.builtin:
            raise ConfigError("give either a run folder or --builtin OUT.png, not both")
        from triags.app.pipeline import render_run

        render_run(args.run, args.out, device=args.device)
        return 0
    if not args.builtin:
        raise ConfigError("give a run folder (triags render RUN_DIR) or --builtin OUT.png")
    if args.width <= 0 or args.height <= 0 or args.gaussians <= 0:
        raise ConfigError("--width, --height and --gaussians must be positive")
    import imageio.v3 as iio

    from triags.render import rasterize

    means, quats, scales, opac, colors = builtin_scene(args.gaussians)
    vm, K = builtin_camera(args.width, args.height)
    with torch.no_grad():
        res = rasterize(
            means,
            quats,
            scales,
            opac,
            colors,
            vm,
            K,
            args.width,
            args.height,
            background=torch.ones(3),
            backend=args.backend,
        )
    out = Path(args.builtin)
    if out.parent and not out.parent.exists():
        raise ConfigError(f"output folder {out.parent} does not exist")
    atomic_write(out, lambda p: iio.imwrite(p, panel(res)), "render")
    print(
        f"wrote {out} ({res.backend} backend, {(res.radii > 0).sum().item()} of "
        f"{args.gaussians} Gaussians visible; colour | depth | normal)"
    )
    return 0
