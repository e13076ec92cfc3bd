"""``report.html``: one self-contained page per run (inline SVG curves, base64 PNG images).

Sections: the metrics table, training curves (loss, PSNR, Gaussian count), a grid of views
(ground truth, render, depth, normal, error), the mesh (an interactive 3D view and snapshots),
the step-time split and the config. No network, no plotting library, no JavaScript library:
the 3D view is a small WebGL viewer written here (:data:`_MESH_JS`), fed the mesh decimated to
at most ``MAX_VIEW_TRIANGLES`` triangles as base64 Float32 / Uint8 / Uint32 arrays; without
WebGL it shows a note and the snapshots still stand.
"""

from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path

import numpy as np

from ..outputs import write_text

__all__ = ["write_report", "colorize_depth", "colorize_normal", "colorize_error"]

MAX_VIEW_TRIANGLES = 30_000  # the report's 3D view: what a page loads in a blink

# a compact perceptual ramp (dark blue -> teal -> yellow), interpolated linearly
_RAMP = np.array(
    [
        [0.27, 0.00, 0.33],
        [0.23, 0.32, 0.55],
        [0.13, 0.57, 0.55],
        [0.37, 0.79, 0.38],
        [0.99, 0.91, 0.14],
    ]
)


def _ramp(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0, 1) * (len(_RAMP) - 1)
    i = np.minimum(t.astype(int), len(_RAMP) - 2)
    f = (t - i)[..., None]
    return _RAMP[i] * (1 - f) + _RAMP[i + 1] * f


def colorize_depth(depth: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """(H, W) depth -> (H, W, 3) in [0, 1]; near = bright; invalid pixels white."""
    d = np.asarray(depth, np.float64)
    ok = (d > 0) if valid is None else (valid & (d > 0))
    out = np.ones(d.shape + (3,))
    if ok.any():
        lo, hi = np.percentile(d[ok], [2, 98])
        out[ok] = _ramp(1 - (d[ok] - lo) / max(hi - lo, 1e-9))
    return out


def colorize_normal(normal: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) camera-space normals (facing the camera) -> RGB, invalid pixels white."""
    n = np.asarray(normal, np.float64)
    # flip y and z so an upward, camera-facing normal reads as the usual light-blue/green
    rgb = 0.5 + 0.5 * n * np.array([1.0, -1.0, -1.0])
    if valid is not None:
        rgb[~valid] = 1.0
    return np.clip(rgb, 0, 1)


def colorize_error(render: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Mean absolute colour error, 0 -> dark, >= 0.25 -> bright."""
    e = np.abs(np.asarray(render) - np.asarray(gt)).mean(-1)
    return _ramp(e / 0.25)


def _png(img: np.ndarray) -> str:
    import imageio.v2 as imageio

    a = np.asarray(img)
    if a.dtype != np.uint8:
        a = (np.clip(a, 0, 1) * 255 + 0.5).astype(np.uint8)
    buf = io.BytesIO()
    imageio.imwrite(buf, a, format="png")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _svg_curve(xs, ys, title: str, width: int = 360, height: int = 200, logy: bool = False) -> str:
    xs = np.asarray(xs, np.float64)
    ys = np.asarray(ys, np.float64)
    ok = np.isfinite(ys) & (ys > 0 if logy else True)
    xs, ys = xs[ok], ys[ok]
    if len(xs) < 2:
        return f"<div class='curve'><b>{html.escape(title)}</b><p>not enough points</p></div>"
    yv = np.log10(ys) if logy else ys
    x0, x1 = xs.min(), xs.max()
    y0, y1 = yv.min(), yv.max()
    if y1 - y0 < 1e-12:
        y0, y1 = y0 - 1, y1 + 1
    pl, pr, pt, pb = 48, 10, 22, 24
    px = pl + (xs - x0) / max(x1 - x0, 1e-12) * (width - pl - pr)
    py = pt + (1 - (yv - y0) / (y1 - y0)) * (height - pt - pb)
    pts = " ".join(f"{a:.1f},{b:.1f}" for a, b in zip(px, py))
    fmt = (lambda v: f"{10**v:.3g}") if logy else (lambda v: f"{v:.4g}")
    return (
        f"<svg class='curve' width='{width}' height='{height}' xmlns='http://www.w3.org/2000/svg'>"
        f"<text x='{pl}' y='14' font-size='12' font-weight='bold'>{html.escape(title)}</text>"
        f"<rect x='{pl}' y='{pt}' width='{width - pl - pr}' height='{height - pt - pb}' "
        f"fill='none' stroke='#ccc'/>"
        f"<polyline fill='none' stroke='#1f6fb2' stroke-width='1.5' points='{pts}'/>"
        f"<text x='2' y='{pt + 10}' font-size='10'>{fmt(y1)}</text>"
        f"<text x='2' y='{height - pb}' font-size='10'>{fmt(y0)}</text>"
        f"<text x='{pl}' y='{height - 6}' font-size='10'>{int(x0)}</text>"
        f"<text x='{width - pr - 40}' y='{height - 6}' font-size='10'>step {int(x1)}</text>"
        f"</svg>"
    )


def _fmt(v) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.4g}"
    return html.escape(str(v))


