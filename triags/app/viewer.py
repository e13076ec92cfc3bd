"""The interactive 3D viewer (viser, in the browser): a finished run, a mesh or a Gaussian PLY
(``triags view``), and the live model while training (``triags train --view``).

viser is an optional dependency (``pip install viser``, in the ``dev`` extra); it is imported
only when a viewer starts, so nothing else in triags needs it. The page shows:

* the mesh, shaded with its vertex colours (sent as a trimesh GLB: three.js's standard material
  draws the ``COLOR_0`` attribute), and a wireframe copy a GUI toggle swaps in;
* the Gaussians as points coloured by their SH DC term (``0.5 + C0 * f_dc``, clipped), at most
  ``max_points`` (200k) of them, a random subset beyond that;
* the training cameras as frusta with their photos (~128 px) on them. triags's cameras are
  OpenCV world-to-camera (``triags/cameras.py``); viser's frusta use the same OpenCV axes
  (+z forward, +x right, +y down) but camera-to-world poses, so each pose is only inverted:
  ``wxyz`` = the quaternion of ``R^T``, ``position`` = the camera centre ``-R^T t``. The vertical
  field of view is ``2 atan(H / 2 fy)``;
* for a run, the crop box (``RUN/crop.json``, else the mesh's bounds): a gizmo at its centre
  moves it, gizmos at its min and max corners resize it, or the corners are typed in; "save
  crop" writes ``RUN/crop.json`` (``{"min", "max", "source": "viewer"}``, atomically), the box
  ``triags mesh RUN`` meshes.

:func:`open_viewer` loads a target and serves it; :func:`build_scene` fills any viser server
with a :class:`ViewContent`; :class:`LiveView` is the trainer's ``on_step`` hook, which redraws
the Gaussians and the loss curve at most every ``interval_s`` seconds of wall time.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import DatasetError, OutputError
from ..outputs import write_json

__all__ = [
    "SH_C0",
    "ViewContent",
    "ViewerServer",
    "LiveView",
    "load_content",
    "build_scene",
    "open_viewer",
    "dc_colors",
    "frustum_pose",
    "thumbnail",
]

log = logging.getLogger("triags.viewer")

SH_C0 = 0.28209479177387814
MAX_POINTS = 200_000
MAX_FACES = 1_000_000
THUMB_PX = 128
MESH_GREY = (190, 190, 190)


# -- pure helpers (no viser) -----------------------------------------------------------------
def dc_colors(sh_dc) -> np.ndarray:
    """(N, 3) or (N, 1, 3) SH DC coefficients -> (N, 3) uint8 colours ``0.5 + C0 * f_dc``."""
    a = np.asarray(sh_dc, np.float32).reshape(-1, 3)
    return (np.clip(0.5 + SH_C0 * a, 0.0, 1.0) * 255 + 0.5).astype(np.uint8)


def subsample(n: int, k: int, seed: int = 0) -> np.ndarray | None:
    """Sorted indices of ``k`` of ``n`` items (None: keep all)."""
    if n <= k:
        return None
    return np.sort(np.random.default_rng(seed).choice(n, k, replace=False))


def frustum_pose(viewmat) -> tuple[np.ndarray, np.ndarray]:
    """A world-to-camera 4x4 (OpenCV) -> viser's camera-to-world ``(wxyz, position)``."""
    from ..cameras import rotmat_to_qvec

    V = np.asarray(viewmat.detach().cpu() if hasattr(viewmat, "detach") else viewmat, np.float64)
    R, t = V[:3, :3], V[:3, 3]
    wxyz = np.asarray(rotmat_to_qvec(R.T), np.float64)
    return wxyz, -R.T @ t


def frustum_fov(cam) -> tuple[float, float]:
    """(vertical field of view in radians, aspect width / height) of a camera."""
    fy = float(cam.K[1, 1])
    return 2.0 * math.atan(0.5 * cam.height / fy), cam.width / cam.height


