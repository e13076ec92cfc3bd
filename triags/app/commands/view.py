"""``triags view RUN|FILE``: look at a run (mesh, Gaussians, cameras, crop box) in the browser.

Examples::

    triags view out/run                 # a run folder written by triags train / run
    triags view out/run/mesh.ply        # one mesh, point cloud or Gaussian PLY
    triags view out/run --port 8081 --host 0.0.0.0   # reachable from other machines
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.description = (
        "Serve an interactive 3D view (viser) of a run folder or a .ply file: the mesh "
        "(vertex colours, a wireframe toggle), the Gaussians as coloured points, the training "
        "cameras with their photos, and the crop box, which can be moved and resized and saved "
        "to RUN/crop.json ('save crop'; 'triags mesh RUN' then meshes that box). Ctrl-C stops."
    )
    p.add_argument("target", help="a run folder (triags train / run) or a .ply file")
    p.add_argument(
        "--port", type=int, default=8080, help="port (default 8080; the next free one if taken)"
    )
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to bind (default 127.0.0.1: this machine only; 0.0.0.0 for the network)",
    )
    p.add_argument(
        "--max-points",
        type=int,
        default=200_000,
        help="Gaussians shown at most (a random subset beyond; default 200000)",
    )


def run(args) -> int:
    from triags.app.viewer import open_viewer

    viewer = open_viewer(args.target, host=args.host, port=args.port, max_points=args.max_points)
    print(f"triags view: {viewer.url}  (Ctrl-C to stop)", flush=True)
    viewer.wait()  # until Ctrl-C; stops the server
    print("triags view: stopped", flush=True)
    return 0