def _metric_rows(metrics: dict) -> list[tuple[str, str]]:
    rows = []
    im = metrics.get("images") or {}
    split = im.get("split", "test")
    fitted = im.get("test_poses") or {}
    rows += [
        (f"PSNR ({split}{', fitted poses' if fitted else ''}, dB)", _fmt(im.get("psnr"))),
        (f"SSIM ({split})", _fmt(im.get("ssim"))),
        (
            "LPIPS",
            _fmt(im.get("lpips"))
            if im.get("lpips") is not None
            else html.escape(str(im.get("lpips_status", "n/a"))),
        ),
    ]
    if fitted:
        rows.append(("PSNR (test, given poses, dB)", _fmt(fitted.get("psnr_given"))))
    geo = metrics.get("geometry") or {}
    if "chamfer" in geo:
        rows += [
            ("Chamfer", _fmt(geo.get("chamfer"))),
            ("accuracy", _fmt(geo.get("accuracy"))),
            ("completeness", _fmt(geo.get("completeness"))),
            (f"F1 @ {_fmt(geo.get('threshold'))}", _fmt(geo.get("f1"))),
            ("precision / recall", f"{_fmt(geo.get('precision'))} / {_fmt(geo.get('recall'))}"),
        ]
    elif geo:
        rows.append(("geometry", _fmt(geo.get("status"))))
    tr = metrics.get("train") or {}
    rows += [
        ("training time (s)", _fmt(tr.get("seconds"))),
        ("iterations / s", _fmt(tr.get("its_per_s"))),
        ("Gaussians", _fmt(tr.get("n_gaussians"))),
    ]
    mesh = metrics.get("mesh") or {}
    if mesh:
        rows += [
            ("mesh triangles", _fmt(mesh.get("triangles"))),
            ("TSDF voxel", _fmt((mesh.get("tsdf") or {}).get("voxel_size"))),
        ]
    mem = metrics.get("memory") or {}
    rows.append(("peak memory (MB)", _fmt(mem.get("peak_cuda_mb") or mem.get("peak_rss_mb"))))
    return rows


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode()


def _mesh_viewer(mesh, center, radius: float, up, max_triangles: int = MAX_VIEW_TRIANGLES) -> str:
    """The interactive 3D view: a canvas, the mesh's arrays (decimated to ``max_triangles``)
    and the viewer script."""
    import open3d as o3d

    n_full = len(mesh.triangles)
    m = mesh
    if n_full > max_triangles:
        m = mesh.simplify_quadric_decimation(target_number_of_triangles=int(max_triangles))
    m = o3d.geometry.TriangleMesh(m)  # a copy: the caller's mesh is not touched
    m.remove_unreferenced_vertices()
    v = np.asarray(m.vertices, np.float32)
    f = np.asarray(m.triangles, np.uint32)
    if m.has_vertex_colors() and len(m.vertex_colors) == len(v):
        col = (np.clip(np.asarray(m.vertex_colors), 0, 1) * 255 + 0.5).astype(np.uint8)
    else:
        col = np.full((len(v), 3), 200, np.uint8)
    data = {
        "v": _b64(v),
        "c": _b64(col),
        "f": _b64(f),
        "center": [float(x) for x in center],
        "radius": float(radius),
        "up": [float(x) for x in up],
    }
    note = (
        f"{len(f)} of {n_full} triangles (quadric decimation)"
        if len(f) < n_full
        else f"{n_full} triangles"
    )
    return (
        "<div id='mesh3d-box'><canvas id='mesh3d' width='720' height='480' "
        "style='border:1px solid #ccc;cursor:grab;touch-action:none'></canvas>"
        f"<p class='cap' id='mesh3d-note'>Drag to rotate, wheel to zoom, double-click to reset; "
        f"{note}.</p></div>"
        f"<script>var TRIAGS_MESH={json.dumps(data)};</script>"
        f"<script>{_MESH_JS}</script>"
    )