def thumbnail(img, size: int = THUMB_PX) -> np.ndarray:
    """(H, W, 3) image (float in [0, 1] or uint8, tensor or array) -> uint8, longest side
    ``size``."""
    from PIL import Image

    a = np.asarray(img.detach().cpu() if hasattr(img, "detach") else img)
    if a.dtype != np.uint8:
        a = (np.clip(a, 0, 1) * 255 + 0.5).astype(np.uint8)
    h, w = a.shape[:2]
    s = size / max(h, w)
    if s < 1:
        a = np.asarray(
            Image.fromarray(a[..., :3]).resize(
                (max(1, round(w * s)), max(1, round(h * s))), Image.BILINEAR
            )
        )
    return np.ascontiguousarray(a[..., :3])


# -- what is shown ---------------------------------------------------------------------------
@dataclass
class ViewContent:
    """Everything a viewer page shows; any part may be missing."""

    name: str = ""
    vertices: np.ndarray | None = None  # (V, 3) float32
    faces: np.ndarray | None = None  # (F, 3) uint32
    vertex_colors: np.ndarray | None = None  # (V, 3) uint8
    points: np.ndarray | None = None  # (N, 3) float32: Gaussian centres (or a point cloud)
    point_colors: np.ndarray | None = None  # (N, 3) uint8
    n_gaussians: int = 0  # before subsampling
    cameras: list = field(default_factory=list)
    image_fn: Callable | None = None  # camera -> (H, W, 3) image, for the frusta
    crop: tuple[np.ndarray, np.ndarray] | None = None  # (min, max) of the crop box
    crop_source: str = ""
    run_dir: Path | None = None  # where "save crop" writes crop.json
    up: tuple[float, float, float] | None = None
    notes: list[str] = field(default_factory=list)

    def bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Robust (2nd-98th percentile) bounds of what is shown, mesh first."""
        for pts in (self.vertices, self.points):
            if pts is not None and len(pts):
                lo, hi = np.percentile(pts, [2, 98], axis=0)
                if len(pts) < 50:
                    lo, hi = pts.min(0), pts.max(0)
                return lo.astype(np.float64), hi.astype(np.float64)
        return None


def _set_gaussians(content: ViewContent, means, sh_dc, max_points: int, seed: int = 0) -> None:
    means = np.asarray(means, np.float32).reshape(-1, 3)
    cols = dc_colors(sh_dc)
    keep = subsample(len(means), max_points, seed)
    if keep is not None:
        means, cols = means[keep], cols[keep]
    content.points, content.point_colors = means, cols


def _set_mesh(content: ViewContent, mesh, max_faces: int) -> None:
    import open3d as o3d

    n = len(mesh.triangles)
    if n > max_faces:
        content.notes.append(f"mesh decimated from {n} to {max_faces} triangles for the view")
        mesh = mesh.simplify_quadric_decimation(target_number_of_triangles=int(max_faces))
    assert isinstance(mesh, o3d.geometry.TriangleMesh)
    content.vertices = np.asarray(mesh.vertices, np.float32)
    content.faces = np.asarray(mesh.triangles, np.uint32)
    if mesh.has_vertex_colors():
        c = np.asarray(mesh.vertex_colors)
        content.vertex_colors = (np.clip(c, 0, 1) * 255 + 0.5).astype(np.uint8)


def _is_gaussian_ply(path: Path) -> bool:
    with open(path, "rb") as f:
        head = f.read(65536)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        raise DatasetError(f"{path}: not a PLY file")
    return b" f_dc_0" in head[:end] and b" opacity" in head[:end]


def _load_ply(content: ViewContent, path: Path, max_points: int, max_faces: int) -> None:
    if _is_gaussian_ply(path):
        from ..model.ply import read_gaussian_ply

        g = read_gaussian_ply(path)
        content.n_gaussians = len(g["means"])
        _set_gaussians(content, g["means"], g["sh"][:, 0, :], max_points)
        return
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.triangles):
        _set_mesh(content, mesh, max_faces)
        return
    pc = o3d.io.read_point_cloud(str(path))
    if not len(pc.points):
        raise DatasetError(f"{path}: no triangles and no points in this PLY")
    pts = np.asarray(pc.points, np.float32)
    cols = (
        (np.clip(np.asarray(pc.colors), 0, 1) * 255 + 0.5).astype(np.uint8)
        if pc.has_colors()
        else np.tile(np.uint8(MESH_GREY), (len(pts), 1))
    )
    keep = subsample(len(pts), max_points)
    content.points, content.point_colors = (pts, cols) if keep is None else (pts[keep], cols[keep])


def load_content(
    target, *, max_points: int = MAX_POINTS, max_faces: int = MAX_FACES, cameras: bool = True
) -> ViewContent:
    """A run folder (``triags train``'s: mesh.ply, point_cloud.ply, the scene's cameras and
    photos, crop.json) or one .ply file (a mesh, a point cloud or 3DGS Gaussians)."""
    path = Path(target).expanduser()
    content = ViewContent(name=path.name)
    if path.is_file():
        if path.suffix.lower() != ".ply":
            raise DatasetError(f"{path}: give a run folder or a .ply file (mesh or Gaussians)")
        _load_ply(content, path, max_points, max_faces)
        return content
    if not path.is_dir():
        raise DatasetError(f"{path}: not found (give a run folder or a .ply file)")
    content.run_dir = path
    mesh_path, ply = path / "mesh.ply", path / "point_cloud.ply"
    if not mesh_path.is_file() and not ply.is_file():
        raise DatasetError(f"{path}: no mesh.ply and no point_cloud.ply: not a triags run folder")
    if mesh_path.is_file():
        _load_ply(content, mesh_path, max_points, max_faces)
    if ply.is_file():
        from ..model.ply import read_gaussian_ply

        g = read_gaussian_ply(ply)
        content.n_gaussians = len(g["means"])
        _set_gaussians(content, g["means"], g["sh"][:, 0, :], max_points)
    scene = None
    if cameras and (path / "config.json").is_file():
        scene = _run_scene(path, content)
    crop = path / "crop.json"
    if crop.is_file():
        import json

        try:
            d = json.loads(crop.read_text())
            content.crop = (np.asarray(d["min"], np.float64), np.asarray(d["max"], np.float64))
            content.crop_source = f"crop.json ({d.get('source', 'explicit')})"
        except (OSError, ValueError, KeyError, TypeError) as e:
            content.notes.append(f"{crop}: not a crop box ({e}); showing the mesh's bounds")
    if content.crop is None:
        b = content.bounds()
        if b is None and scene is not None:
            c, r = np.asarray(scene.center, np.float64), float(scene.radius)
            b = (c - r, c + r)
        if b is not None:
            pad = 0.05 * (b[1] - b[0]).max()
            content.crop = (b[0] - pad, b[1] + pad)
            content.crop_source = "not saved yet (the bounds of what is shown)"
    return content


def _run_scene(run: Path, content: ViewContent):
    """The run's training cameras (refined poses when the run has them) and photos."""
    from .pipeline import load_refined_cameras, load_run

    try:
        _, scene, _ = load_run(run, device="cpu")
    except DatasetError as e:
        content.notes.append(f"no cameras: {e}")
        return None
    cams = load_refined_cameras(run / "cameras_refined.json", scene.train_cameras)
    content.cameras = list(cams or scene.train_cameras)
    content.image_fn = scene.image
    from ..mesh.snapshots import up_from_cameras

    content.up = up_from_cameras(content.cameras)
    return scene


