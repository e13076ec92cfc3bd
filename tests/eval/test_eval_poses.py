"""Similarity alignment of camera sets: by the centres and by the images."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from triags.eval.poses import map_viewmats, reprojection_similarity, umeyama

K = np.array([[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]])


def _look_at(c):
    z = -c / np.linalg.norm(c)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    V = np.eye(4)
    V[:3, :3], V[:3, 3] = R, -R @ c
    return V


def _rig(n=10, dist=2.5):
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([_look_at(dist * np.array([np.cos(t), np.sin(t), 0.6])) for t in a])


def _orbit(V, rotvec):
    """The camera turned with the world about the origin: the object stays centred."""
    Q = Rotation.from_rotvec(rotvec).as_matrix()
    W = V.copy()
    W[:3, :3] = V[:3, :3] @ Q.T
    return W


SIM = (1.3, Rotation.from_rotvec([0.2, -0.1, 0.3]).as_matrix(), np.array([0.5, -0.2, 0.1]))


def _inverse(sim):
    s, R, t = sim
    return 1 / s, R.T, -R.T @ t / s


def test_reprojection_similarity_recovers_a_known_similarity():
    rng = np.random.default_rng(0)
    ref = _rig()
    pts = rng.uniform(-0.4, 0.4, (200, 3))
    est = map_viewmats(ref, _inverse(SIM))  # the same cameras in a frame SIM carries back
    s, R, t = reprojection_similarity(est, ref, K, pts)
    assert s == pytest.approx(SIM[0], abs=1e-8)
    np.testing.assert_allclose(R, SIM[1], atol=1e-8)
    np.testing.assert_allclose(t, SIM[2], atol=1e-8)
    np.testing.assert_allclose(map_viewmats(est, (s, R, t)), ref, atol=1e-8)


def test_reprojection_similarity_is_not_misled_by_orbiting_cameras():
    """Each camera orbits the object by its own 2 degrees: the images barely change, the
    centres move by 9 cm. Centre alignment follows the centres, image alignment the images."""
    rng = np.random.default_rng(1)
    ref = _rig()
    pts = rng.uniform(-0.3, 0.3, (200, 3))
    noisy = np.stack([_orbit(V, rng.normal(0, np.radians(2), 3)) for V in ref])
    est = map_viewmats(noisy, _inverse(SIM))

    def error(sim):  # distance of the ground-truth points carried by the found similarity
        X = rng.uniform(-0.3, 0.3, (100, 3))
        inv = _inverse(SIM)
        Xe = inv[0] * X @ inv[1].T + inv[2]
        return np.abs(sim[0] * Xe @ sim[1].T + sim[2] - X).max()

    c = lambda V: -np.einsum("nji,nj->ni", V[:, :3, :3], V[:, :3, 3])  # noqa: E731
    by_centres = umeyama(c(est), c(ref))
    by_images = reprojection_similarity(est, ref, K, pts)
    print(f"object error: centres {error(by_centres):.4f}, images {error(by_images):.4f}")
    assert error(by_images) < error(by_centres) / 3


def test_reprojection_similarity_names_bad_shapes():
    with pytest.raises(ValueError, match="pose stacks"):
        reprojection_similarity(np.eye(4)[None], np.eye(4)[None], K, np.zeros((5, 3)))
    with pytest.raises(ValueError, match="points"):
        reprojection_similarity(_rig(), _rig(), K, np.zeros((5, 2)))
