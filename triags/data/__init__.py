"""Scenes in: dataset readers behind one ``Scene`` type, and ground-truth synthetic scenes.

    from triags.data import load_scene, Scene
    scene = load_scene(path, format="auto", downscale=1, eval_split=False, white_background=None)

Layouts (``format``; "auto" detects them from the folder, see ``detect_format``):

* ``colmap``: ``images/`` + a COLMAP model in ``sparse/0/`` or ``sparse/`` (binary or text).
* ``dtu``: 2DGS/IDR DTU: COLMAP model or ``cameras.npz``, ``mask/``; ``gt["scale_mat"]``.
* ``tnt``: COLMAP + the Tanks and Temples evaluation files (``gt["tnt_*"]``).
* ``mip360``: COLMAP + ``images_2|4|8/`` used for downscale 2/4/8.
* ``blender``: ``transforms_{train,val,test}.json`` + RGBA images (white background default).
* ``nerfstudio``: ``transforms.json`` (nerfstudio, Polycam, Record3D exports).

``triags.data.synthetic.make_scene`` writes scenes with exact ground truth in the dtu (COLMAP +
DTU files) and blender layouts; every reader picks up their ``meta.json`` into ``scene.gt``.
"""

from .loader import detect_format, load_scene
from .scene import FORMATS, Scene, ViewSource

__all__ = ["load_scene", "detect_format", "Scene", "ViewSource", "FORMATS"]
