"""One typed training config, with method and dataset presets.

Every default is the public TriaGS/RaDe-GS recipe for a 30k-step run (``docs/method.md`` lists
where triags departs from it). Step counts are written in that 30k frame;
:meth:`TrainConfig.schedule` rescales them to the actual ``iterations`` so a 3k-step CPU run keeps
the proportions of the full recipe (densify from 1/60 of the run until its half, reset opacity
every 1/10, ...), except for two intervals with a floor in real steps (see
:meth:`Schedule.from_config`).

Resolution order, later wins: defaults -> dataset preset -> ``cpu`` scale (when training on CPU
and not told otherwise) -> method preset -> explicit overrides (CLI flags, ``overrides=`` dict).
Nested sections (``multi_view``, ``tggc``, ``mesh``) are typed configs of their own; presets and
overrides give them as dicts of the keys they change.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from ..errors import ConfigError
from ..losses.multiview import MultiViewConfig
from ..losses.triangulation import TGGCConfig
from ..model.init import MIN_STD
from ..outputs import write_json

__all__ = [
    "TrainConfig",
    "MeshConfig",
    "MultiViewConfig",
    "TGGCConfig",
    "Schedule",
    "METHODS",
    "DATASET_PRESETS",
    "CPU_SCALE",
    "DEFAULT_METHOD",
    "MASK_MODES",
    "resolve_mask_mode",
    "resolve_pose_opt",
    "resolve_pose_gauge",
    "build_config",
    "load_config",
    "merge_overrides",
]

REFERENCE_ITERATIONS = 30000

# The method a run gets when it names none (the CLI, run_pipeline, build_config, the demo).
DEFAULT_METHOD = "radegs"

# TrainConfig.mask_mode values (docs/method.md, "Masks")
MASK_MODES = ("auto", "background", "ignore", "mesh", "off")
# layouts whose separate mask files select "background" under auto (COLMAP's masks/ folder)
_COLMAP_FORMATS = ("colmap", "tnt", "mip360")


@dataclass
class MeshConfig:
    """TSDF fusion of the rendered median depths (``mesh`` in a run's config). ``None`` means:
    derive from the scene scale."""

    voxel_size: float | None = None
    """TSDF voxel in scene units; None: the bounding sphere's diameter / ``resolution``."""
    sdf_trunc: float | None = None
    """Truncation distance; None: 5 voxels."""
    depth_trunc: float | None = None
    """Depth beyond which pixels are not fused; None: 2x the focus-sphere radius."""
    resolution: int = 512
    """Voxels across the bounding sphere's diameter when ``voxel_size`` is None."""
    num_cluster: int = 1
    """Keep the connected clusters at least as large as the n-th largest."""
    min_cluster_triangles: int = 50
    """Clusters with fewer triangles are dropped."""
    color: bool = True
    """Fuse vertex colours from the training photos."""
    unbounded: bool = False
    """360 scenes: no focus-sphere crop, depth truncation from the extent."""
    alpha_threshold: float = 0.5
    """Pixels whose rendered opacity is below this are not fused."""
    spread_max_rel: float = 0.0
    """Pixels whose median and expected (alpha-normalised) depths differ by more than this
    fraction of the median are not fused; 0: off. Such a ray crosses more than one layer (a thin
    semi-transparent population in front of the surface, or a silhouette's edge), and its
    median may sit on either."""
    consistency_views: int = 0
    """Fuse a pixel's depth only where at least this many neighbouring views confirm it
    (``triags.mesh.consistency``, as MVS fusion does); 0: every rendered pixel is fused."""
    consistency_k: int = 8
    """Neighbouring views each depth map is checked against."""
    consistency_tol: float = 0.01
    """A neighbour confirms a depth within this fraction of it."""
    carve: bool = True
    """With masks: drop vertices outside the masks' visual hull (``triags.mesh.carve``)."""
    carve_margin: float = 2.0
    """Pixels the masks are dilated by before carving (training resolution)."""
    crop: str | list[float] | None = None
    """Crop box for fusion and the mesh: None (the focus sphere), "auto" (the SfM points most
    cameras look at, ``triags.mesh.crop``) or [x0, y0, z0, x1, y1, z1] in scene units."""


@dataclass
class TrainConfig:
    """Everything a run needs (written to ``OUT/config.json``; enough to rerun it)."""

    method: str = DEFAULT_METHOD
    """Method preset the config was built from (:data:`METHODS`)."""
    preset: str = "auto"
    """Dataset preset the config was built from (:data:`DATASET_PRESETS`, or ``none``)."""
    iterations: int = 30000
    """Training steps."""
    seed: int = 0
    """Seed of every random generator of the run."""
    device: str = "cpu"
    """``cpu`` or ``cuda``."""
    backend: str = "auto"
    """Rasterizer backend (``triags.render.rasterize``)."""

    scene_path: str | None = None
    """The scene folder (filled by the pipeline, so that config.json reruns the run)."""
    scene_format: str | None = None
    """The scene's detected layout (filled by the pipeline)."""
    downscale: int | None = None
    """Integer image downscale; None: the dataset preset decides (auto: width <= max_width)."""
    max_width: int = 1600
    """Widest training image when ``downscale`` is None."""
    eval_split: bool = False
    """Hold out test views (every 8th; Blender's test split)."""
    white_background: bool | None = None
    """Background colour; None: the scene's own (white for Blender scenes)."""
    mask_mode: str = "auto"
    """What foreground masks do (:data:`MASK_MODES`): ``background`` (masked-out pixels of the
    training image become the background colour: the object alone is reconstructed),
    ``ignore`` (they are left out of L1/SSIM), ``mesh`` (train on the full image; masks only
    bound the TSDF fusion: DTU's 2DGS/PGSR convention), ``off`` (not used at all); ``auto``:
    ``background`` for COLMAP scenes with a ``masks/`` folder, else ``mesh`` (DTU; RGBA images
    are composited on the background already)."""
    invert_masks: bool = False
    """The scene's mask files are white on the background: flip them."""
    skip_missing: bool = False
    """Train on the images present when the scene names some that are missing (nerfstudio
    frames, COLMAP model images; a warning says how many); False: a missing image is an error."""

    sh_degree: int = 3
    """Highest spherical-harmonics degree of the colours."""
    sh_increase_interval: int = 1000
    """Steps (30k frame) between rises of the active SH degree."""
    init_opacity: float = 0.1
    """Opacity of the initial Gaussians."""
    filter_3d: bool = True
    """Mip-Splatting's 3D filter (the CPU scale turns it off; see docs/method.md)."""
    kernel_size: float = 0.0
    """2D low-pass added to every projected covariance, in pixels^2."""
    max_gaussians: int | None = None
    """Hard cap on densification (CPU budgets)."""
    max_init_points: int | None = None
    """Random subset of the initial points beyond this many."""
    init_ray_points: float = 0.0
    """Extra initial points along the training rays (``triags.model.init``), as a fraction of
    the SfM points: background SfM did not seed gets Gaussians of its own. 0: none."""
    init_ray_placement: str = "sweep"
    """How a ray point's depth is chosen: ``sweep`` (where a plane sweep over the nearest views
    finds a distinct photo-consistent depth; pixels without one get no point) or ``uniform``
    (random over the SfM depth range); ``triags.model.init``."""
    init_ray_min_std: float = MIN_STD
    """Swept placement: grey-level std (images in [0, 1]) a pixel's patch needs before its sweep
    may place a point; flatter patches (sky, a plain wall) get none (``triags.model.init``)."""

    position_lr_init: float = 1.6e-4
    """Learning rate of the means at the start, times the scene extent."""
    position_lr_final: float = 1.6e-6
    """Learning rate of the means at the end (log-linear decay), times the scene extent."""
    feature_lr: float = 2.5e-3
    """Learning rate of the SH DC colours."""
    feature_rest_div: float = 20.0
    """The higher SH rows learn at ``feature_lr`` divided by this."""
    opacity_lr: float = 0.05
    """Learning rate of the opacity logits."""
    scaling_lr: float = 0.005
    """Learning rate of the log-scales."""
    rotation_lr: float = 0.001
    """Learning rate of the quaternions."""
    appearance_embeddings_lr: float = 1e-3
    """Learning rate of the per-image appearance embeddings (decoupled appearance)."""
    appearance_network_lr: float = 1e-3
    """Learning rate of the appearance network (decoupled appearance)."""
    adam_eps: float = 1e-15
    """Adam's epsilon."""

    percent_dense: float = 0.001
    """Gaussians larger than this fraction of the extent are split, smaller ones cloned."""
    densification_interval: int = 100
    """Steps (30k frame) between densifications."""
    opacity_reset_interval: int = 3000
    """Steps (30k frame) between opacity resets."""
    densify_from_iter: int = 500
    """First densification step (30k frame)."""
    densify_until_iter: int = 15000
    """Last densification step (30k frame)."""
    densify_grad_threshold: float = 2e-4
    """Mean view-space gradient above which a Gaussian is densified."""
    prune_opacity: float = 0.05
    """Gaussians below this opacity are pruned."""
    prune_max_screen: float = 20.0
    """Gaussians larger than this on screen (px) are pruned after the first opacity reset."""
    prune_max_world_frac: float = 0.1
    """Gaussians larger than this fraction of the extent are pruned after the first reset."""
    prune_contradicted: bool = False
    """Free-space pruning at the last densification event before each opacity reset and at
    the last one (``triags.model.visibility``): drop the
    Gaussians whose centres the training views see through (their rendered surface lies more
    than ``prune_contradicted_tol`` behind the centre in ``prune_contradicted_views`` views or
    more, and in more views than see the centre on their surface). Costs one median-depth
    render per training view per event."""
    prune_contradicted_tol: float = 0.03
    """Relative depth margin of the free-space test."""
    prune_contradicted_views: int = 2
    """Views that must see through a Gaussian before it is pruned."""
    filter_3d_interval: int = 100
    """Steps (30k frame) between recomputations of the 3D filter."""

    lambda_dssim: float = 0.2
    """Weight of D-SSIM in the photometric loss (L1 takes the rest)."""
    lambda_depth_normal: float = 0.05
    """Weight of RaDe-GS's depth-normal consistency (0 for 3dgs)."""
    depth_normal_median_weight: float = 0.6
    """Share of the median depth (vs the expected depth) in the depth-normal term."""
    regularization_from_iter: int = 15000
    """Step (30k frame) from which the geometric terms run."""
    use_decoupled_appearance: bool = False
    """GOF's per-image appearance model in the L1 term."""
    exposure_compensation: bool = False
    """PGSR's per-image affine exposure model."""
    multi_view: MultiViewConfig = field(default_factory=MultiViewConfig)
    """PGSR's multi-view terms (off unless the method preset turns them on)."""
    tggc: TGGCConfig = field(default_factory=TGGCConfig)
    """TriaGS's triangulation consensus term (off unless the method preset turns it on)."""

    pose_opt: bool | None = None
    """Correct the training cameras' poses while training (triags.model.poses). None: by the
    scene (:func:`resolve_pose_opt`; the trainer writes the resolved value back here, so the
    run's config.json and checkpoints record it)."""
    pose_lr: float = 1e-3
    """Peak Adam learning rate of the pose increments (radians; translations in scene extents).
    The far-off views are the refits' work; the joint phase needs only the last pixel, and a
    faster rate let the rig drift (docs/method.md)."""
    pose_lr_final: float = 1e-5
    """Learning rate at the end of the run (log-linear decay from the peak, as the means')."""
    pose_focal: bool = False
    """With ``pose_opt``, also learn one focal-length scale shared by every view (the principal
    point held; :class:`triags.model.poses.PoseCorrections`): for intrinsics estimated by SfM.
    Off by default: chosen by measurement (docs/method.md, Camera refinement)."""
    pose_focal_lr: float = 1e-4
    """Peak Adam learning rate of the focal correction's log-scale (decays with the poses')."""
    pose_warmup_frac: float = 0.0
    """Fraction of the pose phase over which the learning rate rises linearly to its peak."""
    pose_from_frac: float = 0.1
    """The poses start moving after this fraction of the run (the Gaussians first take shape)."""
    pose_eps: float = 0.1
    """Adam epsilon of the pose optimizer, near the gradients' own size: a weakly observed
    direction (a camera orbiting the object) then moves with its gradient instead of a full
    normalised step, which would let it random-walk (docs/method.md)."""
    pose_means_lr_mult: float = 1.0
    """The Gaussians' position learning rate is multiplied by this while the poses move."""
    pose_relocalize_frac: float = 0.55
    """At this fraction of the run (0: never) each training view whose photometric loss against
    the current model exceeds ``pose_relocalize_ratio`` times the median view's has its pose
    fitted to its photo against the frozen model, coarse to fine
    (:meth:`triags.train.trainer.Trainer.relocalize`): a camera whose error is beyond the joint
    gradient's reach (a few pixels) is brought back instead of staying off."""
    pose_relocalize_ratio: float = 1.5
    """A view is refitted when its loss is above this multiple of the median view's."""
    pose_relocalize_early_ratio: float = 1.2
    """A first refit, one step before the poses start moving (``pose_from_frac``, by default
    just before the first opacity reset), of the views whose loss is above this multiple of the
    median view's (0: none). The young model has not yet grown ghosts to explain the cameras'
    errors, so a camera many pixels off still stands out and still fits back (docs/method.md);
    the bar is lower than the later one's because every view's loss is still high. Below 1
    (0.5: in practice every view) the fit's gain alone decides: with poses degrees off, the
    views far off do not all stand out by their loss, and testing every view brings them back
    (measured at 2 degrees), at ~0.6 s a view at 128x96 on 2 CPU cores."""
    pose_relocalize_min_gain: float = 0.1
    """A refit is kept only when it lowers the view's loss by at least this fraction: a view
    whose loss is high for its content (fine texture, occlusions) gains a few percent by moving
    its camera onto the model's errors, a camera that is off gains tens of percent."""
    pose_relocalize_steps: int = 25
    """Adam steps of the refit at each of its resolution levels (1/4, 1/2, full)."""
    pose_gauge: str | None = None
    """How the poses' gauge (a joint motion of cameras and Gaussians, invisible in every image)
    is pinned. None: by the scene (:func:`resolve_pose_gauge`; written back like ``pose_opt``).
    ``rigid``: after every step the corrections lose their common rigid motion, so the cameras
    keep the input poses' mean position and orientation
    (:meth:`triags.model.poses.PoseCorrections.remove_common_motion`); ``similarity``: their
    common scale too; ``none``: nothing but ``pose_fixed_view``, if set (the rig and the model
    drift together). Chosen by measurement (docs/method.md, Camera refinement)."""
    pose_fixed_view: int | None = None
    """A training view whose pose stays fixed (pins the gauge to that view, whose own error
    then goes into every other; ``pose_gauge`` none or unset). None (the default): no view."""

    test_pose_fit: bool = True
    """With ``pose_opt``, fit each test view's pose to its photo against the frozen model
    before it is scored (triags.eval.pose_fit; docs/method.md); never without ``pose_opt``."""
    test_pose_fit_steps: int = 50
    """Adam steps of that fit at each of its resolution levels (1/4, 1/2, full)."""

    checkpoint_interval: int = 1000
    """Real steps between checkpoints (not rescaled: disk I/O cost is per checkpoint)."""
    keep_checkpoints: int = 2
    """Checkpoints kept in ``OUT/checkpoints``."""
    divergence_factor: float = 10.0
    """A loss above this times its running mean counts as exploding."""
    max_rollbacks: int = 3
    """Rollbacks to the last checkpoint allowed before training stops with an error."""
    rollback_lr_factor: float = 0.5
    """Learning rates are multiplied by this at each rollback."""
    log_interval: int = 10
    """Steps between rows of ``OUT/log.csv``."""

    mesh: MeshConfig = field(default_factory=MeshConfig)
    """TSDF fusion settings."""

    # -- derived ---------------------------------------------------------------------------
    def schedule(self) -> "Schedule":
        """The step schedule rescaled from the 30k recipe to ``iterations``."""
        return Schedule.from_config(self)

    def to_dict(self) -> dict:
        return asdict(self)

    def save(self, path: str | Path) -> None:
        write_json(path, self.to_dict(), "run config", sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        d = dict(d)
        mesh = MeshConfig(**_known(MeshConfig, d.pop("mesh", {}) or {}, "mesh"))
        mv = MultiViewConfig.from_dict(_section(d.pop("multi_view", None), "multi_view"))
        tg = TGGCConfig.from_dict(_section(d.pop("tggc", None), "tggc"))
        return cls(mesh=mesh, multi_view=mv, tggc=tg, **_known(cls, d, ""))


@dataclass(frozen=True)
class Schedule:
    """Concrete step numbers for one run (all 1-based iteration indices, as in train.py)."""

    iterations: int
    sh_increase_interval: int
    densification_interval: int
    opacity_reset_interval: int
    densify_from_iter: int
    densify_until_iter: int
    regularization_from_iter: int
    filter_3d_interval: int

    @classmethod
    def from_config(cls, cfg: TrainConfig) -> "Schedule":
        f = cfg.iterations / REFERENCE_ITERATIONS

        def sc(n: int, lo: int = 1) -> int:
            return max(lo, int(round(n * f)))

        # Phases scale with the run; two intervals keep a floor in real steps, because they
        # measure how fast Adam can move a parameter (about lr per step), not a fraction of the
        # run: after an opacity reset, opacities need ~100 steps to recover before the next
        # prune, or a short run prunes every Gaussian the reset touched.
        dens = max(sc(cfg.densification_interval), min(cfg.densification_interval, 100))
        reset = max(sc(cfg.opacity_reset_interval), 3 * dens)
        return cls(
            iterations=cfg.iterations,
            sh_increase_interval=sc(cfg.sh_increase_interval),
            densification_interval=dens,
            opacity_reset_interval=reset,
            densify_from_iter=sc(cfg.densify_from_iter),
            densify_until_iter=sc(cfg.densify_until_iter),
            regularization_from_iter=sc(cfg.regularization_from_iter, lo=0),
            filter_3d_interval=sc(cfg.filter_3d_interval, lo=min(10, cfg.filter_3d_interval)),
        )


# -- presets -----------------------------------------------------------------------------------
# Method presets: the loss terms that define each method. All share the same code and data.
METHODS: dict[str, dict] = {
    "3dgs": {"lambda_depth_normal": 0.0},
    "radegs": {"lambda_depth_normal": 0.05},
    "pgsr": {"lambda_depth_normal": 0.05, "multi_view": {"enabled": True}},
    "triags": {
        "lambda_depth_normal": 0.05,
        "multi_view": {"enabled": True},
        "tggc": {"enabled": True},
    },
}

# Dataset presets: the paper's resolutions and schedules (its per-dataset command lines).
DATASET_PRESETS: dict[str, dict] = {
    "dtu": {
        "downscale": 2,
        "regularization_from_iter": 12000,
        "use_decoupled_appearance": True,
        "multi_view": {"num_neighbors": 12, "ncc_scale": 0.5},
        "mesh": {"voxel_size": 0.002, "depth_trunc": 20.0, "num_cluster": 1},
    },
    "tnt": {
        "downscale": 2,
        "eval_split": True,
        "regularization_from_iter": 12000,
        "use_decoupled_appearance": True,
        "exposure_compensation": True,
        "multi_view": {"num_neighbors": 12, "ncc_scale": 0.5},
        "mesh": {"voxel_size": 0.002, "depth_trunc": 20.0, "num_cluster": 1},
    },
    "blender": {
        "downscale": 1,
        "eval_split": True,
        "regularization_from_iter": 15000,
        "multi_view": {"num_neighbors": 12},
        "mesh": {"voxel_size": 0.002, "depth_trunc": 20.0, "num_cluster": 50},
    },
    "mip360": {
        "downscale": 4,
        "eval_split": True,
        "exposure_compensation": True,
        "mesh": {"unbounded": True, "num_cluster": 50},
    },
}

# The CPU scale: what a 2-core machine can train in minutes. Applied after the dataset preset
# when the device is the CPU, unless the caller passes iterations/downscale explicitly.
CPU_SCALE: dict = {
    "iterations": 3000,
    "max_width": 256,
    "max_gaussians": 60000,
    # Blender-style scenes start from 100k random points: too many for a CPU step budget
    "max_init_points": 20000,
    "checkpoint_interval": 500,
    # fixed voxel sizes of the GPU recipes are far too fine at CPU resolution: derive from scale
    "mesh": {"voxel_size": None, "depth_trunc": None, "resolution": 256},
    # Mip-Splatting's 3D filter (on in the reference code; the paper is silent) blurs every
    # Gaussian by 0.45 px in 3D. In CPU-scale runs it pushed surfaces inward: without it Chamfer
    # fell for every method on every ablation scene (8-27%) at equal or better test PSNR
    # (docs/method.md). GPU recipes keep the reference's choice.
    "filter_3d": False,
}

# map scene.format values to dataset presets for preset="auto"
_FORMAT_TO_PRESET = {"dtu": "dtu", "tnt": "tnt", "blender": "blender", "mip360": "mip360"}


def _known(cls, d: dict, where: str) -> dict:
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        loc = f" in {where!r}" if where else ""
        raise ConfigError(
            f"unknown config key(s){loc}: {', '.join(unknown)}; "
            f"valid keys: {', '.join(sorted(names))}"
        )
    return d


def _section(d, where: str) -> dict:
    if d is None:
        return {}
    if not isinstance(d, dict):
        raise ConfigError(f"config key {where!r} must be a mapping of its own keys, got {d!r}")
    return d


def merge_overrides(base: dict, upd: dict) -> dict:
    """``base`` with ``upd`` laid over it, nested dicts merged key by key (how presets,
    methods and ``--set`` overrides combine)."""
    out = dict(base)
    for k, v in upd.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge_overrides(out[k], v)
        else:
            out[k] = v
    return out


def resolve_preset(preset: str, scene_format: str | None) -> str | None:
    """The dataset preset name for ``preset`` ('auto' maps the scene's format; may be None)."""
    if preset in (None, "", "auto"):
        return _FORMAT_TO_PRESET.get((scene_format or "").lower())
    if preset not in DATASET_PRESETS and preset != "none":
        raise ConfigError(
            f"unknown preset {preset!r}; choose one of auto, none, {', '.join(DATASET_PRESETS)}"
        )
    return None if preset == "none" else preset


def build_config(
    method: str = DEFAULT_METHOD,
    preset: str = "auto",
    *,
    scene_format: str | None = None,
    device: str = "cpu",
    cpu_scale: bool | None = None,
    overrides: dict | None = None,
) -> TrainConfig:
    """Compose a config from the presets.

    Args:
        method: one of :data:`METHODS`.
        preset: ``auto`` (from ``scene_format``), ``none`` or a :data:`DATASET_PRESETS` name.
        scene_format: the loaded scene's ``format`` (used by ``auto``).
        device: ``cpu`` or ``cuda``; ``cpu`` applies :data:`CPU_SCALE` unless ``cpu_scale=False``.
        overrides: flat keys of :class:`TrainConfig` (``mesh`` may be a nested dict); applied last.
    """
    if method not in METHODS:
        raise ConfigError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    d = TrainConfig().to_dict()
    name = resolve_preset(preset, scene_format)
    if name:
        d = merge_overrides(d, DATASET_PRESETS[name])
    if cpu_scale is None:
        cpu_scale = str(device).startswith("cpu")
    if cpu_scale:
        d = merge_overrides(d, CPU_SCALE)
        if name and DATASET_PRESETS[name].get("downscale"):
            d["downscale"] = None  # let max_width choose the CPU resolution
    d = merge_overrides(d, METHODS[method])
    d = merge_overrides(d, overrides or {})
    d["method"], d["preset"], d["device"] = method, name or "none", str(device)
    cfg = TrainConfig.from_dict(d)
    validate(cfg)
    return cfg


def resolve_mask_mode(cfg: TrainConfig, scene) -> str:
    """The mask mode a run uses on ``scene``: ``cfg.mask_mode``, with ``auto`` made concrete.

    ``auto``: ``mesh`` for the dtu preset or format (train on the full image, as 2DGS/PGSR do on
    DTU); ``background`` for a COLMAP-layout scene whose masks come from mask files (its
    ``masks/`` folder); ``mesh`` otherwise: RGBA images are composited on the background when
    decoded, which already trains their outside to transparency, and nerfstudio masks keep their
    fusion-only use.
    """
    mode = cfg.mask_mode
    if mode not in MASK_MODES:
        raise ConfigError(f"unknown mask_mode {mode!r}; choose one of {', '.join(MASK_MODES)}")
    if mode != "auto":
        return mode
    fmt = getattr(scene, "format", None)
    if cfg.preset == "dtu" or fmt == "dtu":
        return "mesh"
    sources = getattr(scene, "sources", None) or {}
    files = any(getattr(s, "mask_path", None) is not None for s in sources.values())
    return "background" if files and fmt in _COLMAP_FORMATS else "mesh"


# layouts whose poses come from SfM (COLMAP, or nerfstudio's COLMAP / phone-tracking output):
# refined by default; dtu and blender scenes ship calibrated or exact poses
_SFM_FORMATS = ("colmap", "tnt", "mip360", "nerfstudio")


def resolve_pose_opt(cfg: TrainConfig, scene) -> bool:
    """Whether a run refines the cameras on ``scene``: ``cfg.pose_opt`` when set, else by the
    scene. A scene whose ground-truth metadata records its pose noise (``pose_noise_deg`` /
    ``pose_noise_trans`` in a ``triags synth`` scene's meta.json) is refined when that noise is
    not zero; otherwise COLMAP-family layouts (``triags process`` output included) are refined
    and dtu / blender layouts are not."""
    if cfg.pose_opt is not None:
        return bool(cfg.pose_opt)
    meta = (getattr(scene, "gt", None) or {}).get("meta") or {}
    if "pose_noise_deg" in meta or "pose_noise_trans" in meta:
        return bool(meta.get("pose_noise_deg") or meta.get("pose_noise_trans"))
    return getattr(scene, "format", None) in _SFM_FORMATS


POSE_GAUGES = ("rigid", "similarity", "none")


def resolve_pose_gauge(cfg: TrainConfig, scene) -> str:
    """The gauge a pose-refining run holds: ``cfg.pose_gauge`` when set; ``none`` with a fixed
    view; else by where the intrinsics come from. Calibrated or exact intrinsics (a scene that
    records its pose noise, i.e. ``triags synth``; dtu and blender layouts): ``similarity``, a
    common scale of the cameras is then only drift. Intrinsics estimated by SfM (COLMAP-family
    layouts): ``rigid``, since a focal-length error is corrected by moving every camera toward
    or away from the object together, which a similarity gauge would forbid (measured on a
    scene posed by ``triags process``, docs/method.md)."""
    if cfg.pose_gauge is not None:
        return cfg.pose_gauge
    if cfg.pose_fixed_view is not None:
        return "none"
    meta = (getattr(scene, "gt", None) or {}).get("meta") or {}
    if "pose_noise_deg" in meta or "pose_noise_trans" in meta:
        return "similarity"
    return "rigid" if getattr(scene, "format", None) in _SFM_FORMATS else "similarity"


def validate(cfg: TrainConfig) -> None:
    from ..mesh.crop import parse_crop

    cfg.mesh.crop = parse_crop(cfg.mesh.crop)
    if cfg.mask_mode not in MASK_MODES:
        raise ConfigError(
            f"unknown mask_mode {cfg.mask_mode!r}; choose one of {', '.join(MASK_MODES)}"
        )
    if cfg.pose_focal_lr < 0:
        raise ConfigError(f"pose_focal_lr must be >= 0, got {cfg.pose_focal_lr}")
    if not 0.0 < cfg.prune_contradicted_tol < 1.0 or cfg.prune_contradicted_views < 1:
        raise ConfigError(
            "prune_contradicted_tol must be in (0, 1) and prune_contradicted_views >= 1, got "
            f"{cfg.prune_contradicted_tol}, {cfg.prune_contradicted_views}"
        )
    if not cfg.init_ray_min_std >= 0:
        raise ConfigError(f"init_ray_min_std must be >= 0, got {cfg.init_ray_min_std!r}")
    if cfg.init_ray_placement not in ("sweep", "uniform"):
        raise ConfigError(
            f"init_ray_placement must be sweep or uniform, got {cfg.init_ray_placement!r}"
        )
    if not isinstance(cfg.invert_masks, bool):
        raise ConfigError(f"invert_masks must be true or false, got {cfg.invert_masks!r}")
    if cfg.mesh.consistency_views < 0 or cfg.mesh.consistency_k < 1:
        raise ConfigError(
            f"mesh.consistency_views must be >= 0 and mesh.consistency_k >= 1, got "
            f"{cfg.mesh.consistency_views} and {cfg.mesh.consistency_k}"
        )
    if not cfg.mesh.spread_max_rel >= 0:
        raise ConfigError(f"mesh.spread_max_rel must be >= 0, got {cfg.mesh.spread_max_rel!r}")
    if not cfg.mesh.consistency_tol > 0:
        raise ConfigError(f"mesh.consistency_tol must be positive, got {cfg.mesh.consistency_tol}")
    if cfg.mesh.carve_margin < 0:
        raise ConfigError(f"mesh.carve_margin must be >= 0 pixels, got {cfg.mesh.carve_margin}")
    if cfg.iterations < 1:
        raise ConfigError(f"iterations must be >= 1, got {cfg.iterations}")
    if not 0 <= cfg.pose_relocalize_frac < 1:
        raise ConfigError(
            f"pose_relocalize_frac must be in [0, 1), got {cfg.pose_relocalize_frac!r}"
        )
    if not cfg.pose_relocalize_ratio > 1:
        raise ConfigError(f"pose_relocalize_ratio must be > 1, got {cfg.pose_relocalize_ratio!r}")
    if not 0 <= cfg.pose_relocalize_min_gain < 1:
        raise ConfigError(
            f"pose_relocalize_min_gain must be in [0, 1), got {cfg.pose_relocalize_min_gain!r}"
        )
    if not cfg.pose_relocalize_early_ratio >= 0:
        raise ConfigError(
            "pose_relocalize_early_ratio must be >= 0 (0: off), got "
            f"{cfg.pose_relocalize_early_ratio!r}"
        )
    if cfg.pose_gauge is not None and cfg.pose_gauge not in POSE_GAUGES:
        raise ConfigError(
            f"unknown pose_gauge {cfg.pose_gauge!r}; choose one of {', '.join(POSE_GAUGES)}"
        )
    if cfg.pose_gauge not in (None, "none") and cfg.pose_fixed_view is not None:
        raise ConfigError(
            f"pose_fixed_view {cfg.pose_fixed_view} and pose_gauge {cfg.pose_gauge!r} both pin "
            f"the gauge; set pose_gauge none to hold a view fixed"
        )
    mv = cfg.multi_view
    for name in ("region", "cpu_region"):
        v = getattr(mv, name)
        if not 0 < v <= 1:
            raise ConfigError(f"multi_view.{name} must be in (0, 1], got {v!r}")
    if not isinstance(mv.region_block, int) or mv.region_block < 1:
        raise ConfigError(
            f"multi_view.region_block must be a whole number >= 1, got {mv.region_block!r}"
        )
    if cfg.downscale is not None and cfg.downscale < 1:
        raise ConfigError(f"downscale (-r) must be >= 1, got {cfg.downscale}")
    if not 0 <= cfg.sh_degree <= 3:
        raise ConfigError(f"sh_degree must be in 0..3, got {cfg.sh_degree}")
    if cfg.max_gaussians is not None and cfg.max_gaussians < 1:
        raise ConfigError(f"max_gaussians must be positive, got {cfg.max_gaussians}")
    for name in (
        "checkpoint_interval",
        "log_interval",
        "densification_interval",
        "opacity_reset_interval",
        "sh_increase_interval",
        "filter_3d_interval",
        "test_pose_fit_steps",
        "pose_relocalize_steps",
    ):
        v = getattr(cfg, name)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ConfigError(f"{name} must be a whole number >= 1, got {v!r}")
    if not isinstance(cfg.keep_checkpoints, int) or cfg.keep_checkpoints < 0:
        raise ConfigError(
            f"keep_checkpoints must be >= 0 (0 keeps all), got {cfg.keep_checkpoints!r}"
        )


def load_config(path: str | Path) -> TrainConfig:
    """Read a run's ``config.json`` back (``triags mesh``/``--resume`` use it)."""
    p = Path(path)
    try:
        d = json.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{p}: no config.json here; is this a triags run folder?") from None
    except json.JSONDecodeError as e:
        raise ConfigError(f"{p}: not valid JSON ({e})") from None
    return TrainConfig.from_dict(d)


def replace(cfg: TrainConfig, **kw) -> TrainConfig:
    return dataclasses.replace(cfg, **kw)
