"""``process``: a folder of photos or a video in, a posed COLMAP scene out.

The scene folder holds what every COLMAP reader expects (``images/`` undistorted to PINHOLE,
``sparse/0/``, ``masks/`` when the photos have them) plus ``process.json`` (what registered, the
SfM figures, the settings) and ``colmap/``: the prepared photos, the SfM database and the raw
models, kept so a second run resumes instead of starting over.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from ..errors import CaptureError
from ..outputs import ensure_dir, write_json
from .photos import Prepared, list_photos, prepare_photos
from .sfm import SfMOptions, SfMStats, run_sfm, write_scene
from .video import extract_frames, is_video

__all__ = ["ProcessResult", "process", "is_capture"]

log = logging.getLogger("triags.capture")

RECORD = "process.json"


@dataclass
class ProcessResult:
    scene: Path
    stats: SfMStats
    prepared: Prepared
    video: bool
    seconds: dict


def is_capture(path: Path) -> bool:
    """Whether ``path`` is raw input for ``process`` (a video, or a folder of photos that is not
    already a scene)."""
    path = Path(path)
    if is_video(path):
        return True
    if not path.is_dir():
        return False
    if any((path / f).exists() for f in ("sparse", "transforms.json", "transforms_train.json")):
        return False
    if (path / "cameras.npz").exists():
        return False
    try:
        return bool(list_photos(path))
    except CaptureError:
        return False


def _check_target(inp: Path, scene: Path) -> None:
    if scene.resolve() == inp.resolve() or inp.resolve() in scene.resolve().parents:
        raise CaptureError(f"{scene}: the scene folder must not be (inside) the input {inp}")
    if scene.exists() and not scene.is_dir():
        raise CaptureError(f"{scene}: is a file, expected a folder for the scene")
    if scene.is_dir() and any(scene.iterdir()) and not (scene / "colmap").is_dir():
        raise CaptureError(
            f"{scene}: folder is not empty and was not written by `triags process`; "
            "choose a new folder"
        )


def process(
    inp,
    scene,
    *,
    sfm: SfMOptions | None = None,
    max_size: int = 1600,
    frames: int = 150,
    masks=None,
    invert_masks: bool = False,
    progress: bool = False,
    verbose: bool = False,
) -> ProcessResult:
    """Photos or a video -> a COLMAP scene in ``scene``. See the module docstring."""
    inp, scene = Path(inp).expanduser(), Path(scene).expanduser()
    if not inp.exists():
        raise CaptureError(f"{inp}: not found (give a folder of photos or a video file)")
    if inp.is_dir() and (inp / "sparse").is_dir():
        raise CaptureError(f"{inp}: is already a COLMAP scene; train on it directly")
    _check_target(inp, scene)
    sfm = sfm or SfMOptions()
    sfm.validate()
    if masks is not None and not Path(masks).is_dir():
        raise CaptureError(f"{masks}: mask folder not found")
    work = ensure_dir(scene / "colmap")
    seconds = {}
    t = time.perf_counter()
    video = is_video(inp)
    if video:
        if masks is not None:
            raise CaptureError("--masks is for photo folders (frames of a video have no masks)")
        photos = extract_frames(inp, work / "frames", frames, max_size=max_size, progress=progress)
    elif inp.is_dir():
        photos = list_photos(inp)
        if not photos:
            raise CaptureError(f"{inp}: no photos (looked for .jpg .png .tif .bmp .webp)")
    else:
        raise CaptureError(f"{inp}: neither a folder of photos nor a video this can read")
    prepared = prepare_photos(
        photos,
        work / "input",
        max_size=max_size,
        masks=Path(masks) if masks is not None else None,
        invert_masks=invert_masks,
        progress=progress,
    )
    seconds["prepare"] = time.perf_counter() - t
    if len(prepared.names) < 3:
        raise CaptureError(
            f"{inp}: {len(prepared.names)} usable image(s) of {len(photos)}; structure from "
            "motion needs at least 3 (ideally 20+ overlapping photos)"
        )
    rec, stats = run_sfm(
        prepared.folder,
        prepared.names,
        work,
        sfm,
        video=video,
        progress=progress,
        verbose=verbose,
    )
    seconds.update(stats.seconds)
    t = time.perf_counter()
    write_scene(
        rec, prepared.folder, scene, masks_dir=prepared.masks, work_dir=work, progress=progress
    )
    seconds["undistort"] = time.perf_counter() - t
    stats.seconds = seconds
    write_json(
        scene / RECORD,
        {
            "input": str(inp.resolve()),
            "video": video,
            "max_size": max_size,
            "frames": frames if video else None,
            "masks": prepared.masks is not None,
            "skipped": prepared.skipped,
            "sfm_options": asdict(sfm),
            "stats": stats.to_dict(),
        },
    )
    return ProcessResult(scene, stats, prepared, video, seconds)
