"""report.html's 3D view, without a browser: the embedded arrays are the decimated mesh with
its colours, and the page carries the viewer and its no-WebGL note (test_browser.py runs it)."""

import base64
import json
import re

import numpy as np

from tests.helpers.tiny_run import colored_sphere
from triags.app.report import MAX_VIEW_TRIANGLES, write_report


def _arrays(html: str) -> dict:
    d = json.loads(re.search(r"var TRIAGS_MESH=(\{.*?\});</script>", html).group(1))
    return {
        "v": np.frombuffer(base64.b64decode(d["v"]), np.float32).reshape(-1, 3),
        "c": np.frombuffer(base64.b64decode(d["c"]), np.uint8).reshape(-1, 3),
        "f": np.frombuffer(base64.b64decode(d["f"]), np.uint32).reshape(-1, 3),
        "center": d["center"],
        "radius": d["radius"],
    }


def test_the_report_embeds_the_decimated_coloured_mesh(tmp_path):
    mesh = colored_sphere((1.0, 2.0, 3.0), 0.5, color=(10, 200, 30), resolution=90)
    n = len(mesh.triangles)
    assert n > MAX_VIEW_TRIANGLES
    path = write_report(tmp_path, metrics={"method": "x", "scene": "s"}, log_rows=[], mesh=mesh)
    html = path.read_text()
    assert "<canvas id='mesh3d'" in html and "3D view unavailable" in html
    assert "http://" not in html and "https://" not in html  # nothing fetched
    a = _arrays(html)
    assert 0.9 * MAX_VIEW_TRIANGLES <= len(a["f"]) <= MAX_VIEW_TRIANGLES
    assert a["f"].max() < len(a["v"]) == len(a["c"])
    assert np.allclose(np.linalg.norm(a["v"] - [1, 2, 3], axis=1), 0.5, atol=0.01)
    assert np.all(np.abs(a["c"].astype(int) - [10, 200, 30]) <= 1)
    assert np.allclose(a["center"], [1, 2, 3], atol=0.01) and abs(a["radius"] - 0.5 * 3**0.5) < 0.02
    assert f"{len(a['f'])} of {n} triangles" in html
    assert len(mesh.triangles) == n  # the caller's mesh is untouched


def test_a_small_mesh_is_embedded_whole(tmp_path):
    mesh = colored_sphere((0, 0, 0), 1.0, resolution=10)
    html = write_report(tmp_path, metrics={}, log_rows=[], mesh=mesh).read_text()
    a = _arrays(html)
    assert len(a["f"]) == len(mesh.triangles) and f"{len(mesh.triangles)} triangles" in html
