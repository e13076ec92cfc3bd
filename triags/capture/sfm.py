"""Structure from motion through pycolmap: photos in, a posed COLMAP scene out (no COLMAP binary).

Stages, each a pycolmap call on the CPU: SIFT extraction into a SQLite database, matching
(exhaustive for photo sets up to ``exhaustive_max`` images; sequential with an overlap window for
video frames and longer sets), mapping (incremental by default; the global mapper on request, and
as a fallback when incremental registers under ``min_registered`` of the images), the largest
model kept, then undistortion to PINHOLE by pycolmap's undistorter, so the scene triags trains on
needs no distortion model at all. Masks (when the photos have them) are undistorted with the
same camera maps, nearest-neighbour.

The database is kept in the work folder: COLMAP skips images it has already extracted and pairs
it has already matched, so a second run after a crash, or with another matcher or mapper, starts
where the first one stopped. It is discarded when the photos or the extraction settings change.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import sqlite3
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..errors import CaptureError
from ..outputs import ensure_dir, write_json

__all__ = ["SfMOptions", "SfMStats", "run_sfm", "write_scene", "MATCHERS", "MAPPERS"]

log = logging.getLogger("triags.capture")

MATCHERS = ("auto", "exhaustive", "sequential")
MAPPERS = ("incremental", "global")
CAMERAS = ("shared", "per-image")
CAMERA_MODELS = ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "SIMPLE_PINHOLE", "PINHOLE")


@dataclass
class SfMOptions:
    """How ``triags process`` runs structure from motion."""

    matcher: str = "auto"
    """exhaustive: every pair (best for photo sets); sequential: each image with its next
    ``overlap`` (video); auto: sequential for video or over ``exhaustive_max`` images."""
    mapper: str = "incremental"
    """incremental (COLMAP's default) or global (GLOMAP's; faster on large sets)."""
    camera: str = "shared"
    """shared: one camera for every image (one phone, fixed zoom); per-image: mixed sources."""
    camera_model: str = "SIMPLE_RADIAL"
    """COLMAP camera model; OPENCV for wide phone lenses with strong distortion."""
    overlap: int = 10
    """sequential matching: images matched with their next ``overlap`` (plus quadratic)."""
    max_features: int = 8192
    """SIFT features per image."""
    exhaustive_max: int = 300
    """auto matcher: exhaustive up to this many images."""
    min_registered: float = 0.8
    """below this fraction registered, the global mapper is tried and advice is printed."""
    fallback: bool = True
    """try the other mapper when the first registers under ``min_registered``."""
    seed: int = 0
    """random seed of RANSAC and the mappers."""
    threads: int = -1
    """CPU threads (-1: all). Only ``threads=1`` repeats a run exactly: with more, COLMAP's
    thread order moves the poses slightly (~1e-4 in the camera matrices) from run to run."""

    def validate(self) -> None:
        for name, value, choices in (
            ("matcher", self.matcher, MATCHERS),
            ("mapper", self.mapper, MAPPERS),
            ("camera", self.camera, CAMERAS),
            ("camera_model", self.camera_model, CAMERA_MODELS),
        ):
            if value not in choices:
                raise CaptureError(
                    f"--{name.replace('_', '-')} {value}: choose {', '.join(choices)}"
                )
        if self.overlap < 1:
            raise CaptureError(f"--overlap {self.overlap}: must be >= 1")


@dataclass
class SfMStats:
    """What structure from motion achieved; written to ``process.json``."""

    images: int
    registered: int
    points: int
    mean_track_length: float
    mean_reprojection_error: float
    matcher: str
    mapper: str
    camera: str
    camera_model: str
    models: list[int]
    unregistered: list[str] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    advice: list[str] = field(default_factory=list)

    @property
    def fraction(self) -> float:
        return self.registered / max(1, self.images)

    def summary(self) -> str:
        return (
            f"{self.registered} of {self.images} images registered ({100 * self.fraction:.0f}%), "
            f"{self.points} points, mean track length {self.mean_track_length:.2f}, "
            f"mean reprojection error {self.mean_reprojection_error:.2f} px "
            f"({self.matcher} matching, {self.mapper} mapper, {self.camera} camera "
            f"{self.camera_model})"
        )

    def to_dict(self) -> dict:
        return asdict(self)


def _quiet_colmap(verbose: bool) -> None:
    import pycolmap

    try:  # glog: COLMAP's own log; its errors come back as CaptureError messages here
        pycolmap.logging.minloglevel = 0 if verbose else 3
    except Exception:
        pass


class _DbProgress:
    """A tqdm bar fed by counting rows of a table in COLMAP's database while a stage runs
    (pycolmap's extraction and matching calls take no callback)."""

    def __init__(self, db: Path, table: str, total, desc: str, enabled: bool, unit: str):
        from tqdm import tqdm

        self.db, self.table = db, table
        self.bar = tqdm(total=total, desc=desc, unit=unit, disable=not enabled, dynamic_ncols=True)
        self.start = self._count()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._poll, daemon=True) if enabled else None

    def _count(self) -> int:
        try:
            con = sqlite3.connect(f"file:{self.db}?mode=ro", uri=True, timeout=0.2)
            try:
                return int(con.execute(f"SELECT COUNT(*) FROM {self.table}").fetchone()[0])
            finally:
                con.close()
        except sqlite3.Error:
            return -1

    def _poll(self) -> None:
        while not self._stop.wait(0.5):
            n = self._count()
            if n >= 0:
                self.bar.n = n
                self.bar.refresh()

    def __enter__(self):
        if self._t is not None:
            self._t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        if self._t is not None:
            self._t.join()
        n = self._count()
        if n >= 0:
            self.bar.n = n
        self.bar.close()