# -- the server ------------------------------------------------------------------------------
class ViewerServer:
    """A viser server bound to ``host:port`` (port 0: any free one); ``.url``, ``.stop()``."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8080, label: str = "triags"):
        try:
            import viser
        except ImportError as e:
            raise OutputError(
                f"the 3D viewer needs viser ({e}): pip install viser (or the 'dev' extra)"
            ) from None
        self.server = viser.ViserServer(host=host, port=port, label=label, verbose=False)
        self.handles: SceneHandles | None = None
        self._stopped = False

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        host = self.server.get_host()
        if host in ("", "0.0.0.0", "::"):
            host = "127.0.0.1"
        return f"http://{host}:{self.port}"

    def stop(self) -> None:
        if not self._stopped:
            self._stopped = True
            self.server.stop()

    def wait(self) -> None:
        """Serve until Ctrl-C (KeyboardInterrupt is caught here), then stop."""
        try:
            while True:
                time.sleep(0.5)
        except KeyboardInterrupt:
            pass
        finally:
            self.stop()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()


def open_viewer(
    target,
    *,
    host: str = "127.0.0.1",
    port: int = 8080,
    max_points: int = MAX_POINTS,
    max_faces: int = MAX_FACES,
) -> ViewerServer:
    """Load ``target`` (run folder or .ply), start a server and show it. Returns the server."""
    content = load_content(target, max_points=max_points, max_faces=max_faces)
    vs = ViewerServer(host, port)
    try:
        vs.handles = build_scene(vs.server, content)
    except BaseException:
        vs.stop()
        raise
    return vs


# -- the scene -------------------------------------------------------------------------------
@dataclass
class SceneHandles:
    mesh: object = None
    wireframe: object = None
    points: object = None
    frusta: list = field(default_factory=list)
    crop: CropEditor | None = None
    gui: dict = field(default_factory=dict)


def _scale_of(content: ViewContent) -> tuple[np.ndarray, float]:
    """Centre and size (bounds diagonal) of the content."""
    b = content.bounds()
    if b is None and content.crop is not None:
        b = content.crop
    if b is None:
        return np.zeros(3), 1.0
    lo, hi = b
    return 0.5 * (lo + hi), max(float(np.linalg.norm(hi - lo)), 1e-6)


def _frame_view(server, content: ViewContent, center: np.ndarray, size: float) -> None:
    """Up direction and the initial camera: from the training cameras' side when there are any."""
    up = np.asarray(content.up if content.up is not None else (0.0, 0.0, 1.0), np.float64)
    server.scene.set_up_direction(tuple(float(x) for x in up))
    if content.cameras:
        cs = np.stack([frustum_pose(c.viewmat)[1] for c in content.cameras])
        dist = float(np.median(np.linalg.norm(cs - center, axis=1)))
        d = cs.mean(0) - center
        if np.linalg.norm(d) < 0.3 * dist:  # cameras all round (a 360 capture): from the first
            d = cs[0] - center
        d = d / max(np.linalg.norm(d), 1e-12)
        dist *= 1.3  # a step back, so the nearest frusta are in the picture too
    else:
        side = np.cross(up, [1.0, 0.0, 0.0])
        if np.linalg.norm(side) < 1e-6:
            side = np.cross(up, [0.0, 1.0, 0.0])
        side /= np.linalg.norm(side)
        d = side + 0.6 * up
        d /= np.linalg.norm(d)
        dist = 1.6 * size
    server.initial_camera.position = tuple(float(x) for x in center + d * dist)
    server.initial_camera.look_at = tuple(float(x) for x in center)
    server.initial_camera.up = tuple(float(x) for x in up)
    server.initial_camera.near = max(1e-4, 0.002 * size)
    server.initial_camera.far = 100.0 * max(size, dist)


