import numpy as np
import pytest

from pbvic.estimation.surfaces import Ellipsoid, Plane, Sphere

SURFACES = [
    Plane(),
    Sphere([0, 0, 0], 0.1),
    Sphere([0.02, -0.01, -0.05], 0.1),
    Ellipsoid([0.01, 0.0, -0.03], [0.12, 0.08, 0.05]),
]
IDS = ["plane", "sphere0", "sphere_off", "ellipsoid"]


def _pts(rng, n=8):
    return rng.uniform(-0.15, 0.15, (n, 3))


@pytest.mark.parametrize("s", SURFACES, ids=IDS)
def test_gradient_hessian_normal_curvature_fd(s):
    rng = np.random.default_rng(3)
    h = 1e-6
    for p in _pts(rng):
        g = s.gradient(p)
        Hs = s.hessian(p)
        n = s.normal(p)
        N = s.curvature(p)
        fdg = np.array([(s.phi(p + h * e) - s.phi(p - h * e)) / (2 * h) for e in np.eye(3)])
        fdH = np.column_stack([(s.gradient(p + h * e) - s.gradient(p - h * e)) / (2 * h) for e in np.eye(3)])
        fdN = np.column_stack([(s.normal(p + h * e) - s.normal(p - h * e)) / (2 * h) for e in np.eye(3)])
        assert np.abs(fdg - g).max() <= 1e-6 * max(1.0, np.abs(g).max())
        assert np.abs(fdH - Hs).max() <= 1e-6 * max(1.0, np.abs(Hs).max())
        assert np.abs(fdN - N).max() <= 1e-6 * max(1.0, np.abs(N).max())
        assert np.linalg.norm(n) == pytest.approx(1.0)
        assert np.allclose(n, g / np.linalg.norm(g))
        assert np.abs(n @ N).max() < 1e-12  # N maps into the tangent plane


@pytest.mark.parametrize("s", SURFACES, ids=IDS)
def test_projection_and_signed_distance(s):
    rng = np.random.default_rng(4)
    for p in _pts(rng):
        q = s.project(p)
        assert abs(s.phi(q)) < 1e-10
        if not isinstance(s, Ellipsoid):
            # exact for plane and sphere: p = q + d n(q) with d the signed distance
            d = s.signed_distance(p)
            assert np.allclose(p, q + d * s.normal(q), atol=1e-12)
            assert d == pytest.approx(np.sign(s.phi(p)) * np.linalg.norm(p - q), abs=1e-12)


def test_known_values_and_validation():
    s = Sphere([0, 0, -0.05], 0.1)
    assert np.allclose(s.normal([0, 0, 0.05]), [0, 0, 1])
    assert np.allclose(s.curvature([0, 0, 0.05]), np.diag([10.0, 10.0, 0.0]))
    assert np.allclose(Plane().curvature([1, 2, 3]), 0)
    with pytest.raises(ValueError):
        s.normal([0, 0, -0.05])  # the centre: normal undefined
    with pytest.raises(ValueError):
        Plane().phi([0, 0])
    with pytest.raises(ValueError):
        Sphere([0, 0, 0], -1)
    with pytest.raises(ValueError):
        Plane().normal([np.nan, 0, 0])
