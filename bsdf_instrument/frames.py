"""Reference frames S0..S3 (sec. 4.1) and their estimation from laser-tracker SMR positions.

A :class:`Frame` is a rigid placement of a named frame in a named parent: ``rotation`` has this
frame's X, Y, Z axes as columns, expressed in the parent, and ``origin`` is this frame's origin in
the parent (metres). A point with coordinates ``p`` in the frame is ``rotation @ p + origin`` in the
parent.

Estimation: the paper's three-point construction; a least-squares (Kabsch/Umeyama) fit of a
nominal SMR layout with its first-order orientation covariance σ²(tr M·I − M)⁻¹, whose two-point
case is the paper's rule of thumb atan(√2·A/L) (eq. 6); and a plane + circle fit giving a rotation
axis and centre (the detector block's axis, sec. 4.2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

_ORTHO_TOL = 1e-9
#: fit_frame refuses measured points whose cross-covariance with the layout has its second
#: singular value below this fraction of the first: real layouts give 0.1–1, collinear points
#: with 10 µm noise on a 0.6 m layout ~2e-5
_DEGENERATE_FIT = 1e-3


def _frozen(a: ArrayLike, shape: tuple[int, ...], what: str) -> np.ndarray:
    """A read-only float copy of ``a``, refused unless of ``shape`` and finite."""
    return _frozen_rows(a, shape, what)[0]


def _frozen_rows(a: ArrayLike, shape: tuple[int, ...], what: str) -> tuple[np.ndarray, list[Any]]:
    """:func:`_frozen` and the values as Python lists (``tolist``), finiteness tested on those:
    one conversion serves the test and :func:`_rotation_defect` (a frame is built per move)."""
    arr = np.array(a, dtype=float)
    if arr.shape != shape:
        raise ValueError(f"{what} must have shape {shape}, got {arr.shape}")
    rows = arr.tolist()
    flat = rows if arr.ndim == 1 else [v for row in rows for v in row]
    if not all(map(math.isfinite, flat)):
        raise ValueError(f"{what} must be finite, got {rows}")
    arr.setflags(write=False)
    return arr, rows


def _rotation_defect(rows: list[list[float]]) -> tuple[float, float]:
    """(max |RᵀR − I|, det R) of one finite 3×3 matrix given by its rows, in Python floats: a
    frame is built at every move, and numpy's per-call overhead is most of the cost at this
    size."""
    (a, b, c), (d, e, f), (g, h, i) = rows  # columns u = (a, d, g), v, w
    gram = (a * a + d * d + g * g - 1.0, b * b + e * e + h * h - 1.0, c * c + f * f + i * i - 1.0,
            a * b + d * e + g * h, a * c + d * f + g * i, b * c + e * f + h * i)
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    return max(map(abs, gram)), det


def _points(a: ArrayLike, what: str, minimum: int) -> np.ndarray:
    p = np.asarray(a, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < minimum:
        raise ValueError(f"{what} must have shape (N>={minimum}, 3), got {p.shape}")
    return p


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if n < 1e-12:
        raise ValueError(f"{what} is degenerate (zero length); check that the points are distinct")
    return v / n


@dataclass(frozen=True, eq=False)
class Frame:
    """A frame ``name`` placed in frame ``parent`` by a rotation (axes as columns) and an origin."""

    rotation: np.ndarray
    origin: np.ndarray
    name: str
    parent: str

    def __post_init__(self) -> None:
        R, rows = _frozen_rows(self.rotation, (3, 3), f"frame {self.name!r} rotation")
        o, _ = _frozen_rows(self.origin, (3,), f"frame {self.name!r} origin")
        defect, det = _rotation_defect(rows)
        if defect > _ORTHO_TOL or det <= 0:
            raise ValueError(
                f"frame {self.name!r} rotation is not a proper rotation (orthonormal, det +1)"
            )
        object.__setattr__(self, "rotation", R)
        object.__setattr__(self, "origin", o)

    @classmethod
    def identity(cls, name: str, parent: str) -> Frame:
        """A frame coincident with its parent."""
        return cls(np.eye(3), np.zeros(3), name, parent)

    def compose(self, child: Frame) -> Frame:
        """``child`` (expressed in this frame) re-expressed in this frame's parent."""
        if child.parent != self.name:
            raise ValueError(
                f"cannot compose: frame {child.name!r} is expressed in {child.parent!r}, "
                f"not in {self.name!r}"
            )
        return Frame(
            self.rotation @ child.rotation,
            self.rotation @ child.origin + self.origin,
            child.name,
            self.parent,
        )

    def inverse(self) -> Frame:
        """The parent expressed in this frame."""
        Rt = self.rotation.T
        return Frame(Rt, -Rt @ self.origin, self.parent, self.name)

    def relative_to(self, other: Frame) -> Frame:
        """This frame expressed in ``other``, both being given in the same parent."""
        if other.parent != self.parent:
            raise ValueError(
                f"frames {self.name!r} and {other.name!r} have different parents "
                f"({self.parent!r}, {other.parent!r})"
            )
        return other.inverse().compose(self)

    def to_parent(self, points: ArrayLike) -> np.ndarray:
        """Points ``(..., 3)`` in this frame → in the parent."""
        return np.asarray(points, float) @ self.rotation.T + self.origin

    def from_parent(self, points: ArrayLike) -> np.ndarray:
        """Points ``(..., 3)`` in the parent → in this frame."""
        return (np.asarray(points, float) - self.origin) @ self.rotation

    def vector_to_parent(self, v: ArrayLike) -> np.ndarray:
        """Directions ``(..., 3)`` in this frame → in the parent (change of basis, no origin)."""
        return np.asarray(v, float) @ self.rotation.T

    def vector_from_parent(self, v: ArrayLike) -> np.ndarray:
        """Directions ``(..., 3)`` in the parent → in this frame."""
        return np.asarray(v, float) @ self.rotation