def _add_mesh(server, content: ViewContent, visible: bool = True):
    import trimesh

    n = len(content.vertices)
    cols = content.vertex_colors
    if cols is None:
        cols = np.tile(np.uint8(MESH_GREY), (n, 1))
    rgba = np.concatenate([cols, np.full((n, 1), 255, np.uint8)], axis=1)
    tm = trimesh.Trimesh(content.vertices, content.faces, vertex_colors=rgba, process=False)
    _ = tm.vertex_normals  # cached now, so the GLB carries them (smooth shading)
    return server.scene.add_mesh_trimesh("/mesh", tm, visible=visible)


def add_cameras(server, cameras, image_fn, scale: float, max_images: int = 400) -> list:
    """Frusta of ``cameras`` with thumbnails of their photos (the first ``max_images``)."""
    out = []
    for i, cam in enumerate(cameras):
        fov, aspect = frustum_fov(cam)
        wxyz, pos = frustum_pose(cam.viewmat)
        img = None
        if image_fn is not None and i < max_images:
            try:
                img = thumbnail(image_fn(cam))
            except Exception:  # a missing or unreadable photo: the frustum alone
                img = None
        out.append(
            server.scene.add_camera_frustum(
                f"/cameras/{i:04d}",
                fov=fov,
                aspect=aspect,
                scale=scale,
                thickness=0.04 * scale,
                color=(30, 110, 220),
                image=img,
                wxyz=wxyz,
                position=pos,
            )
        )
    return out


