"""``report.html``: one self-contained page per run (inline SVG curves, base64 PNG images).

Sections: the metrics table, training curves (loss, PSNR, Gaussian count), a grid of views
(ground truth, render, depth, normal, error), mesh snapshots, the step-time split and the
config. No network, no JavaScript, no plotting library.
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
    rows += [
        (f"PSNR ({split}, dB)", _fmt(im.get("psnr"))),
        (f"SSIM ({split})", _fmt(im.get("ssim"))),
        (
            "LPIPS",
            _fmt(im.get("lpips"))
            if im.get("lpips") is not None
            else html.escape(str(im.get("lpips_status", "n/a"))),
        ),
    ]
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
        parts.append(
            "<h2>Mesh</h2><div class='row'>"
            + "".join(f"<img src='{_png(s)}'>" for s in shots)
            + "</div>"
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
