"""The pages in a real browser (headless chromium through Playwright): report.html's pictures
and its WebGL mesh view, and what ``triags view`` serves.

Skipped, with the reason, when Playwright is not installed or no chromium executable is found
(``scripts/install.sh`` installs Debian's chromium; ``TRIAGS_CHROMIUM`` names another one).
Playwright's own browser download is not used. Screenshots go to ``$TRIAGS_SCREENSHOTS`` when
set (docs/screenshots holds a set made that way), else to the test's tmp_path.
"""

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

try:
    from playwright.sync_api import sync_playwright
except ImportError:  # pragma: no cover - depends on the machine
    pytest.skip(
        "playwright is not installed (pip install playwright, or the 'dev' extra)",
        allow_module_level=True,
    )


def _chromium() -> str | None:
    for c in (os.environ.get("TRIAGS_CHROMIUM"), "chromium", "chromium-browser", "google-chrome"):
        if c and (shutil.which(c) or Path(c).is_file()):
            return shutil.which(c) or c
    return None


CHROMIUM = _chromium()
if CHROMIUM is None:  # pragma: no cover - depends on the machine
    pytest.skip(
        "no chromium executable found (apt install chromium, or set TRIAGS_CHROMIUM)",
        allow_module_level=True,
    )

from tests.helpers.ports import free_port, port_is_free  # noqa: E402
from tests.helpers.tiny_run import colored_sphere, make_tiny_run  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
# software WebGL (SwiftShader): headless machines have no GPU
ARGS = [
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist",
]


@pytest.fixture(scope="module")
def playwright():
    with sync_playwright() as p:
        yield p


@pytest.fixture(scope="module")
def browser(playwright):
    b = playwright.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
    yield b
    b.close()


@pytest.fixture
def shots(tmp_path) -> Path:
    d = Path(os.environ.get("TRIAGS_SCREENSHOTS") or tmp_path)
    d.mkdir(parents=True, exist_ok=True)
    return d


def _rgb(png: bytes) -> np.ndarray:
    import io

    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.int32)


