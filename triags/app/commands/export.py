"""``triags export RUN --format obj|glb|ply|splat [--faces N] [--texture SIZE] [-o OUT]``: a
finished run's mesh (decimated, UV-unwrapped, textured from the training photos) or its
Gaussians as a file other programs open."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

DEFAULT_TEXTURE = 2048
MAX_TEXTURE = 16384
# files written under RUN/export/ unless -o says otherwise
DEFAULT_NAMES = {
    "obj": "mesh.obj",
    "glb": "mesh.glb",
    "ply": "mesh.ply",
    "splat": "gaussians.splat",
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Export a run folder written by 'triags train': its mesh (RUN/mesh.ply) as OBJ "
        "(+ MTL + PNG texture), GLB (texture embedded) or a vertex-coloured PLY, optionally "
        "decimated to --faces triangles, the texture baked from the training photographs; or "
        "its Gaussians (RUN/point_cloud.ply) as antimatter15's web .splat. Coordinates stay "
        "the scene's own (its world axes and units, not rotated to Y-up); the files say so."
    )
    p.add_argument("run_dir", help="a folder written by 'triags train'")
    p.add_argument(
        "--format",
        default=None,
        metavar="FORMAT",
        help="obj, glb, ply or splat (default: from the -o suffix)",
    )
    p.add_argument(
        "--faces",
        type=int,
        default=None,
        metavar="N",
        help="decimate the mesh to about N triangles (quadric error; default: keep all)",
    )
    p.add_argument(
        "--texture",
        type=int,
        default=None,
        metavar="SIZE",
        help=f"texture size in texels for obj/glb (default {DEFAULT_TEXTURE}; 0: vertex "
        "colours, no texture)",
    )
    p.add_argument(
        "--views",
        type=int,
        default=3,
        metavar="K",
        help="photographs blended per texel (default 3)",
    )
    p.add_argument(
        "--no-fit",
        dest="fit",
        action="store_false",
        help="keep the baked texture as blended from the photographs, without the "
        "least-squares fit that makes the textured mesh reproduce them (faster, softer)",
    )
    p.add_argument(
        "-o",
        "--out",
        default=None,
        help="file to write (default RUN/export/mesh.<format> or RUN/export/gaussians.splat); "
        "an existing folder gets the default name inside it",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _say(msg: str, quiet: bool) -> None:
    if not quiet:
        print(f"[triags] {msg}", file=sys.stderr, flush=True)


def _resolve_format(fmt, out) -> str:
    from triags.errors import ConfigError
    from triags.mesh.export import FORMATS

    choices = ", ".join(FORMATS)
    if fmt is None:
        suffix = Path(out).suffix.lower().lstrip(".") if out else ""
        if suffix not in FORMATS:
            raise ConfigError(f"say which format to write: --format {choices.replace(', ', '|')}")
        return suffix
    fmt = str(fmt).lower().lstrip(".")
    if fmt not in FORMATS:
        raise ConfigError(f"unknown export format {fmt!r}; choose one of {choices}")
    return fmt


def _out_path(run: Path, fmt: str, out) -> Path:
    from triags.errors import ConfigError

    if out is None:
        return run / "export" / DEFAULT_NAMES[fmt]
    p = Path(out).expanduser()
    if p.is_dir() or str(out).endswith(("/", "\\")):
        return p / DEFAULT_NAMES[fmt]
    if p.suffix.lower() == f".{fmt}":
        return p
    if p.suffix.lower().lstrip(".") in DEFAULT_NAMES:
        raise ConfigError(f"-o {out}: a .{p.suffix.lstrip('.')} name for --format {fmt}")
    return p.with_name(p.name + f".{fmt}")


def _check_options(fmt: str, faces, texture, views) -> int:
    """The texture size to bake (0: none); ConfigError for options that do not fit."""
    from triags.errors import ConfigError

    if faces is not None and faces <= 0:
        raise ConfigError(f"--faces must be a positive number of triangles, got {faces}")
    if views < 1:
        raise ConfigError(f"--views must be at least 1, got {views}")
    if fmt == "splat":
        if faces is not None or texture is not None:
            raise ConfigError(
                "a .splat file holds the Gaussians, not the mesh: --faces and --texture do "
                "not apply to it"
            )
        return 0
    if fmt == "ply":
        if texture:
            raise ConfigError(
                "a PLY export carries vertex colours, not a texture; use --format obj or glb "
                "for a textured mesh"
            )
        return 0
    size = DEFAULT_TEXTURE if texture is None else int(texture)
    if size < 0 or size > MAX_TEXTURE or 0 < size < 16:
        raise ConfigError(
            f"--texture must be 0 (no texture) or a size in 16..{MAX_TEXTURE} texels, got {size}"
        )
    return size


def _photos(run: Path):
    """The run's training cameras (refined poses when the run has them) and its scene."""
    from triags.app.pipeline import load_refined_cameras
    from triags.data import load_scene
    from triags.errors import DatasetError
    from triags.train.config import load_config

    cfg = load_config(run / "config.json")
    scene_path = cfg.scene_path
    if not scene_path or not Path(scene_path).exists():
        raise DatasetError(
            f"{run / 'config.json'}: the scene it was trained on ({scene_path}) is not there "
            f"any more; its photos are needed for the texture (--texture 0 exports vertex "
            f"colours without them)"
        )
    scene = load_scene(
        scene_path,
        downscale=cfg.downscale or 1,
        eval_split=cfg.eval_split,
        white_background=cfg.white_background,
    )
    cams = load_refined_cameras(run / "cameras_refined.json", scene.train_cameras)
    return (cams or scene.train_cameras), scene