def build_scene(server, content: ViewContent, *, title: str | None = None) -> SceneHandles:
    """Fill a viser server (``viser.ViserServer``) with ``content``; returns the handles."""
    h = SceneHandles()
    center, size = _scale_of(content)
    _frame_view(server, content, center, size)
    gui = server.gui
    n_tri = 0 if content.faces is None else len(content.faces)
    lines = [f"**{title or content.name}**"]
    if n_tri:
        lines.append(f"mesh: {n_tri} triangles")
    if content.points is not None:
        k = len(content.points)
        lines.append(
            f"Gaussians: {content.n_gaussians} (showing {k})"
            if content.n_gaussians
            else f"points: {k}"
        )
    if content.cameras:
        lines.append(f"cameras: {len(content.cameras)}")
    lines += content.notes
    h.gui["info"] = gui.add_markdown("  \n".join(lines))

    if n_tri:
        h.mesh = _add_mesh(server, content)
        h.wireframe = server.scene.add_mesh_simple(
            "/mesh_wireframe",
            content.vertices,
            content.faces,
            color=(40, 40, 40),
            wireframe=True,
            visible=False,
        )
        show_mesh = gui.add_checkbox("mesh", True)
        wire = gui.add_checkbox("wireframe", False)

        def _mesh_vis(_=None):
            h.mesh.visible = show_mesh.value and not wire.value
            h.wireframe.visible = show_mesh.value and wire.value

        show_mesh.on_update(_mesh_vis)
        wire.on_update(_mesh_vis)
        h.gui.update(mesh=show_mesh, wireframe=wire)

    if content.points is not None and len(content.points):
        psize = 0.003 * size
        h.points = server.scene.add_point_cloud(
            "/gaussians",
            content.points,
            content.point_colors,
            point_size=psize,
            point_shape="circle",
            visible=not n_tri,  # with a mesh, the Gaussians start hidden
        )
        show_pts = gui.add_checkbox("Gaussians", not n_tri)
        size_sl = gui.add_slider("point size", 0.25, 4.0, 0.25, 1.0)

        @show_pts.on_update
        def _(_):
            h.points.visible = show_pts.value

        @size_sl.on_update
        def _(_):
            h.points.point_size = psize * size_sl.value

        h.gui.update(gaussians=show_pts, point_size=size_sl)

    if content.cameras:
        h.frusta = add_cameras(server, content.cameras, content.image_fn, 0.04 * size)
        show_cams = gui.add_checkbox("cameras", True)

        @show_cams.on_update
        def _(_):
            for f in h.frusta:
                f.visible = show_cams.value

        h.gui["cameras"] = show_cams

    if content.crop is not None and content.run_dir is not None:
        h.crop = CropEditor(server, *content.crop, content.run_dir, content.crop_source, size)
    return h