# The report's WebGL viewer: orbit camera about the mesh centre (scene 'up' kept up), headlight
# Lambert shading with vertex colours, two-sided (TSDF meshes can be open). Plain WebGL 1 (or 2)
# with GLSL ES 1.0; 32-bit indices from WebGL 2 or OES_element_index_uint.
_MESH_JS = r"""
(function () {
  var D = window.TRIAGS_MESH, cv = document.getElementById('mesh3d');
  var note = document.getElementById('mesh3d-note');
  function fail(msg) {
    cv.style.display = 'none';
    note.textContent = '3D view unavailable (' + msg + '); the snapshots below show the mesh.';
  }
  function bytes(s) {
    var b = atob(s), u = new Uint8Array(b.length);
    for (var i = 0; i < b.length; i++) u[i] = b.charCodeAt(i);
    return u.buffer;
  }
  function sub(a, b) { return [a[0] - b[0], a[1] - b[1], a[2] - b[2]]; }
  function cross(a, b) {
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
  }
  function dot(a, b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
  function unit(a) { var n = Math.sqrt(dot(a, a)) || 1; return [a[0] / n, a[1] / n, a[2] / n]; }
  function lookAt(eye, at, up) {  // column-major view matrix
    var f = unit(sub(at, eye)), s = unit(cross(f, up)), u = cross(s, f);
    return [s[0], u[0], -f[0], 0, s[1], u[1], -f[1], 0, s[2], u[2], -f[2], 0,
            -dot(s, eye), -dot(u, eye), dot(f, eye), 1];
  }
  function perspective(fovy, aspect, near, far) {
    var t = 1 / Math.tan(fovy / 2), nf = 1 / (near - far);
    return [t / aspect, 0, 0, 0, 0, t, 0, 0, 0, 0, (far + near) * nf, -1,
            0, 0, 2 * far * near * nf, 0];
  }
  try {
    var opts = {antialias: true, preserveDrawingBuffer: true};
    var gl = cv.getContext('webgl2', opts), gl2 = !!gl;
    if (!gl) gl = cv.getContext('webgl', opts) || cv.getContext('experimental-webgl', opts);
    if (!gl) { fail('this browser has no WebGL'); return; }
    var pos = new Float32Array(bytes(D.v)), col = new Uint8Array(bytes(D.c));
    var idx = new Uint32Array(bytes(D.f)), nv = pos.length / 3;
    if (!gl2 && !gl.getExtension('OES_element_index_uint')) {
      if (nv > 65535) { fail('no 32-bit indices'); return; }
      idx = new Uint16Array(idx);
    }
    // area-weighted vertex normals
    var nrm = new Float32Array(pos.length);
    for (var k = 0; k < idx.length; k += 3) {
      var a = idx[k] * 3, b = idx[k + 1] * 3, c = idx[k + 2] * 3;
      var e1 = [pos[b] - pos[a], pos[b + 1] - pos[a + 1], pos[b + 2] - pos[a + 2]];
      var e2 = [pos[c] - pos[a], pos[c + 1] - pos[a + 1], pos[c + 2] - pos[a + 2]];
      var n = cross(e1, e2);
      for (var j = 0; j < 3; j++) { nrm[a + j] += n[j]; nrm[b + j] += n[j]; nrm[c + j] += n[j]; }
    }
    function shader(type, src) {
      var s = gl.createShader(type);
      gl.shaderSource(s, src);
      gl.compileShader(s);
      if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
      return s;
    }
    var prog = gl.createProgram();
    gl.attachShader(prog, shader(gl.VERTEX_SHADER,
      'attribute vec3 p; attribute vec3 n; attribute vec3 c; uniform mat4 P; uniform mat4 V;' +
      'varying vec3 vn; varying vec3 vc;' +
      'void main() { vn = (V * vec4(n, 0.0)).xyz; vc = c; gl_Position = P * V * vec4(p, 1.0); }'));
    gl.attachShader(prog, shader(gl.FRAGMENT_SHADER,
      'precision mediump float; varying vec3 vn; varying vec3 vc;' +
      'void main() { float d = abs(normalize(vn).z);' +
      ' gl_FragColor = vec4(vc * (0.25 + 0.75 * d), 1.0); }'));
    gl.linkProgram(prog);
    if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(prog));
    gl.useProgram(prog);
    function attrib(name, data, size, type, normalized) {
      var buf = gl.createBuffer(), loc = gl.getAttribLocation(prog, name);
      gl.bindBuffer(gl.ARRAY_BUFFER, buf);
      gl.bufferData(gl.ARRAY_BUFFER, data, gl.STATIC_DRAW);
      gl.enableVertexAttribArray(loc);
      gl.vertexAttribPointer(loc, size, type, normalized, 0, 0);
    }
    attrib('p', pos, 3, gl.FLOAT, false);
    attrib('n', nrm, 3, gl.FLOAT, false);
    attrib('c', col, 3, gl.UNSIGNED_BYTE, true);
    var ib = gl.createBuffer();
    gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, ib);
    gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, idx, gl.STATIC_DRAW);
    var itype = idx instanceof Uint32Array ? gl.UNSIGNED_INT : gl.UNSIGNED_SHORT;
    var uP = gl.getUniformLocation(prog, 'P'), uV = gl.getUniformLocation(prog, 'V');
    gl.enable(gl.DEPTH_TEST);
    // orbit frame: 'up' and two directions perpendicular to it
    var up = unit(D.up), e1 = cross(up, [1, 0, 0]);
    if (dot(e1, e1) < 1e-6) e1 = cross(up, [0, 1, 0]);
    e1 = unit(e1);
    var e2 = cross(up, e1), R = D.radius || 1, C = D.center;
    var home = {az: 0.6, el: 0.45, dist: 3.2 * R}, st = {az: home.az, el: home.el, dist: home.dist};
    var queued = false;
    function draw() {
      queued = false;
      var ce = Math.cos(st.el), dir = [0, 1, 2].map(function (i) {
        return ce * (Math.cos(st.az) * e1[i] + Math.sin(st.az) * e2[i]) + Math.sin(st.el) * up[i];
      });
      var eye = [C[0] + st.dist * dir[0], C[1] + st.dist * dir[1], C[2] + st.dist * dir[2]];
      gl.viewport(0, 0, cv.width, cv.height);
      gl.clearColor(0.96, 0.96, 0.97, 1);
      gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
      var near = Math.max(st.dist - 2 * R, 0.01 * st.dist), far = st.dist + 2 * R;
      gl.uniformMatrix4fv(uP, false, perspective(0.7, cv.width / cv.height, near, far));
      gl.uniformMatrix4fv(uV, false, lookAt(eye, C, up));
      gl.drawElements(gl.TRIANGLES, idx.length, itype, 0);
    }
    function redraw() { if (!queued) { queued = true; requestAnimationFrame(draw); } }
    var drag = null;
    cv.addEventListener('pointerdown', function (e) {
      drag = [e.clientX, e.clientY]; cv.setPointerCapture(e.pointerId); cv.style.cursor = 'grabbing';
    });
    cv.addEventListener('pointerup', function () { drag = null; cv.style.cursor = 'grab'; });
    cv.addEventListener('pointermove', function (e) {
      if (!drag) return;
      st.az -= 0.01 * (e.clientX - drag[0]);
      st.el = Math.max(-1.5, Math.min(1.5, st.el + 0.01 * (e.clientY - drag[1])));
      drag = [e.clientX, e.clientY];
      redraw();
    });
    cv.addEventListener('wheel', function (e) {
      e.preventDefault();
      st.dist = Math.max(0.05 * R, Math.min(50 * R, st.dist * Math.exp(0.001 * e.deltaY)));
      redraw();
    }, {passive: false});
    cv.addEventListener('dblclick', function () {
      st.az = home.az; st.el = home.el; st.dist = home.dist; redraw();
    });
    draw();
  } catch (err) {
    fail(String(err && err.message || err));
  }
})();
"""


