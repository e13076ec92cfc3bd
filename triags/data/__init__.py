"""Scenes in: dataset readers behind one ``Scene`` type, and ground-truth synthetic scenes.

    from triags.data import load_scene, Scene
    scene = load_scene(path, format="auto", downscale=1, eval_split=False, white_background=None)
"""

from .loader import detect_format, load_scene
from .scene import FORMATS, Scene, ViewSource

__all__ = ["load_scene", "detect_format", "Scene", "ViewSource", "FORMATS"]