# -- the crop box ----------------------------------------------------------------------------
class CropEditor:
    """An axis-aligned box with three gizmos (centre: move; min / max corner: resize), the
    corners as numbers in the GUI, and a "save crop" button that writes ``RUN/crop.json``."""

    def __init__(self, server, lo, hi, run_dir: Path, source: str, size: float):
        self.run_dir = Path(run_dir)
        self.lo = np.asarray(lo, np.float64).copy()
        self.hi = np.asarray(hi, np.float64).copy()
        self._min_extent = 1e-4 * size
        self._lock = threading.RLock()
        self._syncing = False
        sc, gui = server.scene, server.gui
        # the 12 edges of a unit cube, scaled to the box (no face diagonals, unlike a wireframe
        # box mesh); screen-space lines keep their width whatever the scale
        self.box = sc.add_line_segments(
            "/crop/box",
            _unit_box_edges(),
            (255, 140, 0),
            thickness=2.5,
            thickness_units="screen",
            scale=tuple(float(x) for x in self.hi - self.lo),
            position=tuple(self.center),
        )
        g = dict(disable_rotations=True, depth_test=False)
        self.g_center = sc.add_transform_controls(
            "/crop/move", scale=0.35 * size, position=tuple(self.center), **g
        )
        self.g_lo = sc.add_transform_controls(
            "/crop/min", scale=0.2 * size, position=tuple(self.lo), **g
        )
        self.g_hi = sc.add_transform_controls(
            "/crop/max", scale=0.2 * size, position=tuple(self.hi), **g
        )
        with gui.add_folder("crop box"):
            self.show = gui.add_checkbox("show crop box", True)
            self.f_lo = gui.add_vector3("min", tuple(self.lo), step=1e-3 * size)
            self.f_hi = gui.add_vector3("max", tuple(self.hi), step=1e-3 * size)
            self.button = gui.add_button("save crop")
            self.status = gui.add_markdown(f"box: {source}")

        self.g_center.on_update(self._on_center)
        self.g_lo.on_update(lambda e: self._on_corner(lo=self.g_lo.position))
        self.g_hi.on_update(lambda e: self._on_corner(hi=self.g_hi.position))
        self.f_lo.on_update(lambda e: self._on_corner(lo=self.f_lo.value))
        self.f_hi.on_update(lambda e: self._on_corner(hi=self.f_hi.value))
        self.show.on_update(lambda e: self._set_visible(self.show.value))
        self.button.on_click(lambda e: self.save())

    @property
    def center(self) -> np.ndarray:
        return 0.5 * (self.lo + self.hi)

    def _set_visible(self, v: bool) -> None:
        for x in (self.box, self.g_center, self.g_lo, self.g_hi):
            x.visible = bool(v)

    def _on_center(self, _event) -> None:
        with self._lock:
            if self._syncing:
                return
            shift = np.asarray(self.g_center.position, np.float64) - self.center
            self.set(self.lo + shift, self.hi + shift)

    def _on_corner(self, lo=None, hi=None) -> None:
        with self._lock:
            if self._syncing:
                return
            self.set(self.lo if lo is None else lo, self.hi if hi is None else hi)

    def set(self, lo, hi) -> None:
        """Move the box to ``lo``..``hi`` (each max kept above its min) and every control with
        it."""
        with self._lock:
            lo = np.asarray(lo, np.float64).reshape(3)
            hi = np.asarray(hi, np.float64).reshape(3)
            hi = np.maximum(hi, lo + self._min_extent)
            self.lo, self.hi = lo, hi
            self._syncing = True
            try:
                c = tuple(float(x) for x in self.center)
                self.box.scale = tuple(float(x) for x in hi - lo)
                self.box.position = c
                self.g_center.position = c
                self.g_lo.position = tuple(float(x) for x in lo)
                self.g_hi.position = tuple(float(x) for x in hi)
                self.f_lo.value = tuple(float(x) for x in lo)
                self.f_hi.value = tuple(float(x) for x in hi)
            finally:
                self._syncing = False

    def to_dict(self) -> dict:
        return {
            "min": [float(x) for x in self.lo],
            "max": [float(x) for x in self.hi],
            "source": "viewer",
        }

    def save(self) -> Path:
        """Write the box to ``RUN/crop.json`` (atomically); ``triags mesh RUN`` uses it."""
        path = self.run_dir / "crop.json"
        with self._lock:
            d = self.to_dict()
        try:
            write_json(path, d, "crop box")
        except OutputError as e:
            self.status.content = f"**not saved**: {e}"
            raise
        self.status.content = (
            f"saved {path.name}: min {_vec(d['min'])}, max {_vec(d['max'])}; "
            f"`triags mesh {self.run_dir}` meshes this box"
        )
        return path


def _unit_box_edges() -> np.ndarray:
    """(12, 2, 3) float32: the edges of the cube -0.5..0.5."""
    corners = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    edges = [
        (i, j)
        for i in range(8)
        for j in range(i + 1, 8)
        if np.abs(corners[i] - corners[j]).sum() == 1
    ]
    return np.stack([corners[[i, j]] for i, j in edges]).astype(np.float32)


def _vec(v) -> str:
    return "(" + ", ".join(f"{x:.3g}" for x in v) + ")"