def frame_from_three_points(
    origin_pt: ArrayLike, x_pt: ArrayLike, plane_pt: ArrayLike, name: str, parent: str
) -> Frame:
    """The paper's construction: origin at ``origin_pt``, X towards ``x_pt``,
    Z = X × (plane_pt − origin) normalised, Y = Z × X. Points are in ``parent`` (m)."""
    o = _frozen(origin_pt, (3,), "origin point")
    x = _unit(_frozen(x_pt, (3,), "x point") - o, "X axis (x_pt - origin_pt)")
    w = _frozen(plane_pt, (3,), "plane point") - o
    z = _unit(np.cross(x, w), "Z axis (the three points are collinear)")
    y = np.cross(z, x)
    return Frame(np.column_stack([x, y, z]), o, name, parent)


def _inverse_information(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigen-decomposition of (tr M·I − M): eigenvalues (0 where undetermined) and vectors."""
    info = np.trace(M) * np.eye(3) - M
    lam, vec = np.linalg.eigh(info)
    tol = 1e-12 * max(float(lam.max()), 1e-300)
    inv = np.where(lam > tol, 1.0 / np.where(lam > tol, lam, 1.0), np.inf)
    return inv, vec


def _scatter(points: np.ndarray) -> np.ndarray:
    c = points - points.mean(axis=0)
    return c.T @ c


def frame_orientation_sigma(nominal: ArrayLike, sigma_m: float) -> np.ndarray:
    """1σ orientation error (rad) about each axis of a frame fitted to the SMR layout ``nominal``
    (N>=2, frame coordinates) with isotropic per-axis point noise ``sigma_m``.

    First order, σ²(tr M·I − M)⁻¹ with M the centred scatter of the layout. For two points L apart
    this is √2·σ/L about the two perpendicular axes (the paper's eq. 6, to first order) and
    infinite about the baseline, which two points cannot determine.
    """
    p = _points(nominal, "nominal SMR layout", 2)
    inv, vec = _inverse_information(_scatter(p))
    weights = vec**2  # weights[i, k] = e_k[i]^2
    with np.errstate(invalid="ignore"):
        contrib = np.where(weights > 1e-24, weights * inv[None, :], 0.0)
    return float(sigma_m) * np.sqrt(contrib.sum(axis=1))


@dataclass(frozen=True, eq=False)
class FrameFit:
    """A least-squares frame with its predicted orientation covariance (rad², small-angle vector in
    the PARENT frame), the residuals of the measured points (m) and their RMS."""

    frame: Frame
    covariance: np.ndarray
    residuals: np.ndarray
    rms_m: float

    @property
    def orientation_sigma(self) -> np.ndarray:
        """1σ (rad) about the parent's X, Y, Z axes."""
        return np.sqrt(np.diag(self.covariance))


def fit_frame(
    nominal: ArrayLike, measured: ArrayLike, sigma_m: float, name: str, parent: str
) -> FrameFit:
    """Kabsch/Umeyama fit of ``measured ≈ R·nominal + t`` (N>=3 non-collinear SMRs).

    ``nominal`` holds the SMR layout in the frame's own coordinates, ``measured`` the tracker
    positions in ``parent``. ``sigma_m`` is the per-axis tracker noise, used for the covariance
    σ²(tr M·I − M)⁻¹ with M = Σ x̃x̃ᵀ of the nominal layout rotated into the parent.
    """
    x = _points(nominal, "nominal SMR layout", 3)
    y = _points(measured, "measured SMR positions", 3)
    if x.shape != y.shape:
        raise ValueError(f"nominal {x.shape} and measured {y.shape} SMR sets differ in size")
    xm, ym = x.mean(axis=0), y.mean(axis=0)
    H = (x - xm).T @ (y - ym)
    U, sv, Vt = np.linalg.svd(H)
    if not sv[1] > _DEGENERATE_FIT * sv[0]:
        raise ValueError(
            "measured SMR positions are collinear or coincide (the rotation is undetermined): "
            "check that each SMR was measured, not the same one twice")
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    t = ym - R @ xm
    Mx = _scatter(x)
    if np.linalg.matrix_rank(Mx, tol=1e-12 * max(np.trace(Mx), 1e-300)) < 2:
        raise ValueError("nominal SMR layout is collinear: a frame needs 3 non-collinear SMRs")
    M = R @ Mx @ R.T
    cov = float(sigma_m) ** 2 * np.linalg.inv(np.trace(M) * np.eye(3) - M)
    residuals = y - (x @ R.T + t)
    rms = float(np.sqrt(np.mean(np.sum(residuals**2, axis=1))))
    return FrameFit(Frame(R, t, name, parent), cov, residuals, rms)


@dataclass(frozen=True, eq=False)
class CircleFit:
    """A 3-D circle: centre (m), unit axis (normal, right-handed with the motion), radius (m), the
    3-D distance of each point from the circle (m) and their RMS."""

    centre: np.ndarray
    axis: np.ndarray
    radius: float
    residuals: np.ndarray
    rms_m: float


def _circle_residuals(params: np.ndarray, p: np.ndarray, e1: np.ndarray, e2: np.ndarray,
                      n0: np.ndarray) -> np.ndarray:
    centre = params[:3]
    n = n0 + params[3] * e1 + params[4] * e2
    n = n / np.linalg.norm(n)
    r = params[5]
    d = p - centre
    h = d @ n
    radial = np.linalg.norm(d - h[:, None] * n, axis=1) - r
    return np.concatenate([h, radial])


def fit_circle(points: ArrayLike, direction_hint: ArrayLike | None = None) -> CircleFit:
    """Plane (SVD) + circle (Kåsa, then geometric least squares) through SMR positions (N>=3).

    The axis sign follows the right-hand rule with the points' progression in input order (counter-
    clockwise about the axis), or agrees with ``direction_hint`` when one is given.
    """
    p = _points(points, "circle points", 3)
    c0 = p.mean(axis=0)
    _, s, Vt = np.linalg.svd(p - c0)
    if s[1] < 1e-9 * max(s[0], 1e-300):
        raise ValueError("circle points are collinear: rotate over a wider arc")
    e1, e2, n0 = Vt[0], Vt[1], Vt[2]
    u, v = (p - c0) @ e1, (p - c0) @ e2
    A = np.column_stack([2 * u, 2 * v, np.ones_like(u)])
    (a, b, k), *_ = np.linalg.lstsq(A, u**2 + v**2, rcond=None)
    r0 = float(np.sqrt(k + a * a + b * b))
    start = np.concatenate([c0 + a * e1 + b * e2, [0.0, 0.0, r0]])
    from scipy.optimize import least_squares

    sol = least_squares(_circle_residuals, start, args=(p, e1, e2, n0), method="lm",
                        x_scale=np.array([r0, r0, r0, 1.0, 1.0, r0]), xtol=1e-15, ftol=1e-15)
    centre = sol.x[:3]
    n = n0 + sol.x[3] * e1 + sol.x[4] * e2
    n = n / np.linalg.norm(n)
    if direction_hint is not None:
        flip = float(np.dot(n, np.asarray(direction_hint, dtype=float))) < 0
    else:
        d = p - centre
        flip = float(np.sum(np.cross(d[:-1], d[1:]) @ n)) < 0
    if flip:
        n = -n
    res = sol.fun.reshape(2, -1)
    dist = np.hypot(res[0], res[1])
    return CircleFit(centre, n, abs(float(sol.x[5])), dist, float(np.sqrt(np.mean(dist**2))))
