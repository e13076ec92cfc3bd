"""Photos as structure from motion wants them: upright, bounded in size, alpha split off as a mask.

COLMAP calibrates the pixels it is given and ignores the EXIF orientation tag, so a phone photo
taken in portrait would be calibrated lying on its side. Every photo is therefore rewritten
upright (the tag applied to the pixels and then dropped), at most ``max_size`` pixels on its long
side (SIFT time and memory grow with the pixel count; 1600 px is what the 3DGS family trains at),
with the rest of its EXIF block kept so COLMAP can read a focal-length prior from it. An alpha
channel becomes a mask (white = object) and the colour is kept unpremultiplied.

A manifest of what was written (source file, size, modification time, settings) lets a second run
reuse the prepared copies instead of decoding everything again.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps

from ..data.colmap import find_mask_file
from ..errors import CaptureError
from ..outputs import atomic_write, ensure_dir, write_json

__all__ = ["PHOTO_EXTS", "Prepared", "list_photos", "prepare_photos"]

log = logging.getLogger("triags.capture")

PHOTO_EXTS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp")
_MANIFEST = "manifest.json"
_EXIF_ORIENTATION = 0x0112


@dataclass
class Prepared:
    """Upright, size-bounded copies of a photo folder, ready for SfM.

    Attributes:
        folder: where the copies are (one file per name).
        names: the copies' file names, sorted (the image names COLMAP will know).
        sources: name -> the photo it was made from.
        scale: name -> factor from the upright original to the copy (<= 1).
        masks: folder of ``<name>.png`` masks (white = object), or None when there are none.
        skipped: (file, reason) for every input that could not be used.
    """

    folder: Path
    names: list[str]
    sources: dict[str, Path]
    scale: dict[str, float]
    masks: Path | None = None
    skipped: list[tuple[str, str]] = field(default_factory=list)

    def sizes(self) -> dict[str, tuple[int, int]]:
        out = {}
        for n in self.names:
            with Image.open(self.folder / n) as im:
                out[n] = (im.width, im.height)
        return out


def list_photos(folder: Path) -> list[Path]:
    """The photos directly inside ``folder`` (not its subfolders), sorted by name."""
    folder = Path(folder)
    if not folder.is_dir():
        raise CaptureError(f"{folder}: not a folder of photos")
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in PHOTO_EXTS)


def _fingerprint(src: Path, max_size: int, mask: Path | None, invert: bool) -> dict:
    st = src.stat()
    fp = {"source": str(src.resolve()), "bytes": st.st_size, "mtime": st.st_mtime_ns}
    fp.update(max_size=int(max_size), invert=bool(invert))
    if mask is not None:
        ms = mask.stat()
        fp.update(mask=str(mask.resolve()), mask_mtime=ms.st_mtime_ns)
    return fp


def _target(w: int, h: int, max_size: int) -> tuple[int, int, float]:
    s = min(1.0, max_size / max(w, h)) if max_size and max_size > 0 else 1.0
    if s >= 1.0:
        return w, h, 1.0
    return max(1, round(w * s)), max(1, round(h * s)), s


def _read_mask(path: Path, photo_stored: tuple[int, int], transpose, size, invert: bool):
    """A mask file as a bool array of the copy's size. It may have been drawn on the photo as
    stored or as shown upright; anything else is an error naming both files."""
    try:
        with Image.open(path) as m:
            m.load()
            if m.mode in ("RGBA", "LA"):
                m = m.getchannel("A") if m.getextrema()[-1][0] < 255 else m.convert("L")
            else:
                m = m.convert("L")
    except Exception as e:
        raise CaptureError(f"{path}: cannot read mask ({e})") from None
    upright = transpose(Image.new("1", photo_stored)).size
    if m.size == photo_stored and m.size != upright:
        m = transpose(m)
    elif m.size != upright:
        raise CaptureError(
            f"{path}: mask is {m.size[0]}x{m.size[1]} but its photo is "
            f"{upright[0]}x{upright[1]} (as shown) / {photo_stored[0]}x{photo_stored[1]} (stored)"
        )
    arr = np.asarray(m.resize(size, Image.NEAREST)) > 127
    return ~arr if invert else arr


def _exif_without_orientation(im: Image.Image) -> bytes | None:
    try:
        exif = im.getexif()
        if _EXIF_ORIENTATION in exif:
            del exif[_EXIF_ORIENTATION]
        return exif.tobytes() if len(exif) else None
    except Exception:  # a broken EXIF block is dropped, not fatal
        return None


def prepare_photos(
    photos: list[Path],
    out_dir: Path,
    *,
    max_size: int = 1600,
    masks: Path | None = None,
    invert_masks: bool = False,
    progress: bool = False,
) -> Prepared:
    """Write upright copies of ``photos`` at most ``max_size`` px long into ``out_dir/images``
    (and masks into ``out_dir/masks`` when given or when photos carry alpha).

    Unreadable photos are skipped with a warning (a folder of phone photos often holds a broken
    download or a HEIC the decoder cannot read); a missing mask when a mask folder is given is an
    error naming the photo.
    """
    from tqdm import tqdm

    out_dir = Path(out_dir)
    img_dir = ensure_dir(out_dir / "images")
    mask_dir = out_dir / "masks"
    manifest_path = out_dir / _MANIFEST
    try:
        old = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
    except (OSError, ValueError):
        old = {}
    new: dict[str, dict] = {}
    names, sources, scale, skipped, has_mask = [], {}, {}, [], False
    taken: dict[str, Path] = {}
    for src in tqdm(photos, desc="process: prepare photos", unit="photo", disable=not progress):
        src = Path(src)
        ext = ".png" if src.suffix.lower() in (".png", ".tif", ".tiff", ".bmp", ".webp") else ".jpg"
        name = src.stem + ext
        if name in taken:
            raise CaptureError(
                f"{src}: same name as {taken[name]} once converted ({name}); rename one of them"
            )
        taken[name] = src
        mfile = None
        if masks is not None:
            mfile = find_mask_file(Path(masks), src.name)
            if mfile is None:
                raise CaptureError(
                    f"{masks}: no mask for photo {src.name} (expected {src.stem}.png)"
                )
        fp = _fingerprint(src, max_size, mfile, invert_masks)
        prev = old.get(name)
        if prev and prev.get("fp") == fp and (img_dir / name).is_file():
            new[name] = prev
            names.append(name)
            sources[name], scale[name] = src, float(prev["scale"])
            has_mask |= bool(prev.get("mask"))
            continue
        try:
            with Image.open(src) as im:
                im.load()
                stored = im.size
                up = ImageOps.exif_transpose(im)  # before the tag is dropped below
                exif = _exif_without_orientation(im)
        except Exception as e:
            log.warning("%s: skipped, cannot decode (%s)", src, e)
            skipped.append((str(src), f"cannot decode ({e})"))
            continue
        w, h, s = _target(up.width, up.height, max_size)
        alpha = None
        if up.mode in ("RGBA", "LA", "PA") or "transparency" in up.info:
            rgba = up.convert("RGBA")
            a = np.asarray(rgba.getchannel("A"))
            if a.min() < 255:
                alpha = a
            up = rgba.convert("RGB")
        elif up.mode != "RGB":
            up = up.convert("RGB")
        if (w, h) != up.size:
            up = up.resize((w, h), Image.LANCZOS)
        kw = {"quality": 95, "subsampling": 0} if ext == ".jpg" else {}
        if exif:
            kw["exif"] = exif
        atomic_write(img_dir / name, lambda p, _im=up, _kw=kw: _im.save(p, **_kw), "photo")

        mask_arr = None
        if mfile is not None:
            mask_arr = _read_mask(mfile, stored, ImageOps.exif_transpose, (w, h), invert_masks)
        elif alpha is not None:
            mask_arr = np.asarray(Image.fromarray(alpha).resize((w, h), Image.NEAREST)) > 127
        if mask_arr is not None:
            ensure_dir(mask_dir)
            m_img = Image.fromarray((mask_arr * 255).astype(np.uint8))
            atomic_write(mask_dir / f"{name}.png", lambda p, _m=m_img: _m.save(p), "mask")
            has_mask = True
        new[name] = {"fp": fp, "scale": s, "size": [w, h], "mask": mask_arr is not None}
        names.append(name)
        sources[name], scale[name] = src, s
    write_json(manifest_path, new)
    if not names:
        shown = "; ".join(f"{Path(f).name}: {why}" for f, why in skipped[:3])
        more = f" (and {len(skipped) - 3} more)" if len(skipped) > 3 else ""
        noun = "input file" if len(photos) == 1 else "input files"
        raise CaptureError(
            f"{Path(photos[0]).parent if photos else out_dir}: no readable photos among "
            f"{len(photos)} {noun}" + (f": {shown}{more}" if shown else "")
        )
    if has_mask:
        missing = [n for n in names if not (mask_dir / f"{n}.png").is_file()]
        if missing:
            raise CaptureError(
                f"{len(missing)} of {len(names)} photos have no mask (alpha or mask file), "
                f"e.g. {missing[0]}: give every photo a mask or none"
            )
    return Prepared(img_dir, sorted(names), sources, scale, mask_dir if has_mask else None, skipped)
