"""Masks of COLMAP-layout scenes: the masks/ folder found by itself, its naming conventions,
inversion, missing masks, and what each ``mask_mode`` makes of them in training."""

import types
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from triags.cameras import look_at
from triags.data import load_scene
from triags.data.colmap import write_colmap_text
from triags.errors import ConfigError, DatasetError
from triags.train.config import TrainConfig, build_config, resolve_mask_mode
from triags.train.trainer import Trainer

W, H = 64, 48


def _mask_array(i):
    """View i's object mask: a disc whose centre moves with i."""
    v, u = np.mgrid[0:H, 0:W]
    return (u - (28 + 2 * i)) ** 2 + (v - 22) ** 2 < 15**2


def _scene(root, ext=".png", convention="same", folder="masks", n=3, mask_values=(0, 255)):
    """n views of a W x H noise image (``im<i><ext>``) looking at the origin, with masks in
    ``root/folder`` named by ``convention`` ("same", "name.png", "stem.png", None: no masks)."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "images").mkdir(exist_ok=True)
    rng = np.random.default_rng(0)
    views = []
    for i in range(n):
        name = f"im{i:02d}{ext}"
        Image.fromarray((rng.random((H, W, 3)) * 255).astype(np.uint8)).save(root / "images" / name)
        views.append((name, look_at([2 * np.cos(i), 2 * np.sin(i), 1.0], [0, 0, 0]).numpy()))
        if convention is None:
            continue
        mname = {"same": name, "name.png": name + ".png", "stem.png": f"im{i:02d}.png"}[convention]
        (root / folder).mkdir(exist_ok=True)
        m = np.where(_mask_array(i), mask_values[1], mask_values[0]).astype(np.uint8)
        Image.fromarray(m).save(root / folder / mname)
    pts = rng.uniform(-0.3, 0.3, (40, 3))
    tracks = [[(0, np.array([W / 2, H / 2])), (1, np.array([W / 2, H / 2]))]] * len(pts)
    write_colmap_text(
        root / "sparse" / "0",
        ("PINHOLE", W, H, [60.0, 60.0, W / 2, H / 2]),
        views,
        pts,
        np.full((len(pts), 3), 0.5),
        tracks,
    )
    return root


@pytest.mark.parametrize(
    "ext, convention, folder",
    [
        (".png", "same", "masks"),
        (".jpg", "name.png", "masks"),  # COLMAP's own image.jpg.png
        (".jpg", "stem.png", "masks"),
        (".png", "same", "mask"),
    ],
)
def test_masks_folder_is_found_with_each_naming(tmp_path, ext, convention, folder):
    s = load_scene(_scene(tmp_path / "s", ext, convention, folder))
    assert s.format == "colmap" and s.has_masks()
    for i, cam in enumerate(sorted(s.train_cameras, key=lambda c: c.name)):
        assert Path(cam.mask_path).parent == tmp_path / "s" / folder
        np.testing.assert_array_equal(s.mask(cam).numpy(), _mask_array(i))


def test_any_nonzero_value_is_the_object(tmp_path):
    # label masks (0/1 in 8 bits) are object where non-zero, as COLMAP reads them
    s = load_scene(_scene(tmp_path / "s", mask_values=(0, 1)))
    cam = min(s.train_cameras, key=lambda c: c.name)
    np.testing.assert_array_equal(s.mask(cam).numpy(), _mask_array(0))


def test_invert_masks(tmp_path):
    root = _scene(tmp_path / "s")
    s = load_scene(root, invert_masks=True)
    cam = min(s.train_cameras, key=lambda c: c.name)
    np.testing.assert_array_equal(s.mask(cam).numpy(), ~_mask_array(0))
    # at a downscale too (resized after flipping)
    s2 = load_scene(root, downscale=2, invert_masks=True)
    m = s2.mask(min(s2.train_cameras, key=lambda c: c.name)).numpy()
    assert m.shape == (H // 2, W // 2) and m[0, 0] and not m[11, 14]


def test_prepare_scene_passes_invert_masks(tmp_path):
    from triags.app.pipeline import prepare_scene

    root = _scene(tmp_path / "s")
    s = prepare_scene(root, TrainConfig(downscale=1, invert_masks=True))
    cam = min(s.train_cameras, key=lambda c: c.name)
    np.testing.assert_array_equal(s.mask(cam).numpy(), ~_mask_array(0))


def test_missing_mask_is_an_error_naming_the_image(tmp_path):
    root = _scene(tmp_path / "s")
    (root / "masks" / "im01.png").unlink()
    with pytest.raises(DatasetError, match=r"no mask for image im01\.png"):
        load_scene(root)


def test_mask_of_another_size_names_both_files(tmp_path):
    root = _scene(tmp_path / "s")
    Image.fromarray(np.zeros((10, 12), np.uint8)).save(root / "masks" / "im00.png")
    s = load_scene(root)
    cam = min(s.train_cameras, key=lambda c: c.name)
    with pytest.raises(DatasetError, match=r"im00\.png: mask is 12x10 but its image im00\.png"):
        s.mask(cam)


def test_rgba_images_without_a_mask_folder_give_alpha(tmp_path):
    root = _scene(tmp_path / "s", convention=None)
    p = root / "images" / "im00.png"
    rgba = np.concatenate(
        [np.asarray(Image.open(p)), (_mask_array(0) * 255).astype(np.uint8)[..., None]], -1
    )
    Image.fromarray(rgba).save(p)
    s = load_scene(root)
    cam = min(s.train_cameras, key=lambda c: c.name)
    np.testing.assert_array_equal(s.mask(cam).numpy(), _mask_array(0))
    assert resolve_mask_mode(TrainConfig(), s) == "mesh"  # alpha: composited already


def test_mask_mode_auto_and_validation(tmp_path):
    masked = load_scene(_scene(tmp_path / "m"))
    plain = load_scene(_scene(tmp_path / "p", convention=None))
    assert resolve_mask_mode(TrainConfig(), masked) == "background"
    assert resolve_mask_mode(TrainConfig(), plain) == "mesh"
    assert resolve_mask_mode(TrainConfig(preset="dtu"), masked) == "mesh"
    dtu_like = types.SimpleNamespace(format="dtu", sources=masked.sources)
    assert resolve_mask_mode(TrainConfig(), dtu_like) == "mesh"
    for mode in ("background", "ignore", "mesh", "off"):
        assert resolve_mask_mode(TrainConfig(mask_mode=mode), plain) == mode
        assert build_config("3dgs", "none", overrides={"mask_mode": mode}).mask_mode == mode
    with pytest.raises(ConfigError, match="unknown mask_mode 'alpha'; choose one of auto"):
        build_config("3dgs", "none", overrides={"mask_mode": "alpha"})
    with pytest.raises(ConfigError, match="unknown mask_mode"):
        resolve_mask_mode(TrainConfig(mask_mode="nope"), masked)


def test_train_flags_reach_the_config(monkeypatch, tmp_path):
    import argparse

    from triags.app import pipeline
    from triags.app.commands import train

    seen = {}

    def fake(scene, out, **kw):
        seen.update(kw["overrides"])
        return {}

    monkeypatch.setattr(pipeline, "run_pipeline", fake)
    p = argparse.ArgumentParser()
    train.add_arguments(p)
    args = p.parse_args(["scene", "-o", str(tmp_path), "--mask-mode", "ignore", "--invert-masks"])
    train.run(args)
    assert seen["mask_mode"] == "ignore" and seen["invert_masks"] is True
    assert "--mask-mode" in p.format_help() and "--invert-masks" in p.format_help()


# -- training --------------------------------------------------------------------------------
def _trainer(scene, mode, **ov):
    cfg = build_config(
        "3dgs", "none", overrides={"mask_mode": mode, "downscale": 1, "max_init_points": 40, **ov}
    )
    return Trainer(cfg, scene, None, progress=False)


def test_background_mode_replaces_masked_pixels_by_the_background(tmp_path):
    scene = load_scene(_scene(tmp_path / "s"), white_background=True)
    cam = min(scene.train_cameras, key=lambda c: c.name)
    before = scene.image(cam).clone()
    t = _trainer(scene, "auto")
    assert t.mask_mode == "background"
    gt = t.gt_image(cam)
    m = torch.from_numpy(_mask_array(0))
    assert torch.equal(gt[~m], torch.ones_like(gt[~m]))  # the (white) background
    assert torch.equal(gt[m], before[m])
    assert torch.equal(scene.image(cam), before)  # the cached image is untouched
    # the composite is kept per view and is that view's: another view gets its own
    assert t.gt_image(cam) is gt
    other = max(scene.train_cameras, key=lambda c: c.name)
    assert other.uid != cam.uid and not torch.equal(t.gt_image(other), gt)
    # mesh / off / ignore train on the image as it is
    for mode in ("mesh", "off", "ignore"):
        assert torch.equal(_trainer(scene, mode).gt_image(cam), before)


@pytest.mark.parametrize(
    "extra", [{}, {"use_decoupled_appearance": True}, {"exposure_compensation": True}]
)
def test_ignore_mode_masked_pixels_give_no_gradient(tmp_path, extra):
    scene = load_scene(_scene(tmp_path / "s"))
    cam = min(scene.train_cameras, key=lambda c: c.name)
    t = _trainer(scene, "ignore", **extra)
    step = t.sched.sh_increase_interval + 1  # exposure is on from here
    m = torch.from_numpy(_mask_array(0))

    # the real render: its masked-out pixels get exactly zero gradient, the others do not
    r = t.render(cam)
    r.color.retain_grad()
    loss, terms = t._losses(step, cam, r)
    loss.backward()
    g = r.color.grad
    assert torch.count_nonzero(g[~m]) == 0
    assert torch.count_nonzero(g[m]) > 0.5 * g[m].numel()
    assert np.isfinite(terms["ssim"]) and terms["ssim"] <= 1 and np.isfinite(terms["psnr"])

    # numerically: changing the render outside the mask leaves the loss as it was
    img = r.color.detach().clone()

    def loss_of(x):
        with torch.no_grad():
            return float(t._losses(step, cam, types.SimpleNamespace(color=x))[0])

    noise = torch.rand(img.shape, generator=torch.Generator().manual_seed(1))
    out = (~m)[..., None].float()
    assert loss_of(img + out * noise) == pytest.approx(loss_of(img), abs=1e-7)
    assert abs(loss_of(img + (1 - out) * noise) - loss_of(img)) > 1e-3


def test_masked_losses_match_the_plain_ones_on_a_full_mask():
    from triags.losses.photometric import l1, masked_l1, masked_ssim, photometric_loss, ssim

    g = torch.Generator().manual_seed(0)
    a, b = torch.rand(20, 24, 3, generator=g), torch.rand(20, 24, 3, generator=g)
    full = torch.ones(20, 24, dtype=torch.bool)
    assert float(masked_l1(a, b, full)) == pytest.approx(float(l1(a, b)))
    assert float(masked_ssim(a, b, full)) == pytest.approx(float(ssim(a, b)), abs=1e-6)
    empty = torch.zeros_like(full)
    assert float(masked_l1(a, b, empty)) == 0.0
    assert float(masked_ssim(a, b, empty)) == pytest.approx(1.0, abs=1e-6)
    # a half mask: only the left half's error counts
    half = full.clone()
    half[:, 12:] = False
    assert float(masked_l1(a, b, half)) == pytest.approx(float(l1(a[:, :12], b[:, :12])))
    x = a.clone().requires_grad_()
    photometric_loss(x, b, mask=half).backward()
    assert torch.count_nonzero(x.grad[:, 12:]) == 0 and torch.count_nonzero(x.grad[:, :12]) > 0


def test_mip360_pre_downsampled_images_take_full_size_masks(tmp_path):
    # images_2/ holds half-size copies: masks/ (full size) is resized to them, masks_2/ wins
    root = _scene(tmp_path / "s")
    (root / "images_2").mkdir()
    for p in (root / "images").iterdir():
        Image.open(p).resize((W // 2, H // 2)).save(root / "images_2" / p.name)
    s = load_scene(root, downscale=2)
    assert s.format == "mip360"
    cam = min(s.train_cameras, key=lambda c: c.name)
    m = s.mask(cam).numpy()
    want = _mask_array(0).reshape(H // 2, 2, W // 2, 2).mean((1, 3)) > 0.5
    assert m.shape == (H // 2, W // 2) and (m != want).mean() < 0.03
    (root / "masks_2").mkdir()
    Image.fromarray(np.zeros((H // 2, W // 2), np.uint8)).save(root / "masks_2" / "im00.png")
    with pytest.raises(DatasetError, match=r"masks_2: no mask for image im01\.png"):
        load_scene(root, downscale=2)