def export_run(
    run_dir,
    fmt=None,
    *,
    faces: int | None = None,
    texture: int | None = None,
    out=None,
    views: int = 3,
    fit: bool = True,
    quiet: bool = False,
) -> dict:
    """Export a finished run (see the module docstring). Returns what was written: ``path``,
    ``files``, ``format`` and, for meshes, ``faces``, ``texture``, ``seen_fraction`` and (the
    texture fitted, ``fit``, :mod:`triags.mesh.texture`) the fit's RMS error before and after."""
    from triags.errors import DatasetError
    from triags.mesh import export as ex

    run = Path(run_dir).expanduser()
    if not run.is_dir():
        raise DatasetError(f"{run}: run folder not found")
    fmt = _resolve_format(fmt, out)
    size = _check_options(fmt, faces, texture, views)
    path = _out_path(run, fmt, out)
    info: dict = {"format": fmt, "path": str(path)}

    if fmt == "splat":
        from triags.model.ply import read_gaussian_ply

        ply = run / "point_cloud.ply"
        if not ply.is_file():
            raise DatasetError(f"{ply}: no trained Gaussians in this run (did training finish?)")
        bake = True
        if (run / "config.json").is_file():
            from triags.train.config import load_config

            bake = load_config(run / "config.json").filter_3d
        g = read_gaussian_ply(ply)
        ex.write_splat(path, g, bake_filter=bake)
        info.update(files=[str(path)], gaussians=len(g["means"]))
        return info

    mesh_path = run / "mesh.ply"
    if not mesh_path.is_file():
        raise DatasetError(
            f"{mesh_path}: this run has no mesh (trained with mesh off, or interrupted); "
            f"'triags mesh {run}' makes one"
        )
    mesh = ex.load_mesh(mesh_path)
    n0 = len(mesh.faces)
    if faces is not None:
        if faces >= n0:
            _say(f"the mesh has {n0} triangles, no more than --faces {faces}: kept", quiet)
        else:
            _say(f"decimating {n0} -> {faces} triangles", quiet)
            mesh = ex.decimate(mesh, faces)
    info["faces"] = len(mesh.faces)
    info["texture"] = size
    colours = ex.vertex_colors(mesh)

    if fmt == "ply":
        ex.write_ply(path, mesh)
        info["files"] = [str(path)]
        return info

    if not size:
        m = ex.colored_mesh(
            mesh.vertices, mesh.faces, colours, ex.vertex_normals(mesh.vertices, mesh.faces)
        )
        files = ex.write_obj(path, m) if fmt == "obj" else [ex.write_glb(path, m)]
        info["files"] = [str(f) for f in files]
        return info

    cams, scene = _photos(run)
    if len(mesh.faces) > 1_000_000:
        _say(
            f"unwrapping {len(mesh.faces)} triangles takes a while; --faces makes it faster",
            quiet,
        )
    else:
        _say(f"unwrapping {len(mesh.faces)} triangles (xatlas)", quiet)
    normals = ex.vertex_normals(mesh.vertices, mesh.faces)
    V, F, uv, vmap = ex.uv_atlas(mesh.vertices, mesh.faces, size=size)
    baked = ex.bake_texture(
        V,
        F,
        uv,
        cams,
        scene.image,
        size,
        normals=normals[vmap],
        vertex_colors=None if colours is None else colours[vmap],
        views=views,
        progress=not quiet,
    )
    tex = baked.texture
    if fit:
        from triags.mesh.texture import fit_texture

        fitted = fit_texture(V, F, uv, cams, scene.image, tex, progress=not quiet)
        tex = fitted.texture
        info["fit"] = {
            "pixels": fitted.pixels,
            "rms_before": fitted.rms_before,
            "rms_after": fitted.rms_after,
        }
    m = ex.textured_mesh(V, F, uv, tex, normals=normals[vmap])
    extras = {"run": run.resolve().name, "views": len(cams)}
    files = ex.write_obj(path, m) if fmt == "obj" else [ex.write_glb(path, m, extras=extras)]
    info.update(files=[str(f) for f in files], seen_fraction=baked.seen_fraction)
    return info


def run(args) -> int:
    info = export_run(
        args.run_dir,
        args.format,
        faces=args.faces,
        texture=args.texture,
        out=args.out,
        views=args.views,
        fit=args.fit,
        quiet=args.quiet,
    )
    if info["format"] == "splat":
        print(f"export: {info['path']} ({info['gaussians']} Gaussians)")
        return 0
    line = f"export: {info['path']} ({info['faces']} triangles"
    if info.get("texture") and "seen_fraction" in info:
        s = info["texture"]
        line += f", {s}x{s} texture, {info['seen_fraction']:.0%} of it from the photos"
    print(line + ")")
    if "fit" in info:
        f = info["fit"]
        print(
            f"  texture fitted to {f['pixels']} photo pixels: RMS error "
            f"{f['rms_before']:.4f} -> {f['rms_after']:.4f}"
        )
    for f in info["files"][:-1]:
        print(f"  with {f}")
    return 0
