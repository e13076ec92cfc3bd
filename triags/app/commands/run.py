"""``triags run INPUT -o OUT``: photos, a video or a scene folder in; a mesh and a report out.

Examples::

    triags run my_photos/ -o out            # photos -> poses -> Gaussians -> mesh
    triags run walkaround.mp4 -o out        # the sharpest 150 frames of a video
    triags run my_photos/ -o out --masks my_masks/ --method triags
    triags run data/scan24 -o out           # an existing scene folder: train + mesh

A capture is posed into OUT/scene (``triags process``; a second run resumes it) and trained
into OUT/run; a scene folder is trained into OUT directly, as ``triags train`` does.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from triags.app.commands.process import add_sfm_arguments, report, sfm_options
from triags.app.commands.train import add_train_arguments, summary, train_scene


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.description = __doc__.split("\n", 1)[1].strip()
    p.add_argument("input", help="a folder of photos, a video file, or a scene folder")
    p.add_argument("-o", "--out", required=True, help="output folder (created)")
    add_train_arguments(p, crop_default="auto")
    add_sfm_arguments(p, invert=False)


def run(args) -> int:
    from triags.capture import is_capture, process

    inp, out = Path(args.input).expanduser(), Path(args.out).expanduser()
    if not inp.exists():
        from triags.errors import CaptureError

        raise CaptureError(f"{inp}: not found (give a folder of photos, a video or a scene)")
    if is_capture(inp):
        invert = bool(args.invert_masks)
        args.invert_masks = None  # applied to the masks process writes, not again in training
        res = process(
            inp,
            out / "scene",
            sfm=sfm_options(args),
            max_size=args.max_size,
            frames=args.frames,
            masks=args.masks,
            invert_masks=invert,
            progress=not args.quiet,
            verbose=args.colmap_log,
        )
        report(res, out=sys.stderr)
        scene, run_dir = res.scene, out / "run"
    else:
        if inp.is_dir() and not any(
            (inp / f).exists()
            for f in ("sparse", "transforms.json", "transforms_train.json", "cameras.npz")
        ):
            from triags.errors import CaptureError

            raise CaptureError(
                f"{inp}: no photos (.jpg .png .tif .bmp .webp) and not a scene folder (COLMAP "
                "sparse/, transforms.json, cameras.npz); give a folder of photos, a video or a "
                "scene"
            )
        if args.masks is not None:
            from triags.errors import ConfigError

            raise ConfigError(
                "--masks is for photo folders; a scene folder brings its own masks/ folder"
            )
        if args.crop == "auto" and not _has_points(inp):
            args.crop = None
        scene, run_dir = inp, out
    m = train_scene(args, scene, run_dir)
    print(summary(m, run_dir))
    mesh = run_dir / "mesh.ply"
    if mesh.is_file():
        print(f"  mesh: {mesh}")
    return 0


def _has_points(scene: Path) -> bool:
    # --crop auto needs SfM points; synthetic / Blender scenes have random ones only
    return (scene / "sparse").is_dir()
