"""Neighbour views for the multi-view losses (PGSR's rule, with scene-relative distances).

For each view, the nearest views by camera-centre distance (ties broken by optical-axis angle)
among those whose optical axis is within ``max_angle_deg`` and whose centre lies between
``min_dist_rel * extent`` and ``max_dist_rel * extent`` away. PGSR uses absolute 0.01 and 1.5 world
units; with the 3DGS camera extent of a DTU-normalised scene (about 2.5-3) the relative defaults
below give about the same window while staying meaningful for scenes in other units.
"""

from __future__ import annotations

import json
import os

import numpy as np
import torch

from triags.errors import ConfigError, DatasetError
from triags.outputs import write_json

__all__ = ["select_neighbors", "save_neighbors", "load_neighbors"]


def select_neighbors(
    cameras,
    extent: float,
    k: int = 12,
    max_angle_deg: float = 30.0,
    min_dist_rel: float = 0.004,
    max_dist_rel: float = 0.6,
) -> list[list[int]]:
    """Indices (into ``cameras``) of up to ``k`` neighbours per view, nearest first.

    Args:
        cameras: sequence of :class:`triags.cameras.Camera` (the training views).
        extent: scene scale in world units (the trainer's camera extent); must be > 0.
    Returns:
        ``neighbors[i]``: list of camera indices, possibly empty.
    """
    if not extent > 0:
        raise ConfigError(f"select_neighbors: scene extent must be positive, got {extent}")
    if k < 1:
        raise ConfigError(f"select_neighbors: k must be >= 1, got {k}")
    if len(cameras) == 0:
        return []
    V = torch.stack([c.viewmat.double().cpu() for c in cameras])
    R = V[:, :3, :3]
    centers = -(R.transpose(1, 2) @ V[:, :3, 3:])[..., 0]
    axes = torch.nn.functional.normalize(R[:, 2], dim=-1)
    dist = torch.cdist(centers, centers).numpy()
    cosang = (axes @ axes.T).clamp(-1.0, 1.0).numpy()
    angle = np.degrees(np.arccos(cosang))
    lo, hi = min_dist_rel * extent, max_dist_rel * extent
    out = []
    for i in range(len(cameras)):
        order = np.lexsort((angle[i], dist[i]))  # by distance, then angle
        keep = [
            int(j) for j in order if j != i and angle[i, j] < max_angle_deg and lo < dist[i, j] < hi
        ]
        out.append(keep[:k])
    return out


def save_neighbors(path: str, neighbors: list[list[int]], cameras) -> None:
    """Write the neighbour lists as JSON, by index and by image name (for humans)."""
    names = [c.name or str(i) for i, c in enumerate(cameras)]
    data = {
        "names": names,
        "neighbors": neighbors,
        "by_name": {names[i]: [names[j] for j in nb] for i, nb in enumerate(neighbors)},
    }
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    write_json(path, data, "neighbour lists", indent=1)


def load_neighbors(path: str, cameras) -> list[list[int]]:
    """Read lists written by :func:`save_neighbors`; checks they belong to these cameras."""
    try:
        with open(path) as f:
            data = json.load(f)
        names, nbs = data["names"], data["neighbors"]
    except FileNotFoundError:
        raise DatasetError(f"{path}: neighbour file not found") from None
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise DatasetError(f"{path}: not a triags neighbour file ({e})") from None
    want = [c.name or str(i) for i, c in enumerate(cameras)]
    if names != want:
        raise DatasetError(
            f"{path}: neighbour lists were computed for different views ({len(names)} vs {len(want)})"
        )
    if any(not (0 <= j < len(want)) for nb in nbs for j in nb):
        raise DatasetError(f"{path}: neighbour index out of range")
    return [list(map(int, nb)) for nb in nbs]