def _fingerprint(images_dir: Path, names: list[str], opts: SfMOptions) -> str:
    h = hashlib.sha256()
    for n in names:
        st = (images_dir / n).stat()
        h.update(f"{n}:{st.st_size}:{st.st_mtime_ns};".encode())
    h.update(f"{opts.camera}:{opts.camera_model}:{opts.max_features}".encode())
    return h.hexdigest()


def _registered_names(rec) -> set[str]:
    ids = rec.reg_image_ids() if hasattr(rec, "reg_image_ids") else rec.images.keys()
    return {rec.images[i].name for i in ids}


def _extract(db: Path, images_dir: Path, names, opts: SfMOptions, sizes_equal: bool, progress):
    import pycolmap

    mode = pycolmap.CameraMode.SINGLE if opts.camera == "shared" else pycolmap.CameraMode.PER_IMAGE
    if opts.camera == "shared" and not sizes_equal:
        log.warning("photos of different sizes cannot share one camera: one camera per size")
        mode = pycolmap.CameraMode.AUTO
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = opts.camera_model
    ex = pycolmap.FeatureExtractionOptions()
    ex.num_threads = opts.threads
    ex.sift.max_num_features = opts.max_features
    with _DbProgress(db, "keypoints", len(names), "process: SIFT features", progress, "image"):
        pycolmap.extract_features(
            db,
            images_dir,
            image_names=list(names),
            camera_mode=mode,
            reader_options=reader,
            extraction_options=ex,
            device=pycolmap.Device.cpu,
        )


def _match(db: Path, n: int, matcher: str, opts: SfMOptions, progress):
    import pycolmap

    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = opts.threads
    verify = pycolmap.TwoViewGeometryOptions()
    verify.ransac.random_seed = opts.seed
    if matcher == "exhaustive":
        total = n * (n - 1) // 2
        with _DbProgress(db, "matches", total, "process: match (exhaustive)", progress, "pair"):
            pycolmap.match_exhaustive(
                db, matching_options=mo, verification_options=verify, device=pycolmap.Device.cpu
            )
    else:
        po = pycolmap.SequentialPairingOptions()
        po.overlap = opts.overlap
        with _DbProgress(db, "matches", None, "process: match (sequential)", progress, "pair"):
            pycolmap.match_sequential(
                db,
                matching_options=mo,
                pairing_options=po,
                verification_options=verify,
                device=pycolmap.Device.cpu,
            )


def _map(db: Path, images_dir: Path, out: Path, mapper: str, n: int, opts: SfMOptions, progress):
    """{model index: Reconstruction} from one mapper (written under ``out``)."""
    import pycolmap
    from tqdm import tqdm

    if out.exists():
        shutil.rmtree(out)
    ensure_dir(out)
    if mapper == "global":
        go = pycolmap.GlobalPipelineOptions()
        go.num_threads = opts.threads
        go.random_seed = opts.seed
        go.min_model_size = 3
        with tqdm(total=1, desc="process: map (global)", disable=not progress) as bar:
            recs = pycolmap.global_mapping(db, images_dir, out, options=go)
            bar.update(1)
        return recs
    io = pycolmap.IncrementalPipelineOptions()
    io.num_threads = opts.threads
    io.random_seed = opts.seed
    io.min_model_size = 3
    bar = tqdm(total=n, desc="process: map (incremental)", unit="image", disable=not progress)
    try:
        return pycolmap.incremental_mapping(
            db,
            images_dir,
            out,
            options=io,
            initial_image_pair_callback=lambda: bar.update(2),
            next_image_callback=lambda: bar.update(1),
        )
    finally:
        bar.close()


