"""Image metrics on the test split: PSNR, SSIM and (when its weights are on disk) LPIPS.

* PSNR: ``-10 log10(MSE)`` per image on [0, 1] RGB, over all channels and pixels.
* SSIM: the 3DGS definition (11x11 Gaussian window, sigma 1.5, C1 = 0.01^2, C2 = 0.03^2, mean
  over channels and pixels), computed with scikit-image's ``structural_similarity`` with
  ``gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1``.
* LPIPS (VGG): a PyTorch re-implementation of the LPIPS network that loads weights from local
  files only and is never downloaded at run time. It needs two files:

  - the ImageNet VGG-16 backbone in torchvision's state-dict layout (``features.<i>.weight``),
    usually ``vgg16-397923af.pth``;
  - the LPIPS v0.1 linear heads ``vgg.pth`` (``lin<k>.model.1.weight``), as shipped in the
    ``lpips`` wheel under ``lpips/weights/v0.1/``.

  They are looked up, in order, in ``$TRIAGS_LPIPS_WEIGHTS`` (a folder holding both files), the
  installed ``lpips`` package plus the torch hub cache (``$TORCH_HOME/hub/checkpoints``, default
  ``~/.cache/torch/hub/checkpoints``). If either is missing, LPIPS is reported as unavailable
  with the reason; an untrained backbone is never substituted.

  The convention is explicit: ``"3dgs"`` feeds [0, 1] images unchanged, as 3DGS / 2DGS / GOF /
  RaDe-GS / PGSR do (the 3DGS code calls the VGG LPIPS on [0, 1] images); ``"lpips"`` rescales to [-1, 1] first, as
  the LPIPS authors intend. Numbers from the two are not comparable, so outputs always name it.
"""

from __future__ import annotations

import glob
import os

import numpy as np
import torch
from skimage.metrics import structural_similarity

from ..errors import DatasetError

__all__ = [
    "psnr",
    "ssim",
    "read_image",
    "find_lpips_weights",
    "LPIPSVGG",
    "load_lpips",
    "score_image_dirs",
]

LPIPS_ENV = "TRIAGS_LPIPS_WEIGHTS"
_VGG_CONVS = [
    (3, 64),
    (64, 64),
    "M",
    (64, 128),
    (128, 128),
    "M",
    (128, 256),
    (256, 256),
    (256, 256),
    "M",
    (256, 512),
    (512, 512),
    (512, 512),
    "M",
    (512, 512),
    (512, 512),
    (512, 512),
]
_LPIPS_TAPS = (3, 8, 15, 22, 29)  # torchvision feature indices of relu1_2 ... relu5_3
_LPIPS_CHANNELS = (64, 128, 256, 512, 512)


def psnr(img: np.ndarray, gt: np.ndarray) -> float:
    """PSNR in dB of two (H, W, C) float images in [0, 1]."""
    mse = float(np.mean((np.asarray(img, np.float64) - np.asarray(gt, np.float64)) ** 2))
    return float("inf") if mse == 0 else -10.0 * np.log10(mse)


def ssim(img: np.ndarray, gt: np.ndarray) -> float:
    """SSIM of two (H, W, C) float images in [0, 1] with the 3DGS window (11x11, sigma 1.5)."""
    return float(
        structural_similarity(
            np.asarray(img, np.float64),
            np.asarray(gt, np.float64),
            gaussian_weights=True,
            sigma=1.5,
            use_sample_covariance=False,
            data_range=1.0,
            channel_axis=-1,
        )
    )


def read_image(path: str) -> np.ndarray:
    """An image file as (H, W, 3) float64 in [0, 1]; an alpha channel is dropped."""
    import imageio.v3 as iio

    try:
        a = iio.imread(path)
    except Exception as e:  # imageio raises many types for unreadable files
        raise DatasetError(f"{path}: cannot read image ({e})") from e
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=-1)
    scale = 65535.0 if a.dtype == np.uint16 else 255.0 if a.dtype == np.uint8 else 1.0
    return a[..., :3].astype(np.float64) / scale


# -- LPIPS -------------------------------------------------------------------------------------
def find_lpips_weights() -> tuple[str | None, str | None, str]:
    """Locate the VGG backbone and LPIPS linear heads on disk.

    Returns ``(backbone_path, heads_path, reason)``; a path is None when not found and ``reason``
    then says what is missing and where it was looked for.
    """
    looked = []
    env = os.environ.get(LPIPS_ENV)
    if env:
        looked.append(f"${LPIPS_ENV}={env}")
        bb = sorted(glob.glob(os.path.join(env, "vgg16*.pth")))
        heads = os.path.join(env, "vgg.pth")
        if bb and os.path.isfile(heads):
            return bb[0], heads, "ok"
    heads = None
    try:
        import importlib.util

        spec = importlib.util.find_spec("lpips")
        if spec and spec.origin:
            cand = os.path.join(os.path.dirname(spec.origin), "weights", "v0.1", "vgg.pth")
            heads = cand if os.path.isfile(cand) else None
    except (ImportError, ValueError):
        heads = None
    looked.append("the lpips package (weights/v0.1/vgg.pth): " + ("found" if heads else "absent"))
    hub = os.path.join(
        os.environ.get("TORCH_HOME", os.path.expanduser("~/.cache/torch")), "hub", "checkpoints"
    )
    bb = sorted(glob.glob(os.path.join(hub, "vgg16*.pth")))
    looked.append(f"{hub}/vgg16*.pth: " + ("found" if bb else "absent"))
    if heads and bb:
        return bb[0], heads, "ok"
    return None, None, "no weights on disk (looked in " + "; ".join(looked) + ")"


