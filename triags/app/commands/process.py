"""``triags process INPUT -o SCENE``: photos or a video -> a posed COLMAP scene (pycolmap)."""

from __future__ import annotations

import argparse
import sys


def add_sfm_arguments(p: argparse.ArgumentParser, invert: bool = True) -> None:
    """The capture flags, shared by ``process`` and ``run`` (whose training flags bring
    ``--invert-masks``)."""
    from triags.capture.sfm import CAMERA_MODELS, MAPPERS, MATCHERS

    g = p.add_argument_group("capture (photos or video -> poses)")
    g.add_argument(
        "--max-size",
        type=int,
        default=1600,
        help="longest image side for SfM and training, in px (default 1600; 0 = as taken)",
    )
    g.add_argument(
        "--frames", type=int, default=150, help="video: frames to keep (sharpest per time bin)"
    )
    g.add_argument(
        "--matcher",
        choices=MATCHERS,
        default="auto",
        help="auto: exhaustive for photos (up to 300), sequential for video",
    )
    g.add_argument(
        "--overlap", type=int, default=10, help="sequential matching: neighbours per image"
    )
    g.add_argument(
        "--mapper",
        choices=MAPPERS,
        default="incremental",
        help="incremental (default) or global; the other is tried when under 80%% register",
    )
    g.add_argument(
        "--camera",
        choices=("shared", "per-image"),
        default="shared",
        help="shared: one camera for all photos (default); per-image: mixed cameras/zooms",
    )
    g.add_argument(
        "--camera-model",
        choices=CAMERA_MODELS,
        default="SIMPLE_RADIAL",
        help="COLMAP camera model (OPENCV for strong phone-lens distortion)",
    )
    g.add_argument(
        "--masks",
        default=None,
        help="folder of masks (same names or <name>.png; white = object); alpha is used too",
    )
    if invert:
        g.add_argument(
            "--invert-masks", action="store_true", help="masks are white on the background"
        )
    g.add_argument("--colmap-log", action="store_true", help="show COLMAP's own log lines")


def sfm_options(args):
    from triags.capture import SfMOptions

    return SfMOptions(
        matcher=args.matcher,
        mapper=args.mapper,
        camera=args.camera,
        camera_model=args.camera_model,
        overlap=args.overlap,
    )


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Pose a capture with structure from motion (COLMAP through pycolmap, on the CPU): SIFT "
        "features, matching, incremental mapping (global as a fallback), undistortion to "
        "PINHOLE. Writes a COLMAP scene (images/, sparse/0, masks/) that 'triags train' reads. "
        "Run it again on the same folder to resume."
    )
    p.add_argument("input", help="a folder of photos or a video file")
    p.add_argument("-o", "--out", required=True, help="scene folder to write")
    add_sfm_arguments(p)
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def report(res, out=sys.stdout) -> None:
    st = res.stats
    print(f"process: {res.scene}: {st.summary()}", file=out)
    secs = ", ".join(f"{k} {v:.0f} s" for k, v in res.seconds.items())
    print(f"  time: {secs}", file=out)
    if st.advice:
        print(
            f"process: warning: only {100 * st.fraction:.0f}% of the images registered. "
            "What to try:",
            file=sys.stderr,
        )
        for tip in st.advice:
            print(f"  - {tip}", file=sys.stderr)


def run(args) -> int:
    from triags.capture import process

    res = process(
        args.input,
        args.out,
        sfm=sfm_options(args),
        max_size=args.max_size,
        frames=args.frames,
        masks=args.masks,
        invert_masks=args.invert_masks,
        progress=not args.quiet,
        verbose=args.colmap_log,
    )
    report(res)
    print(f"  next: triags train {res.scene} -o <run folder>")
    return 0
