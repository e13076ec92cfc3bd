import os

import imageio.v3 as iio
import numpy as np
import pytest
import torch
from scipy.ndimage import gaussian_filter
from skimage.metrics import structural_similarity

from triags.errors import DatasetError
from triags.eval import images


def _pair(seed=0, H=48, W=64):
    rng = np.random.default_rng(seed)
    gt = gaussian_filter(rng.random((H, W, 3)), (2, 2, 0))
    img = np.clip(gt + 0.05 * rng.standard_normal(gt.shape), 0, 1)
    return img, gt


def test_psnr_known_value():
    gt = np.zeros((4, 4, 3))
    img = np.full((4, 4, 3), 0.1)  # MSE = 0.01 -> 20 dB
    assert images.psnr(img, gt) == pytest.approx(20.0)
    assert images.psnr(gt, gt) == float("inf")


def test_ssim_is_the_gaussian_11x11_sigma_1_5_definition():
    img, gt = _pair()

    # independent SSIM: Gaussian sigma 1.5 truncated at 3.5 sigma (11 taps), population
    # statistics, C1 = 0.01^2, C2 = 0.03^2, mean over the interior (skimage crops 5 px)
    def filt(a):
        return gaussian_filter(a, 1.5, truncate=3.5)

    vals = []
    for c in range(3):
        x, y = img[..., c], gt[..., c]
        mx, my = filt(x), filt(y)
        vx = filt(x * x) - mx * mx
        vy = filt(y * y) - my * my
        cxy = filt(x * y) - mx * my
        C1, C2 = 0.01**2, 0.03**2
        s = ((2 * mx * my + C1) * (2 * cxy + C2)) / ((mx**2 + my**2 + C1) * (vx + vy + C2))
        vals.append(s[5:-5, 5:-5].mean())
    assert images.ssim(img, gt) == pytest.approx(np.mean(vals), abs=1e-6)
    # and it is not scikit-image's default (7x7 uniform window, sample covariance)
    default = structural_similarity(img, gt, data_range=1.0, channel_axis=-1)
    assert abs(images.ssim(img, gt) - default) > 1e-3
    assert images.ssim(gt, gt) == pytest.approx(1.0)


def _write_dirs(tmp_path, n=2):
    rd, gd = tmp_path / "renders" / "test", tmp_path / "renders" / "test_gt"
    rd.mkdir(parents=True)
    gd.mkdir(parents=True)
    for i in range(n):
        img, gt = _pair(i)
        iio.imwrite(rd / f"v{i}.png", (img * 255).round().astype(np.uint8))
        iio.imwrite(gd / f"v{i}.png", (gt * 255).round().astype(np.uint8))
    return str(rd), str(gd)


def test_lpips_unavailable_is_reported_not_substituted(tmp_path, monkeypatch):
    monkeypatch.setenv(images.LPIPS_ENV, str(tmp_path / "empty"))
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch_home"))
    rd, gd = _write_dirs(tmp_path)
    r = images.score_image_dirs(rd, gd)
    assert r["lpips"] is None
    assert r["lpips_status"].startswith("n/a: no weights on disk")
    assert r["n_images"] == 2 and 20 < r["psnr"] < 40 and 0 < r["ssim"] < 1
    assert all(v["lpips"] is None for v in r["per_view"].values())


def test_lpips_from_local_weights(tmp_path, monkeypatch):
    # weights in the torchvision / lpips layouts (random values: this tests loading and the
    # network's algebra, not the trained metric)
    torch.manual_seed(0)
    net = images.LPIPSVGG()
    wdir = tmp_path / "w"
    wdir.mkdir()
    torch.save(
        {f"features.{k}": v.half() for k, v in net.features.state_dict().items()},
        wdir / "vgg16-397923af.pth",
    )
    torch.save(
        {f"lin{i}.model.1.weight": l.weight.detach().abs() for i, l in enumerate(net.lins)},
        wdir / "vgg.pth",
    )
    monkeypatch.setenv(images.LPIPS_ENV, str(wdir))
    model, status = images.load_lpips("3dgs")
    assert model is not None and "3dgs" in status
    img, gt = _pair()
    t = lambda a: torch.from_numpy(a).float().permute(2, 0, 1)[None]  # noqa: E731
    with torch.no_grad():
        assert float(model(t(gt), t(gt))[0]) == pytest.approx(0.0, abs=1e-7)
        d = float(model(t(img), t(gt))[0])
    assert d > 0
    # a truncated file is reported, never silently replaced
    (wdir / "vgg.pth").write_bytes(b"garbage")
    model, status = images.load_lpips("3dgs")
    assert model is None and "could not load" in status


def test_missing_gt_image_names_the_file(tmp_path):
    rd, gd = _write_dirs(tmp_path)
    os.remove(os.path.join(gd, "v1.png"))
    with pytest.raises(DatasetError, match="v1.png"):
        images.score_image_dirs(rd, gd, lpips=None)