class LPIPSVGG(torch.nn.Module):
    """LPIPS with a VGG-16 backbone: per-layer unit-normalised feature differences, weighted by
    the linear heads, averaged over space and summed over the five layers.

    Input: two (B, 3, H, W) tensors in [0, 1]. Output: (B,) distances.
    """

    def __init__(self, convention: str = "3dgs"):
        super().__init__()
        if convention not in ("3dgs", "lpips"):
            raise ValueError(f"LPIPS convention must be '3dgs' or 'lpips', got {convention!r}")
        self.convention = convention
        layers: list[torch.nn.Module] = []
        for c in _VGG_CONVS:
            if c == "M":
                layers.append(torch.nn.MaxPool2d(2, 2))
            else:
                layers += [torch.nn.Conv2d(c[0], c[1], 3, padding=1), torch.nn.ReLU(inplace=False)]
        self.features = torch.nn.Sequential(*layers)
        self.lins = torch.nn.ModuleList(
            torch.nn.Conv2d(c, 1, 1, bias=False) for c in _LPIPS_CHANNELS
        )
        # LPIPS "scaling layer": the ImageNet statistics expressed for inputs in [-1, 1]
        self.register_buffer("shift", torch.tensor([-0.030, -0.088, -0.188]).view(1, 3, 1, 1))
        self.register_buffer("scale", torch.tensor([0.458, 0.448, 0.450]).view(1, 3, 1, 1))

    def _taps(self, x):
        out = []
        for i, layer in enumerate(self.features):
            x = layer(x)
            if i in _LPIPS_TAPS:
                out.append(x / (x.pow(2).sum(1, keepdim=True).sqrt() + 1e-10))
            if i == _LPIPS_TAPS[-1]:
                break
        return out

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        if self.convention == "lpips":
            x, y = 2 * x - 1, 2 * y - 1
        x = (x - self.shift) / self.scale
        y = (y - self.shift) / self.scale
        total = 0.0
        for fx, fy, lin in zip(self._taps(x), self._taps(y), self.lins):
            total = total + lin((fx - fy) ** 2).mean(dim=(2, 3))
        return total[:, 0]

    def load_weights(self, backbone: dict, heads: dict) -> None:
        """Load a torchvision VGG-16 state dict and LPIPS linear-head state dict (strict)."""
        feats = {k[len("features.") :]: v for k, v in backbone.items() if k.startswith("features.")}
        self.features.load_state_dict(feats, strict=True)
        lin = {}
        for k, v in heads.items():
            # "lin<k>.model.1.weight" in the lpips files
            idx = int(k.split(".")[0].replace("lin", ""))
            lin[f"{idx}.weight"] = v
        self.lins.load_state_dict(lin, strict=True)


def load_lpips(convention: str = "3dgs", device: str = "cpu"):
    """``(model, reason)``: the LPIPS-VGG network from local weights, or ``(None, reason)``."""
    bb, heads, reason = find_lpips_weights()
    if bb is None:
        return None, reason
    try:
        model = LPIPSVGG(convention)
        model.load_weights(
            torch.load(bb, map_location="cpu", weights_only=True),
            torch.load(heads, map_location="cpu", weights_only=True),
        )
    except Exception as e:  # a wrong or truncated file: say which, never fall back silently
        return None, f"could not load LPIPS weights ({bb}, {heads}): {e}"
    return model.eval().to(device), f"vgg, convention {convention}, weights {bb} + {heads}"


def score_image_dirs(
    render_dir: str,
    gt_dir: str,
    *,
    lpips: str | None = "3dgs",
    device: str = "cpu",
) -> dict:
    """Score every ``render_dir/<name>.png`` against ``gt_dir/<name>.png``.

    Args:
        lpips: LPIPS convention ("3dgs" or "lpips"), or None to skip it.
    Returns:
        dict with ``psnr``, ``ssim``, ``lpips`` (None if unavailable), ``lpips_status``,
        ``n_images`` and ``per_view`` {name: {psnr, ssim, lpips}}.
    """
    renders = sorted(glob.glob(os.path.join(render_dir, "*.png")))
    if not renders:
        raise DatasetError(f"{render_dir}: no test renders (*.png) to score")
    model, status = (None, "not requested") if lpips is None else load_lpips(lpips, device)
    per_view = {}
    for r in renders:
        name = os.path.splitext(os.path.basename(r))[0]
        g = os.path.join(gt_dir, os.path.basename(r))
        if not os.path.isfile(g):
            raise DatasetError(f"{g}: ground-truth image for render {r} is missing")
        img, gt = read_image(r), read_image(g)
        if img.shape != gt.shape:
            raise DatasetError(
                f"{r}: size {img.shape[:2]} differs from its ground truth {g} {gt.shape[:2]}"
            )
        row = {"psnr": psnr(img, gt), "ssim": ssim(img, gt), "lpips": None}
        if model is not None:
            to_t = lambda a: torch.from_numpy(a).float().permute(2, 0, 1)[None].to(device)  # noqa
            with torch.no_grad():
                row["lpips"] = float(model(to_t(img), to_t(gt))[0])
        per_view[name] = row
    mean = lambda k: float(np.mean([v[k] for v in per_view.values()]))  # noqa: E731
    return {
        "psnr": mean("psnr"),
        "ssim": mean("ssim"),
        "lpips": mean("lpips") if model is not None else None,
        "lpips_status": status if model is not None else f"n/a: {status}",
        "n_images": len(per_view),
        "per_view": per_view,
    }
