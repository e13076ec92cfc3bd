"""Frames out of a video for structure from motion: the sharpest frame of each time bin.

A phone video holds thousands of frames, most of them near-duplicates and many motion-blurred.
The video is cut into ``n`` equal time bins and, per bin, the frame with the highest variance of
the Laplacian (a standard focus measure, computed on a small grey copy) is kept. Decoding runs
through the ffmpeg binary of the ``imageio-ffmpeg`` wheel (no system ffmpeg), which applies the
rotation a phone records in the video's metadata; frames come out at most ``max_size`` px long.
Bins are visited in decoding order, so only the current bin's best frame is held in memory.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from PIL import Image

from ..errors import CaptureError
from ..outputs import atomic_write, ensure_dir

__all__ = ["VIDEO_EXTS", "is_video", "extract_frames", "sharpness"]

log = logging.getLogger("triags.capture")

VIDEO_EXTS = (".mp4", ".mov", ".m4v", ".avi", ".mkv", ".webm", ".mts", ".3gp")


def is_video(path: Path) -> bool:
    return Path(path).is_file() and Path(path).suffix.lower() in VIDEO_EXTS


def sharpness(rgb: np.ndarray) -> float:
    """Variance of the 4-neighbour Laplacian of the grey image, at most ~320 px wide."""
    g = rgb.astype(np.float32).mean(axis=2)
    step = max(1, g.shape[1] // 320)
    g = g[::step, ::step]
    lap = -4 * g[1:-1, 1:-1] + g[:-2, 1:-1] + g[2:, 1:-1] + g[1:-1, :-2] + g[1:-1, 2:]
    return float(lap.var())


def _scale_filter(max_size: int) -> list[str]:
    if not max_size or max_size <= 0:
        return []
    # shrink only, keep the aspect, even sizes (what yuv-based codecs round to anyway)
    expr = f"scale='if(gt(iw,ih),min({max_size},iw),-2)':'if(gt(iw,ih),-2,min({max_size},ih))'"
    return ["-vf", expr]


def extract_frames(
    video: Path,
    out_dir: Path,
    n: int = 150,
    *,
    max_size: int = 1600,
    progress: bool = False,
) -> list[Path]:
    """Write the sharpest frame of each of ``n`` time bins as ``frame_00000.jpg``... into
    ``out_dir``; returns the written paths in time order."""
    import imageio_ffmpeg
    from tqdm import tqdm

    video = Path(video)
    if not video.is_file():
        raise CaptureError(f"{video}: video file not found")
    if n < 3:
        raise CaptureError(f"--frames {n}: structure from motion needs at least 3 frames")
    try:
        total, _secs = imageio_ffmpeg.count_frames_and_secs(str(video))
    except Exception as e:
        raise CaptureError(f"{video}: ffmpeg cannot read this video ({e})") from None
    if total <= 0:
        raise CaptureError(f"{video}: the video holds no frames ffmpeg can decode")
    n_bins = min(n, total)
    out_dir = ensure_dir(out_dir)
    for old in out_dir.glob("frame_*.jpg"):  # a folder holds one extraction
        old.unlink()
    try:
        gen = imageio_ffmpeg.read_frames(str(video), output_params=_scale_filter(max_size))
        meta = next(gen)
    except Exception as e:
        raise CaptureError(f"{video}: ffmpeg cannot read this video ({e})") from None
    w, h = meta["size"]
    written: list[Path] = []
    best, best_score, current = None, -1.0, 0

    def flush(bin_index: int, frame: np.ndarray) -> None:
        path = out_dir / f"frame_{bin_index:05d}.jpg"
        img = Image.fromarray(frame)
        atomic_write(path, lambda p: img.save(p, quality=95, subsampling=0), "video frame")
        written.append(path)

    bar = tqdm(total=total, desc="process: read video", unit="frame", disable=not progress)
    try:
        for i, raw in enumerate(gen):
            bar.update(1)
            b = min(n_bins - 1, i * n_bins // total)
            if b != current and best is not None:
                flush(current, best)
                best, best_score = None, -1.0
            current = b
            frame = np.frombuffer(raw, np.uint8).reshape(h, w, 3)
            score = sharpness(frame)
            if score > best_score:
                best, best_score = frame.copy(), score
    except Exception as e:
        raise CaptureError(f"{video}: decoding failed after {len(written)} frames ({e})") from None
    finally:
        bar.close()
        gen.close()
    if best is not None:
        flush(current, best)
    if len(written) < 3:
        raise CaptureError(f"{video}: only {len(written)} frames could be read")
    log.info("%s: %d of %d frames kept (sharpest per time bin)", video, len(written), total)
    return written
