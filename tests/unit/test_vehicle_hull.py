"""The vehicle's convex hull (own enumeration, no Qhull at start-up) against scipy's Qhull."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from companion.core.vehicle import hull_from_vertices

VEHICLES = Path(__file__).resolve().parents[2] / "configs" / "vehicles"


def _qhull_faces(v: np.ndarray) -> np.ndarray:
    faces: list[np.ndarray] = []
    for eq in ConvexHull(v).equations:
        if not any(np.allclose(eq, f, atol=1e-7) for f in faces):
            faces.append(eq)
    return np.array(faces)


@pytest.mark.parametrize("name", ["paper-quad", "hummingbird", "hexa-x", "x500-3kg"])
def test_hull_is_qhulls(name: str) -> None:
    v = np.array(tomllib.loads((VEHICLES / f"{name}.toml").read_text())["hull"]["vertices_b_m"], dtype=float)
    hull = hull_from_vertices(v)
    mine = np.column_stack([hull.A, -hull.b])
    q = _qhull_faces(v)
    assert mine.shape == q.shape
    for f in q:  # the same planes (in another order)
        assert np.abs(mine - f).max(axis=1).min() < 1e-12
    np.testing.assert_array_equal(hull.vertices_b, v[ConvexHull(v).vertices])


def test_random_point_clouds_match_qhull() -> None:
    rng = np.random.default_rng(7)
    for _ in range(20):
        v = rng.normal(0.0, 0.3, (int(rng.integers(4, 15)), 3))
        hull = hull_from_vertices(v)
        np.testing.assert_array_equal(hull.vertices_b, v[ConvexHull(v).vertices])
        assert hull.n_faces == _qhull_faces(v).shape[0]


def test_flat_and_short_sets_are_refused() -> None:
    with pytest.raises(ValueError):
        hull_from_vertices(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.0]]))
    with pytest.raises(ValueError):
        hull_from_vertices(np.zeros((3, 3)))