# -- the live view while training -------------------------------------------------------------
class LiveView:
    """``on_step(trainer, step)`` for :func:`triags.app.pipeline.run_pipeline`: every call that
    comes ``interval_s`` or more after the last update redraws the Gaussians (subsampled to
    ``max_points``) and the loss curve; other calls return at once. On the first update it adds
    the training cameras and their photos. ``updates`` / ``update_s`` count what it cost (the
    time spent in the hook; viser's own thread sends the data)."""

    def __init__(
        self,
        viewer: ViewerServer,
        interval_s: float = 1.5,
        max_points: int = MAX_POINTS,
        cameras: bool = True,
    ):
        self.viewer = viewer
        self.server = viewer.server
        self.interval_s = float(interval_s)
        self.max_points = int(max_points)
        self.cameras = cameras
        self.updates = 0
        self.update_s = 0.0
        self.failed: str | None = None
        self._last = -math.inf
        self._built = False
        self._history: list[tuple[int, float, float]] = []
        self._points = None
        self._show = None
        self._psize = 0.01
        self._first: tuple[float, int] | None = None  # (time, step) of the first update

    def __call__(self, trainer, step: int) -> None:
        t = time.perf_counter()
        if t - self._last < self.interval_s or self.failed is not None:
            return
        try:
            if not self._built:
                self._build(trainer)
            self._update(trainer, step)
        except Exception as e:  # the viewer must never stop the training
            self.failed = f"{type(e).__name__}: {e}"
            log.warning("live view stopped updating: %s", self.failed)
            return
        self._last = time.perf_counter()
        self.update_s += self._last - t
        self.updates += 1

    def _build(self, trainer) -> None:
        from ..mesh.snapshots import up_from_cameras

        self._built = True
        scene = trainer.scene
        c, r = np.asarray(scene.center, np.float64), float(scene.radius)
        content = ViewContent(name=f"training {trainer.cfg.method}")
        if self.cameras:
            content.cameras = list(trainer.cameras)
            content.image_fn = scene.image
            content.up = up_from_cameras(content.cameras)
        size = 2 * r
        _frame_view(self.server, content, c, size)
        self._psize = 0.006 * size
        gui = self.server.gui
        self._status = gui.add_markdown("**training**: starting")
        import viser.uplot as uplot

        self._plot = gui.add_uplot(
            data=(np.zeros(2), np.ones(2)),
            series=(uplot.Series(label="step"), uplot.Series(label="loss", stroke="#1f6fb2")),
            scales={"x": uplot.Scale(time=False, auto=True), "y": uplot.Scale(distr=3)},
            title="loss (EMA, log)",
            aspect=1.6,
        )
        self._show = gui.add_checkbox("Gaussians", True)
        self._show.on_update(lambda e: self._set_visible())
        self._size = gui.add_slider("point size", 0.25, 4.0, 0.25, 1.0)
        self._size.on_update(lambda e: self._set_visible())
        if content.cameras:
            frusta = add_cameras(self.server, content.cameras, content.image_fn, 0.04 * size)
            show = gui.add_checkbox("cameras", True)

            @show.on_update
            def _(_):
                for f in frusta:
                    f.visible = show.value

    def _set_visible(self) -> None:
        if self._points is not None:
            self._points.visible = self._show.value
            self._points.point_size = self._psize * self._size.value

    def _update(self, trainer, step: int) -> None:
        m = trainer.model
        means = m.params["means"].detach()
        dc = m.params["sh_dc"].detach()
        keep = subsample(len(means), self.max_points, seed=step)
        if keep is not None:
            import torch

            idx = torch.as_tensor(keep, device=means.device)
            means, dc = means[idx], dc[idx]
        pts = means.float().cpu().numpy()
        cols = dc_colors(dc.float().cpu().numpy())
        # one message per update: the points and their colours arrive together, whatever N did
        self._points = self.server.scene.add_point_cloud(
            "/gaussians",
            pts,
            cols,
            point_size=self._psize * self._size.value,
            point_shape="circle",
            visible=bool(self._show.value),
        )
        loss = float(trainer.loss_ema or 0.0)
        psnr = float(trainer.psnr_ema or 0.0)
        self._history.append((int(step), loss, psnr))
        if len(self._history) >= 2:
            h = np.asarray(self._history, np.float64)
            self._plot.data = (h[:, 0], np.maximum(h[:, 1], 1e-8))
        total = trainer.sched.iterations
        now = time.perf_counter()
        if self._first is None:
            self._first = (now, int(step))
        t0, s0 = self._first
        rate = (step - s0) / (now - t0) if now > t0 and step > s0 else 0.0
        self._status.content = (
            f"**training** step {step} / {total}  \nloss {loss:.4f} · PSNR {psnr:.2f} dB  \n"
            f"{m.num} Gaussians (showing {len(pts)})" + (f" · {rate:.1f} it/s" if rate else "")
        )

    def finish(self, run_dir) -> None:
        """Training is over: show the finished run (mesh, Gaussians, crop box) instead."""
        content = load_content(run_dir)
        self.server.scene.reset()
        self.server.gui.reset()
        self.viewer.handles = build_scene(self.server, content, title=f"{Path(run_dir).name}")
