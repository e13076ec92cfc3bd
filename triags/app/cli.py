"""The ``triags`` command line: one entry point, one module per command in ``commands/``.

Each command lives in a module exposing ``add_arguments(parser)`` and ``run(args) -> int``;
modules are imported only when their command runs, so ``triags --help`` is instant.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import traceback

from .. import __version__
from ..errors import TriagsError

# name -> one-line help; the command's code is triags.app.commands.<name>
COMMANDS: dict[str, str] = {
    "run": "photos, a video or a scene folder in; a mesh, metrics and a report out",
    "process": "photos or a video -> a posed COLMAP scene (structure from motion, pycolmap)",
    "demo": "make a synthetic DTU-like scene, train, mesh, score, report",
    "train": "train on a scene folder; writes model, mesh, metrics, report",
    "mesh": "fuse a trained model's depth maps into a mesh (TSDF)",
    "export": "a run's mesh as OBJ/GLB (textured from the photos) or PLY, its Gaussians as .splat",
    "render": "render views of a trained model (or a built-in test scene)",
    "eval": "score a run's mesh and test renders against ground truth",
    "synth": "write a synthetic scene with exact ground truth",
    "view": "look at a run or a .ply in the browser: mesh, Gaussians, cameras, crop box",
    "suite": "train and score every scene of a benchmark; paper tables",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="triags",
        description="Surface meshes from posed photographs (RaDe-GS + TriaGS multi-view "
        "triangulation consistency).",
    )
    parser.add_argument("--version", action="version", version=f"triags {__version__}")
    parser.add_argument("--debug", action="store_true", help="show full tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, help_text in COMMANDS.items():
        module = f"triags.app.commands.{name}"
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        p.add_argument(
            "--debug",
            action="store_true",
            default=argparse.SUPPRESS,
            help="show full tracebacks on errors",
        )
        try:
            importlib.import_module(module).add_arguments(p)
        except ModuleNotFoundError as e:
            if e.name != module:
                raise
            p.set_defaults(_missing=True)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help()
        return 1
    if getattr(args, "_missing", False):
        print(f"triags {args.command}: not available in this build", file=sys.stderr)
        return 2
    try:
        from ..train.threads import configure_threads

        configure_threads()  # TRIAGS_THREADS
        return int(importlib.import_module(args._module).run(args) or 0)
    except TriagsError as e:
        if args.debug:
            traceback.print_exc()
        print(f"triags {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"triags {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
