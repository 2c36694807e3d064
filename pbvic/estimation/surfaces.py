"""Object surfaces φ(^o p) = 0 in the object frame (MATH.md §3.2, §4.2).

Each surface gives φ, ∇φ, ∇²φ, the outward unit normal ``^o n = ∇φ/‖∇φ‖``, the curvature term
``^o N = (I − nnᵀ)∇²φ/‖∇φ‖`` (so that ``d(^o n) = ^o N d(^o p)``), the first-order signed distance
``φ/‖∇φ‖`` and the point under the tool (projection along the normal onto the surface; exact for the
plane and the sphere). All arguments are object-frame 3-vectors.

Public methods validate their argument; the ``_``-prefixed methods are unchecked and used by the estimator.
"""

from __future__ import annotations

import math

import numpy as np

from pbvic.spatial import as_vector

__all__ = ["Surface", "Plane", "Sphere", "Ellipsoid"]

_I3 = np.eye(3)


class Surface:
    """Interface. Subclasses implement ``_phi``, ``_grad``, ``_hess``; the rest follows."""

    #: True if ^o N ≡ 0 (lets the estimator skip terms)
    flat: bool = False

    # --- kernels to implement ---------------------------------------------------------------------------
    def _phi(self, p: np.ndarray) -> float:
        raise NotImplementedError

    def _grad(self, p: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _hess(self, p: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    # --- derived kernels ------------------------------------------------------------------------------
    def _normal(self, p: np.ndarray) -> np.ndarray:
        g = self._grad(p)
        return g / math.sqrt(float(g @ g))

    def _normal_and_N(self, p: np.ndarray):
        g = self._grad(p)
        ng = math.sqrt(float(g @ g))
        n = g / ng
        if self.flat:
            return n, np.zeros((3, 3))
        return n, (_I3 - np.outer(n, n)) @ self._hess(p) / ng

    def _signed_distance(self, p: np.ndarray) -> float:
        g = self._grad(p)
        return self._phi(p) / math.sqrt(float(g @ g))

    def _project(self, p: np.ndarray) -> np.ndarray:
        # Newton steps along the gradient; exact in one step for a plane, overridden for the sphere.
        q = np.array(p, dtype=float)
        for _ in range(20):
            g = self._grad(q)
            step = self._phi(q) / float(g @ g)
            q = q - step * g
            if abs(step) * math.sqrt(float(g @ g)) < 1e-13:
                break
        return q

    # --- checked public API ---------------------------------------------------------------------------
    def phi(self, p_o) -> float:
        return float(self._phi(as_vector(p_o, 3, "phi p_o")))

    def gradient(self, p_o) -> np.ndarray:
        return self._grad(as_vector(p_o, 3, "gradient p_o")).copy()

    def hessian(self, p_o) -> np.ndarray:
        return np.array(self._hess(as_vector(p_o, 3, "hessian p_o")), dtype=float)

    def normal(self, p_o) -> np.ndarray:
        """Outward unit normal ``^o n = ∇φ/‖∇φ‖``."""
        return self._normal(self._checked(p_o, "normal p_o"))

    def curvature(self, p_o) -> np.ndarray:
        """``^o N = (I − nnᵀ)∇²φ/‖∇φ‖`` (3×3)."""
        return self._normal_and_N(self._checked(p_o, "curvature p_o"))[1]

    def signed_distance(self, p_o) -> float:
        """First-order signed distance ``φ/‖∇φ‖`` (exact for plane and sphere)."""
        return float(self._signed_distance(self._checked(p_o, "signed_distance p_o")))

    def project(self, p_o) -> np.ndarray:
        """The point of the surface under ``p_o`` (along the normal)."""
        return self._project(self._checked(p_o, "project p_o"))

    def _checked(self, p_o, name: str) -> np.ndarray:
        p = as_vector(p_o, 3, name)
        g = self._grad(p)
        if not float(g @ g) > 1e-24:
            raise ValueError(f"{name}: the surface normal is undefined at {p.tolist()} (∇φ = 0)")
        return p


class Plane(Surface):
    """``φ = e₃ᵀ ^o p``: the plane z_o = 0 with outward normal +z_o."""

    flat = True
    _e3 = np.array([0.0, 0.0, 1.0])

    def _phi(self, p):
        return p[2]

    def _grad(self, p):
        return self._e3.copy()

    def _hess(self, p):
        return np.zeros((3, 3))

    def _normal(self, p):
        return self._e3.copy()

    _Z33 = np.zeros((3, 3))
    _Z33.setflags(write=False)

    def _normal_and_N(self, p):
        return self._e3.copy(), self._Z33

    def _signed_distance(self, p):
        return float(p[2])

    def _project(self, p):
        return np.array([p[0], p[1], 0.0])

    def __repr__(self):
        return "Plane()"


class Sphere(Surface):
    """Sphere of centre ``center_o`` and radius ``radius``: ``φ = ‖p − c‖ − ρ`` (exact signed distance)."""

    def __init__(self, center_o=(0.0, 0.0, 0.0), radius: float = 0.1):
        self.center_o = as_vector(center_o, 3, "Sphere center_o").copy()
        r = float(radius)
        if not (math.isfinite(r) and r > 0.0):
            raise ValueError(f"Sphere radius: expected a positive finite number, got {radius}")
        self.radius = r

    def _phi(self, p):
        d = p - self.center_o
        return math.sqrt(float(d @ d)) - self.radius

    def _grad(self, p):
        d = p - self.center_o
        r = math.sqrt(float(d @ d))
        return d / r if r > 0.0 else np.zeros(3)  # undefined at the centre; _checked rejects it

    def _hess(self, p):
        d = p - self.center_o
        r = math.sqrt(float(d @ d))
        n = d / r
        return (_I3 - np.outer(n, n)) / r

    def _normal_and_N(self, p):
        d = p - self.center_o
        r = math.sqrt(float(d @ d))
        n = d / r
        return n, (_I3 - np.outer(n, n)) / r

    def _signed_distance(self, p):
        return self._phi(p)

    def _project(self, p):
        d = p - self.center_o
        return self.center_o + d * (self.radius / math.sqrt(float(d @ d)))

    def __repr__(self):
        return f"Sphere(center_o={self.center_o.tolist()}, radius={self.radius})"


class Ellipsoid(Surface):
    """Axis-aligned ellipsoid ``(p − c)ᵀ A (p − c) = 1`` with ``A = diag(1/a², 1/b², 1/c²)``;
    ``φ = (p − c)ᵀA(p − c) − 1``, ``^o N = (I − nnᵀ)A/‖A(p − c)‖`` (MATH §3.2)."""

    def __init__(self, center_o=(0.0, 0.0, 0.0), semi_axes=(0.1, 0.1, 0.1)):
        self.center_o = as_vector(center_o, 3, "Ellipsoid center_o").copy()
        ax = as_vector(semi_axes, 3, "Ellipsoid semi_axes")
        if np.any(ax <= 0):
            raise ValueError(f"Ellipsoid semi_axes: expected positive values, got {ax.tolist()}")
        self.semi_axes = ax.copy()
        self._a = 1.0 / ax**2

    def _phi(self, p):
        d = p - self.center_o
        return float(d @ (self._a * d)) - 1.0

    def _grad(self, p):
        return 2.0 * self._a * (p - self.center_o)

    def _hess(self, p):
        return np.diag(2.0 * self._a)

    def __repr__(self):
        return f"Ellipsoid(center_o={self.center_o.tolist()}, semi_axes={self.semi_axes.tolist()})"
