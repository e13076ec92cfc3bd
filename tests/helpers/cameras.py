"""The tests' cameras, one helper per meaning.

``ring_pose`` gives the rasterizer tests a bare ``(viewmat, K)``; ``camera_at`` and
``ring_cameras`` give ``triags.cameras.Camera`` objects for the loss and evaluation tests;
``sphere_cameras`` places views at random on a sphere for the training and TSDF tests.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from triags.cameras import Camera, look_at


def ring_pose(
    pose=0,
    width=64,
    height=48,
    dtype=torch.float32,
    fx=None,
    cx_off=0.0,
    cy_off=0.0,
    dist=3.0,
    skew=0.0,
):
    """``(viewmat, K)`` of view ``pose`` on a rising ring around the origin, with an off-centre
    principal point: each pose sees the scene from another side and height."""
    ang = 0.9 * pose
    eye = [dist * math.sin(ang), -dist * math.cos(ang), 0.6 + 0.3 * pose]
    vm = look_at(eye, [0.05 * pose, 0.0, 0.0]).to(dtype)
    fx = fx or 1.1 * width
    K = torch.tensor(
        [[fx, skew, width / 2 + cx_off], [0.0, 1.05 * fx, height / 2 + cy_off], [0.0, 0.0, 1.0]],
        dtype=dtype,
    )
    return vm, K


def camera_at(
    eye, target=(0.0, 0.0, 0.0), width=64, height=48, f=70.0, uid=0, name=None, offset=(0.3, -0.2)
):
    """A float64 ``Camera`` at ``eye`` looking at ``target`` (z up), focal ``f`` pixels, the
    principal point ``offset`` pixels off the image centre (off-centre by default, so that the
    +0.5 / cx handling is exercised)."""
    K = torch.tensor(
        [[f, 0.0, width / 2 + offset[0]], [0.0, f, height / 2 + offset[1]], [0.0, 0.0, 1.0]],
        dtype=torch.float64,
    )
    return Camera(
        K=K,
        viewmat=look_at(eye, target, up=(0.0, 0.0, 1.0)),
        width=width,
        height=height,
        uid=uid,
        name=name or f"v{uid}",
    )


def ring_cameras(n=9, radius=3.0, elev=2.0, spread_deg=40.0, name="v{}", **kw):
    """``n`` cameras at height ``elev`` on a circle of ``radius`` around the z axis, each made by
    ``camera_at(eye, uid=i, name=name.format(i), **kw)`` (so facing the origin by default).

    ``spread_deg`` < 360: an arc centred on +x, both ends included, neighbours
    ``spread_deg / (n - 1)`` degrees apart (multi-view pairs with a known baseline);
    ``spread_deg=360``: the whole circle, ``360 / n`` apart (an object seen from all round).
    """
    cams = []
    for i in range(n):
        if spread_deg >= 360:
            a = 2 * math.pi * i / n
        else:
            a = math.radians(-spread_deg / 2 + spread_deg * i / max(n - 1, 1))
        eye = (radius * math.cos(a), radius * math.sin(a), elev)
        cams.append(camera_at(eye, uid=i, name=name.format(i), **kw))
    return cams


def sphere_cameras(rng, n=8, dist=2.5, width=40, height=30, f=40.0, offset=(0.0, 0.0)):
    """``n`` cameras at distance ``dist`` from the origin in directions drawn from ``rng`` (a
    ``np.random.Generator``, advanced by ``n`` draws), looking at the origin."""
    cams = []
    for i in range(n):
        e = rng.normal(size=3)
        e = e / np.linalg.norm(e) * dist
        K = [[f, 0, width / 2 + offset[0]], [0, f, height / 2 + offset[1]], [0, 0, 1]]
        cams.append(Camera(K, look_at(e, [0, 0, 0]), width, height, name=f"v{i}", uid=i))
    return cams
