"""``triags render --builtin``: writes colour | depth | normal side by side."""

import imageio.v3 as iio

from triags.app.cli import main


def test_render_builtin_writes_three_panels(tmp_path, capsys):
    out = tmp_path / "b.png"
    assert (
        main(
            [
                "render",
                "--builtin",
                str(out),
                "--width",
                "64",
                "--height",
                "48",
                "--gaussians",
                "3000",
                "--backend",
                "cpu",
            ]
        )
        == 0
    )
    img = iio.imread(out)
    assert img.shape == (48, 192, 3)
    colour, depth, normal = img[:, :64], img[:, 64:128], img[:, 128:]
    assert colour.std() > 10 and depth.max() > 200 and normal.max() > 100
    assert "cpu backend" in capsys.readouterr().out


def test_render_without_source_is_a_clear_error(tmp_path, capsys):
    assert main(["render"]) == 2
    assert "--builtin" in capsys.readouterr().err
    assert main(["render", "--builtin", str(tmp_path / "no" / "x.png")]) == 2
    assert "does not exist" in capsys.readouterr().err