def _magenta(img: np.ndarray) -> np.ndarray:
    """Pixels of the test mesh's hue (MAGENTA, R and B well above G) under any shading; the
    viewer's own colours (blue frusta, orange crop box, grey GUI) are not."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return (r - g > 60) & (b - g > 60)


# -- report.html -----------------------------------------------------------------------------
def _report(out: Path, mesh) -> Path:
    from triags.app.report import write_report

    rng = np.random.default_rng(0)
    h, w = 24, 32
    view = {
        "name": "view_000",
        "gt": rng.random((h, w, 3)),
        "render": rng.random((h, w, 3)),
        "depth": 1 + rng.random((h, w)),
        "normal": np.dstack([np.zeros((h, w)), np.zeros((h, w)), -np.ones((h, w))]),
        "alpha": np.ones((h, w)),
    }
    metrics = {
        "method": "radegs",
        "scene": "tiny",
        "images": {"psnr": 20.0, "ssim": 0.8, "split": "test"},
        "train": {"seconds": 1.0, "its_per_s": 10.0, "n_gaussians": 100},
    }
    rows = [{"step": s, "loss": 1.0 / s, "psnr": 10 + s, "n_gaussians": 100} for s in (1, 10, 20)]
    return write_report(
        out, metrics=metrics, log_rows=rows, views={"split": "test", "grid": [view]}, mesh=mesh
    )


def _rainbow_sphere(resolution: int):
    m = colored_sphere((0.2, -0.1, 0.3), 0.8, resolution=resolution)
    n = np.asarray(m.vertex_normals)
    m.vertex_colors = type(m.vertex_colors)(0.5 + 0.5 * n)  # colour by normal: many hues
    return m


@pytest.mark.slow
def test_report_pictures_and_3d_view_render(browser, tmp_path, shots):
    mesh = _rainbow_sphere(150)  # ~90k triangles: decimated to 30k for the page
    path = _report(tmp_path, mesh)
    page = browser.new_page(viewport={"width": 1300, "height": 900})
    errors = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(path.as_uri())
    page.wait_for_load_state("load")
    widths = page.eval_on_selector_all("img", "els => els.map(e => e.naturalWidth)")
    assert len(widths) >= 5 + 4 and min(widths) > 0  # the view grid and the mesh snapshots
    canvas = page.locator("canvas#mesh3d")
    assert canvas.is_visible(), page.inner_text("#mesh3d-note")
    assert "30000 of" in page.inner_text("#mesh3d-note")
    page.wait_for_timeout(300)
    before = _rgb(canvas.screenshot(path=str(shots / "report_mesh3d.png")))
    assert before.reshape(-1, 3).std(0).max() > 20, "the 3D view is one flat colour"
    # the canvas itself holds the picture (not only the screenshot): read it back
    url = page.evaluate("document.getElementById('mesh3d').toDataURL('image/png')")
    import base64

    back = _rgb(base64.b64decode(url.split(",", 1)[1]))
    assert back.reshape(-1, 3).std(0).max() > 20
    # dragging rotates: the picture changes
    box = canvas.bounding_box()
    page.mouse.move(box["x"] + 300, box["y"] + 200)
    page.mouse.down()
    page.mouse.move(box["x"] + 420, box["y"] + 260, steps=5)
    page.mouse.up()
    page.wait_for_timeout(300)
    after = _rgb(canvas.screenshot())
    assert np.abs(after - before).mean() > 2, "dragging did not rotate the view"
    page.screenshot(path=str(shots / "report_page.png"))
    assert not errors, errors
    page.close()


@pytest.mark.slow
def test_report_without_webgl_shows_a_note(playwright, tmp_path):
    path = _report(tmp_path, _rainbow_sphere(20))
    b = playwright.chromium.launch(
        executable_path=CHROMIUM, headless=True, args=["--no-sandbox", "--disable-3d-apis"]
    )
    try:
        page = b.new_page()
        errors = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(path.as_uri())
        page.wait_for_load_state("load")
        assert not page.locator("canvas#mesh3d").is_visible()
        assert "3D view unavailable" in page.inner_text("#mesh3d-note")
        assert not errors, errors
    finally:
        b.close()


# -- triags view -----------------------------------------------------------------------------
def _wait_for(fn, timeout: float, what: str):
    t0 = time.time()
    while time.time() - t0 < timeout:
        v = fn()
        if v:
            return v
        time.sleep(0.25)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def _hide_notifications(page) -> None:
    """Hide viser's toasts (headless chromium gets "software WebGL rendering detected") so the
    screenshots show the scene."""
    page.add_style_tag(content=".mantine-Notifications-root { display: none !important; }")


def _screenshot_until(page, cond, timeout: float, path: Path, settle_ms: int = 1500):
    """Screenshots until ``cond(image)``; then, once viser's fade-in is over, the last one."""
    t0 = time.time()
    while True:
        img = _rgb(page.screenshot(path=str(path)))
        if cond(img):
            page.wait_for_timeout(settle_ms)
            return _rgb(page.screenshot(path=str(path)))
        if time.time() - t0 > timeout:
            return img
        page.wait_for_timeout(500)


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