def _largest(recs: dict):
    if not recs:
        return None, []
    sizes = sorted(((r.num_reg_images(), k) for k, r in recs.items()), reverse=True)
    return recs[sizes[0][1]], [s for s, _ in sizes]


def advise(stats: SfMStats, opts: SfMOptions, video: bool, blurry: list[str]) -> list[str]:
    """What to try when too few images registered, in the order most likely to help."""
    tips = []
    if stats.registered == 0:
        tips.append(
            "no two images could be matched into a model: are they photos of the same object, "
            "with overlap between neighbouring shots?"
        )
    tips.append(
        "more overlap: take photos closer together (every part seen in 3+ photos, each shot "
        "sharing ~70% with the previous one), walk around rather than turn on the spot"
    )
    if video and stats.matcher == "sequential":
        tips.append("more frames: --frames (sequential matching needs neighbours to overlap)")
    elif stats.matcher == "exhaustive" and video:
        tips.append("--matcher sequential for a video (matches each frame with its neighbours)")
    elif stats.matcher == "sequential" and not video:
        tips.append("--matcher exhaustive (photos not taken in order match better all-to-all)")
    if opts.camera == "per-image":
        tips.append("--camera shared when all photos come from one camera at one zoom")
    else:
        tips.append("--camera per-image when the photos come from different cameras or zooms")
    if stats.mapper == "incremental" and not opts.fallback:
        tips.append("--mapper global")
    if blurry:
        tips.append(
            "fewer blurry images: the blurriest unregistered ones are " + ", ".join(blurry[:5])
        )
    tips.append(
        "unregistered: "
        + ", ".join(stats.unregistered[:10])
        + (" ..." if len(stats.unregistered) > 10 else "")
    )
    return tips


def _blurriest(images_dir: Path, names: list[str]) -> list[str]:
    from PIL import Image

    from .video import sharpness

    scored = []
    for n in names:
        try:
            with Image.open(images_dir / n) as im:
                im.thumbnail((640, 640))
                scored.append((sharpness(np.asarray(im.convert("RGB"))), n))
        except Exception:
            continue
    if len(scored) < 2:
        return []
    vals = np.array([s for s, _ in scored])
    cut = np.median(vals) * 0.5
    return [n for s, n in sorted(scored) if s < cut]


def run_sfm(
    images_dir: Path,
    names: list[str],
    work_dir: Path,
    opts: SfMOptions | None = None,
    *,
    video: bool = False,
    progress: bool = False,
    verbose: bool = False,
):
    """Extract, match and map ``names`` in ``images_dir``; returns (Reconstruction, SfMStats).

    Raises CaptureError (with the advice in its message) when no model could be built. A model
    that registers only part of the images is returned with ``stats.advice`` filled in.
    """
    from PIL import Image

    opts = opts or SfMOptions()
    opts.validate()
    _quiet_colmap(verbose)
    names = sorted(names)
    n = len(names)
    if n < 3:
        raise CaptureError(f"{images_dir}: {n} image(s); structure from motion needs at least 3")
    work_dir = ensure_dir(work_dir)
    db = work_dir / "database.db"
    state_path = work_dir / "sfm_state.json"
    fp = _fingerprint(images_dir, names, opts)
    try:
        state = json.loads(state_path.read_text()) if state_path.exists() else {}
    except (OSError, ValueError):
        state = {}
    if db.exists() and state.get("fingerprint") != fp:
        log.info("%s: photos or extraction settings changed, starting a new database", db)
        db.unlink()
    write_json(state_path, {"fingerprint": fp})

    sizes = set()
    for nm in names:
        with Image.open(images_dir / nm) as im:
            sizes.add(im.size)
    matcher = opts.matcher
    if matcher == "auto":
        matcher = "sequential" if video or n > opts.exhaustive_max else "exhaustive"

    seconds = {}
    t = time.perf_counter()
    _extract(db, images_dir, names, opts, len(sizes) == 1, progress)
    seconds["extract"] = time.perf_counter() - t
    t = time.perf_counter()
    _match(db, n, matcher, opts, progress)
    seconds["match"] = time.perf_counter() - t

    t = time.perf_counter()
    mapper = opts.mapper
    rec, models = _largest(_map(db, images_dir, work_dir / "sparse", mapper, n, opts, progress))
    got = rec.num_reg_images() if rec is not None else 0
    if opts.fallback and got < opts.min_registered * n:
        other = "global" if mapper == "incremental" else "incremental"
        log.warning(
            "%s mapper registered %d of %d images: trying the %s mapper", mapper, got, n, other
        )
        try:
            rec2, models2 = _largest(
                _map(db, images_dir, work_dir / f"sparse_{other}", other, n, opts, progress)
            )
        except Exception as e:  # the fallback failing must not hide the first result
            log.warning("%s mapper failed (%s)", other, e)
            rec2, models2 = None, []
        if rec2 is not None and rec2.num_reg_images() > got:
            rec, models, mapper = rec2, models2, other
    seconds["map"] = time.perf_counter() - t

    if rec is None:
        stats = SfMStats(n, 0, 0, 0.0, 0.0, matcher, mapper, opts.camera, opts.camera_model, [])
        stats.unregistered = list(names)
        stats.seconds = seconds
        tips = advise(stats, opts, video, [])
        raise CaptureError(
            f"structure from motion failed on {n} images in {images_dir}: no model could be "
            "built.\nWhat to try:\n  - " + "\n  - ".join(tips)
        )
    reg = _registered_names(rec)
    stats = SfMStats(
        images=n,
        registered=len(reg),
        points=int(rec.num_points3D()),
        mean_track_length=float(rec.compute_mean_track_length()),
        mean_reprojection_error=float(rec.compute_mean_reprojection_error()),
        matcher=matcher,
        mapper=mapper,
        camera=opts.camera,
        camera_model=opts.camera_model,
        models=models,
        unregistered=[nm for nm in names if nm not in reg],
        seconds=seconds,
    )
    if stats.fraction < opts.min_registered:
        blurry = [b for b in _blurriest(images_dir, names) if b in stats.unregistered]
        stats.advice = advise(stats, opts, video, blurry)
    return rec, stats


