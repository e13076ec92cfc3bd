"""Editing copies of the synthetic dataset folders (the session fixtures stay read-only)."""

import shutil


def copy_scene(src, dst, drop=()):
    """Copy the scene folder ``src`` to ``dst`` without its large ``normal`` and ``depth``
    folders, then remove the files and folders named in ``drop``; returns ``dst``."""
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("normal", "depth"))
    for name in drop:
        p = dst / name
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink()
    return dst