def write_report(
    out_dir,
    *,
    metrics: dict,
    log_rows: list[dict],
    views: dict | None = None,
    mesh=None,
    config: dict | None = None,
    cameras=None,
    center=None,
    radius: float | None = None,
    snapshot_views: int = 4,
) -> Path:
    """Write ``out_dir/report.html`` and return its path."""
    out = Path(out_dir)
    title = f"triags {metrics.get('method', '')} on {Path(str(metrics.get('scene', ''))).name}"
    parts = [
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}"
        "</title><style>body{font-family:sans-serif;margin:24px;max-width:1400px}"
        "table{border-collapse:collapse}td,th{border:1px solid #ddd;padding:4px 10px;"
        "text-align:left}img{image-rendering:pixelated;margin:2px}.row{display:flex;"
        "flex-wrap:wrap;gap:8px;align-items:flex-start}.cap{font-size:12px;color:#555}"
        "pre{background:#f6f6f6;padding:8px;overflow:auto;max-height:400px}</style></head><body>",
        f"<h1>{html.escape(title)}</h1>",
        f"<p class='cap'>{html.escape(str(metrics.get('scene', '')))} &middot; preset "
        f"{_fmt(metrics.get('preset'))} &middot; {_fmt(metrics.get('iterations'))} steps on "
        f"{_fmt(metrics.get('device'))} at {_fmt(metrics.get('resolution'))}</p>",
    ]

    parts.append("<h2>Metrics</h2><table>")
    parts += [f"<tr><th>{k}</th><td>{v}</td></tr>" for k, v in _metric_rows(metrics)]
    parts.append("</table>")
    events = (metrics.get("train") or {}).get("events") or []
    if events:
        parts.append(
            "<p><b>Training events:</b></p><ul>"
            + "".join(f"<li>{html.escape(e)}</li>" for e in events)
            + "</ul>"
        )

    if log_rows:
        steps = [r["step"] for r in log_rows]
        parts.append("<h2>Training curves</h2><div class='row'>")
        parts.append(_svg_curve(steps, [r["loss"] for r in log_rows], "loss (log)", logy=True))
        parts.append(_svg_curve(steps, [r["psnr"] for r in log_rows], "train-view PSNR (dB)"))
        parts.append(_svg_curve(steps, [r["n_gaussians"] for r in log_rows], "Gaussians"))
        if any(r.get("depth_normal") for r in log_rows):
            dn = [(r["step"], r["depth_normal"]) for r in log_rows if r.get("depth_normal")]
            parts.append(_svg_curve([a for a, _ in dn], [b for _, b in dn], "depth-normal loss"))
        parts.append("</div>")

    if views and views.get("grid"):
        parts.append(
            f"<h2>Views ({html.escape(views['split'])} split)</h2>"
            "<p class='cap'>ground truth &middot; render &middot; median depth &middot; "
            "normal &middot; |error| (0 to 0.25)</p>"
        )
        for v in views["grid"]:
            valid = v["alpha"] > 0.5
            ims = [
                v["gt"],
                v["render"],
                colorize_depth(v["depth"], valid),
                colorize_normal(v["normal"], valid),
                colorize_error(v["render"], v["gt"]),
            ]
            # small CPU-scale renders are shown enlarged (pixelated) so they can be read
            w = max(int(v["gt"].shape[1]), 240)
            parts.append(
                f"<div class='cap'>{html.escape(v['name'])}</div><div class='row'>"
                + "".join(f"<img width='{w}' src='{_png(i)}'>" for i in ims)
                + "</div>"
            )

    if mesh is not None and len(mesh.triangles) > 0:
        from ..mesh.extract import mesh_extent
        from ..mesh.snapshots import snapshots, up_from_cameras

        c, r = mesh_extent(mesh)
        up = up_from_cameras(cameras) if cameras else (0.0, 0.0, 1.0)
        shots = snapshots(mesh, c, r, n=snapshot_views, up=up)
        parts.append("<h2>Mesh</h2>" + _mesh_viewer(mesh, c, r, up))
        parts.append(
            "<div class='row'>" + "".join(f"<img src='{_png(s)}'>" for s in shots) + "</div>"
        )
    elif mesh is not None:
        parts.append("<h2>Mesh</h2><p>The mesh is empty.</p>")

    split = (metrics.get("train") or {}).get("step_time_split_s")
    if split:
        tot = sum(split.values())
        parts.append(
            "<h2>Step time</h2><table><tr><th>phase</th><th>ms / step</th><th>share</th></tr>"
        )
        parts += [
            f"<tr><td>{k}</td><td>{v * 1e3:.2f}</td><td>{100 * v / max(tot, 1e-12):.0f}%</td></tr>"
            for k, v in split.items()
        ]
        parts.append(f"<tr><th>total</th><th>{tot * 1e3:.2f}</th><th></th></tr></table>")

    if config:
        parts.append(
            "<h2>Config</h2><pre>"
            + html.escape(json.dumps(config, indent=1, sort_keys=True))
            + "</pre>"
        )
    parts.append("</body></html>")
    path = out / "report.html"
    write_text(path, "\n".join(parts), "report")
    return path