class _Command:
    """A ``triags`` subprocess whose output a thread collects (no read ever blocks a test)."""

    def __init__(self, args, env=None):
        import threading

        self.lines: list[str] = []
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "triags", *map(str, args)],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1", **(env or {})),
            # a shell's background job (`pytest ... &`) ignores SIGINT and its children inherit
            # that: Ctrl-C must reach the command as it does in a terminal
            preexec_fn=_default_sigint,
        )
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append(line)

    @property
    def text(self) -> str:
        return "".join(self.lines)

    def wait_for(self, pattern: str, timeout: float) -> str:
        def find():
            m = re.search(pattern, self.text)
            if m is None and self.proc.poll() is not None:
                time.sleep(0.5)  # the reader's last lines
                m = re.search(pattern, self.text)
                assert m, f"exited with {self.proc.returncode} before {pattern!r}:\n{self.text}"
            return m and m.group(1)

        return _wait_for(find, timeout, f"{pattern!r} in the output:\n{self.text}")

    def interrupt(self, timeout: float = 60) -> int:
        """Ctrl-C (SIGINT), then the exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            rc = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise
        self._reader.join(5)
        return rc


@pytest.mark.slow
def test_triags_view_serves_a_page_that_renders_the_run(browser, tmp_path, shots):
    run = make_tiny_run(tmp_path)
    cmd = _Command(["view", run, "--port", free_port()])
    try:
        base = cmd.wait_for(r"triags view: (http://127\.0\.0\.1:\d+)", 120)
        port = int(base.rsplit(":", 1)[1])
        page = browser.new_page(viewport={"width": 1200, "height": 800})
        page.goto(base)
        _hide_notifications(page)
        # the client connects over the websocket and draws: wait for the mesh's colour
        img = _screenshot_until(
            page, lambda i: _magenta(i).mean() > 0.01, 90, shots / "view_run.png"
        )
        assert img.reshape(-1, 3).std(0).max() > 10, "the viewer page is blank"
        frac = _magenta(img).mean()
        assert frac > 0.01, f"the magenta mesh is not on screen ({frac:.4f} of the pixels)"
        # the wireframe toggle: the shaded mesh goes, its edges stay
        page.get_by_text("wireframe", exact=True).first.click()
        wire = _screenshot_until(
            page, lambda i: _magenta(i).mean() < frac / 3, 30, shots / "view_wireframe.png"
        )
        assert _magenta(wire).mean() < frac / 3
        # "save crop" writes RUN/crop.json as the viewer's box
        (run / "crop.json").unlink()
        page.get_by_role("button", name="save crop").click()
        _wait_for(lambda: (run / "crop.json").is_file(), 20, "crop.json")
        import json

        assert json.loads((run / "crop.json").read_text())["source"] == "viewer"
        page.close()
    finally:
        rc = cmd.interrupt(30)
    assert rc == 0, cmd.text
    assert "triags view: stopped" in cmd.text
    _wait_for(lambda: port_is_free(port), 10, f"port {port} to be free")


@pytest.mark.slow
def test_train_view_shows_the_model_while_it_trains(browser, tmp_path, shots):
    from triags.data.synthetic import make_scene

    scene = make_scene(
        tmp_path / "scene",
        layout="dtu",
        seed=0,
        width=64,
        height=48,
        n_views=8,
        n_gt_points=2000,
        n_sparse_points=500,
    )
    out = tmp_path / "run"
    args = ["train", scene, "-o", out, "--method", "3dgs", "--iterations", "400", "--quiet"]
    cmd = _Command(args + ["--view", "--view-port", free_port()], env={"TRIAGS_THREADS": "1"})
    step = re.compile(r"step (\d+) / 400")
    try:
        base = cmd.wait_for(r"live view: (http://127\.0\.0\.1:\d+)", 120)
        port = int(base.rsplit(":", 1)[1])
        page = browser.new_page(viewport={"width": 1200, "height": 800})
        page.goto(base)
        _hide_notifications(page)
        # the status line is redrawn while the model trains
        s1 = int(_wait_for(lambda: step.search(page.inner_text("body")), 120, "a step").group(1))
        img = _rgb(page.screenshot())
        assert img.reshape(-1, 3).std(0).max() > 10, "the live page is blank"
        later = _wait_for(lambda: step.search(page.inner_text("body")), 1, "a step")
        t0 = time.time()
        # half-way, a few redraws later: the curve has points and the Gaussians have moved
        while int(later.group(1)) < max(s1 + 1, 200) and time.time() - t0 < 120:
            if "finished run" in cmd.text or cmd.proc.poll() is not None:
                break
            page.wait_for_timeout(500)
            later = step.search(page.inner_text("body")) or later
        assert int(later.group(1)) > s1 or "finished run" in cmd.text, "the status never moved"
        page.screenshot(path=str(shots / "train_view.png"))
        cmd.wait_for(r"(the finished run)", 300)
        _wait_for(lambda: "mesh:" in page.inner_text("body"), 60, "the finished run's page")
        page.wait_for_timeout(1500)
        page.screenshot(path=str(shots / "train_view_finished.png"))
        page.close()
    finally:
        rc = cmd.interrupt(60)
    assert rc == 0, cmd.text
    assert (out / "mesh.ply").is_file() and "run folder:" in cmd.text
    _wait_for(lambda: port_is_free(port), 10, f"port {port} to be free")