def write_scene(
    rec,
    images_dir: Path,
    scene_dir: Path,
    *,
    masks_dir: Path | None = None,
    work_dir: Path,
    progress: bool = False,
) -> Path:
    """Undistort the registered images of ``rec`` to PINHOLE and write a COLMAP scene:
    ``scene_dir/images``, ``scene_dir/sparse/0`` and, with masks, ``scene_dir/masks``
    (``<image name>.png``, COLMAP's naming)."""
    import pycolmap
    from PIL import Image
    from tqdm import tqdm

    from ..data.images import Undistorter
    from ..outputs import atomic_write

    model_dir = ensure_dir(work_dir / "model")
    for f in model_dir.iterdir():
        f.unlink()
    rec.write(model_dir)
    stage = work_dir / "undistorted"
    if stage.exists():
        shutil.rmtree(stage)
    names = sorted(_registered_names(rec))
    with tqdm(total=1, desc="process: undistort", disable=not progress) as bar:
        pycolmap.undistort_images(stage, model_dir, images_dir, image_names=names)
        bar.update(1)
    und = pycolmap.Reconstruction(stage / "sparse")

    scene_dir = ensure_dir(scene_dir)
    for sub in ("images", "sparse", "masks"):
        if (scene_dir / sub).exists():
            shutil.rmtree(scene_dir / sub)
    shutil.move(str(stage / "images"), str(scene_dir / "images"))
    ensure_dir(scene_dir / "sparse")
    shutil.move(str(stage / "sparse"), str(scene_dir / "sparse" / "0"))
    shutil.rmtree(stage)

    if masks_dir is not None:
        out = ensure_dir(scene_dir / "masks")
        opts = pycolmap.UndistortCameraOptions()
        by_name = {im.name: im for im in und.images.values()}
        for im in tqdm(
            [rec.images[i] for i in rec.reg_image_ids()],
            desc="process: undistort masks",
            unit="mask",
            disable=not progress,
        ):
            src_cam = rec.cameras[im.camera_id]
            dst_cam = pycolmap.undistort_camera(opts, src_cam)
            target = und.cameras[by_name[im.name].camera_id]
            if (dst_cam.width, dst_cam.height) != (target.width, target.height):
                raise CaptureError(
                    f"{im.name}: mask undistortion gives {dst_cam.width}x{dst_cam.height} but "
                    f"the undistorted image is {target.width}x{target.height}"
                )
            m = np.asarray(Image.open(masks_dir / f"{im.name}.png").convert("L"), np.float32)
            if dst_cam.model.name == src_cam.model.name and src_cam.model.name.endswith("PINHOLE"):
                mu = m
            else:
                mu = Undistorter(src_cam, dst_cam)(m[..., None] / 255.0, nearest=True)[..., 0]
                mu = mu * 255.0
            img = Image.fromarray(((mu > 127) * 255).astype(np.uint8))
            atomic_write(out / f"{im.name}.png", lambda p, _i=img: _i.save(p), "mask")
    return scene_dir
