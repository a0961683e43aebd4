"""The calibration table of fine control (sec. 5.2): calibrated fields → (R_corr, T_corr).

The paper applies the correction of the closest calibrated field. Closeness is measured on the
pair of unit vectors (V_inc, V_obs) of eq. 11, so azimuth wrap-around and the azimuth's
irrelevance at normal incidence come for free. As an improvement, ``method="idw"`` interpolates by
inverse-distance weights on SO(3): the corrections are mapped to rotation vectors in the tangent
space of the nearest node (log), averaged, and mapped back (exp) — never element-wise matrices,
which would leave SO(3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from bsdf_instrument.alignment import field_vectors
from bsdf_instrument.neighbours import NeighbourIndex, neighbour_index
from bsdf_instrument.rotations import exp_map, geodesic_angle, is_rotation, log_map

_METHODS = ("nearest", "idw")


def field_keys(fields: ArrayLike) -> np.ndarray:
    """Fields ``(..., 4)`` (θi, φi, θs, φs, rad) → 6-D keys (V_inc, V_obs) for neighbour search."""
    f = np.asarray(fields, dtype=float)
    if f.shape[-1:] != (4,):
        raise ValueError(f"fields must have shape (..., 4) = (θi, φi, θs, φs), got {f.shape}")
    return keys_from_vectors(*field_vectors(f[..., 0], f[..., 1], f[..., 2], f[..., 3]))


def keys_from_vectors(v_inc: ArrayLike, v_obs: ArrayLike) -> np.ndarray:
    """The 6-D keys of fields given by their eq. 11 vectors V_inc, V_obs ``(..., 3)``."""
    return np.concatenate([np.asarray(v_inc, float), np.asarray(v_obs, float)], axis=-1)


@dataclass(frozen=True, eq=False)
class CompensationTable:
    """Calibrated corrections: ``fields (K, 4)`` rad, ``r_corr (K, 3, 3)``, ``t_corr (K, 3)`` m."""

    fields: np.ndarray
    r_corr: np.ndarray
    t_corr: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        f = np.array(self.fields, dtype=float)
        r = np.array(self.r_corr, dtype=float)
        t = np.array(self.t_corr, dtype=float)
        if f.ndim != 2 or f.shape[1] != 4 or f.shape[0] < 1:
            raise ValueError(f"compensation table fields must have shape (K>=1, 4), got {f.shape}")
        k = f.shape[0]
        if r.shape != (k, 3, 3) or t.shape != (k, 3):
            raise ValueError(
                f"compensation table with {k} fields needs r_corr ({k}, 3, 3) and t_corr ({k}, 3),"
                f" got {r.shape} and {t.shape}"
            )
        if not (np.all(np.isfinite(f)) and np.all(np.isfinite(t))):
            raise ValueError("compensation table fields and t_corr must be finite")
        if not is_rotation(r, tol=1e-8):
            raise ValueError("compensation table r_corr entries must be proper rotations")
        for arr in (f, r, t):
            arr.setflags(write=False)
        object.__setattr__(self, "fields", f)
        object.__setattr__(self, "r_corr", r)
        object.__setattr__(self, "t_corr", t)
        object.__setattr__(self, "metadata", dict(self.metadata))
        object.__setattr__(self, "_tree", neighbour_index(field_keys(f)))

    @classmethod
    def single(cls, field: np.ndarray, r_corr: np.ndarray, t_corr: np.ndarray
               ) -> CompensationTable:
        """A table of one field ``(4,)`` with its correction: to plan a retry of that field."""
        return cls(np.asarray(field, float)[None], np.asarray(r_corr, float)[None],
                   np.asarray(t_corr, float)[None])

    def __len__(self) -> int:
        return int(self.fields.shape[0])

    def lookup(
        self, fields: ArrayLike, method: str = "nearest", k: int = 4, power: float = 2.0
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Corrections for ``fields (..., 4)``: ``(R_corr, T_corr, index)``, shaped ``(..., 3, 3)``,
        ``(..., 3)`` and ``(...)``.

        ``index`` is the nearest calibrated field. ``"idw"`` blends the ``k`` nearest with weights
        1/d**power (an exact node returns its own correction).
        """
        return self.lookup_keys(field_keys(fields), method=method, k=k, power=power)

    def lookup_keys(
        self, keys: ArrayLike, method: str = "nearest", k: int = 4, power: float = 2.0
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`lookup` for fields already turned into keys ``(..., 6)`` by
        :func:`field_keys` (the planner has V_inc, V_obs at hand and does not recompute them)."""
        if method not in _METHODS:
            raise ValueError(f"unknown lookup method {method!r}; choose 'nearest' or 'idw'")
        keys = np.asarray(keys, dtype=float)
        if keys.shape[-1:] != (6,):
            raise ValueError(f"field keys must have shape (..., 6), got {keys.shape}")
        lead = keys.shape[:-1]
        dist, idx = self._query(keys.reshape(-1, 6), method, k)
        R, T = self._blend(dist, idx, method, power)
        return R.reshape((*lead, 3, 3)), T.reshape((*lead, 3)), idx[:, 0].reshape(lead)

    def _blend(self, dist: np.ndarray, idx: np.ndarray, method: str, power: float
               ) -> tuple[np.ndarray, np.ndarray]:
        """Corrections ``(Q, 3, 3)``, ``(Q, 3)`` from the neighbours ``idx (Q, kk)`` at key
        distances ``dist``, nearest first: the first one's (nearest), or their IDW blend on
        the tangent space of the first one (idw)."""
        nearest = idx[:, 0]
        if method == "nearest":
            return self.r_corr[nearest], self.t_corr[nearest]
        w = blend_weights(dist, method, power)
        base = self.r_corr[nearest]  # (Q, 3, 3)
        rel = np.swapaxes(base, -1, -2)[:, None] @ self.r_corr[idx]  # (Q, kk, 3, 3)
        omega = np.einsum("qk,qki->qi", w, log_map(rel))
        return base @ exp_map(omega), np.einsum("qk,qki->qi", w, self.t_corr[idx])

    def neighbours(self, fields: ArrayLike, method: str = "nearest", k: int = 4,
                   power: float = 2.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The calibrated fields :meth:`lookup` blends for ``fields (Q, 4)``, their weights and
        key distances: ``(idx, w, dist)``, ``(Q, kk)`` each, nearest first (nearest: one
        column of weight 1)."""
        if method not in _METHODS:
            raise ValueError(f"unknown lookup method {method!r}; choose 'nearest' or 'idw'")
        dist, idx = self._query(field_keys(fields).reshape(-1, 6), method, k)
        return idx, blend_weights(dist, method, power), dist

    def key_distance(self, fields: ArrayLike) -> np.ndarray:
        """Key distance ``(Q,)`` of ``fields (Q, 4)`` to their nearest calibrated field."""
        dist, _ = self._query(field_keys(fields).reshape(-1, 6), "nearest", 1)
        return np.asarray(dist[:, 0], float)

    def _query(self, flat: np.ndarray, method: str, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The neighbours a lookup by ``method`` takes for keys ``flat (Q, 6)``: key distances
        and indices ``(Q, kk)``, nearest first (kk = 1 for nearest, min(k, K) for idw)."""
        tree: NeighbourIndex = self._tree  # type: ignore[attr-defined]
        kk = min(int(k), len(self)) if method == "idw" else 1
        # workers=-1: the query splits over the cores for large batches (same result)
        dist, idx = tree.query(flat, k=kk, workers=-1 if len(flat) >= 4096 else 1)
        return dist.reshape(len(flat), kk), idx.reshape(len(flat), kk)

    def leave_one_out(self, method: str = "nearest", k: int = 4, power: float = 2.0
                      ) -> tuple[np.ndarray, np.ndarray]:
        """Cross-validation of the lookup: for each calibrated field, the angle (rad) between
        its own correction and the one ``method`` gives from the *other* fields, and its key
        distance to the nearest other field. ``(K,)`` each; empty below two fields."""
        angles, dist, _, _ = self.leave_one_out_neighbours(method, k, power)
        return angles, dist

    def leave_one_out_neighbours(self, method: str = "nearest", k: int = 4, power: float = 2.0
                                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`leave_one_out` with the other fields each left-out field was looked up from
        and their weights: ``(angles, nearest distance, idx (K, kk), w (K, kk))``."""
        if method not in _METHODS:
            raise ValueError(f"unknown lookup method {method!r}; choose 'nearest' or 'idw'")
        n = len(self)
        if n < 2:
            z = np.zeros(0)
            return z, z, np.zeros((0, 1), np.int64), np.zeros((0, 1))
        kk = min(int(k), n - 1) if method == "idw" else 1
        tree: NeighbourIndex = self._tree  # type: ignore[attr-defined]
        dist, idx = tree.query(field_keys(self.fields), k=kk + 1)
        dist, idx = dist.reshape(n, kk + 1), idx.reshape(n, kk + 1)
        # each field's own entry (distance 0, not always in column 0 when keys repeat) last
        order = np.argsort(idx == np.arange(n)[:, None], axis=1, kind="stable")[:, :kk]
        dist = np.take_along_axis(dist, order, axis=1)
        idx = np.take_along_axis(idx, order, axis=1)
        R, _ = self._blend(dist, idx, method, power)
        return (np.asarray(geodesic_angle(R, self.r_corr), float), dist[:, 0], idx,
                blend_weights(dist, method, power))

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe form (angles rad, lengths m, matrices row-major), for the run store."""
        return {
            "fields": self.fields.tolist(),
            "r_corr": self.r_corr.tolist(),
            "t_corr": self.t_corr.tolist(),
            "metadata": dict(self.metadata),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CompensationTable:
        """Inverse of :meth:`to_dict`; ValueError naming the missing key."""
        for key in ("fields", "r_corr", "t_corr"):
            if key not in d:
                raise ValueError(f"compensation table is missing key {key!r}")
        return cls(
            np.asarray(d["fields"], float),
            np.asarray(d["r_corr"], float),
            np.asarray(d["t_corr"], float),
            dict(d.get("metadata", {})),
        )


def blend_weights(dist: ArrayLike, method: str, power: float = 2.0) -> np.ndarray:
    """The lookup's weights of its neighbours at key distances ``dist (Q, kk)``, nearest first:
    nearest takes the first alone; idw 1/d**power normalised (an exact node alone)."""
    d = np.asarray(dist, float)
    kk = d.shape[1]
    if method == "nearest":
        return np.broadcast_to(np.eye(kk)[0], d.shape).copy()
    exact = d[:, :1] <= 1e-12
    with np.errstate(divide="ignore"):
        w = np.where(exact, 0.0, 1.0 / np.maximum(d, 1e-300) ** power)
    w = np.where(exact, np.eye(kk)[0][None, :], w)
    return np.asarray(w / w.sum(axis=1, keepdims=True))


def pose_reach(query_rotation: ArrayLike, node_rotation: ArrayLike, idx: ArrayLike,
               w: ArrayLike) -> np.ndarray:
    """How far a lookup reaches in the arm's pose, per query ``(Q,)`` rad²: with xᵢ the
    rotation vectors from the query's commanded S3 rotation to those of the calibrated fields
    it blends (``node_rotation (K, 3, 3)``; ``idx``, ``w`` ``(Q, kk)`` from
    :meth:`CompensationTable.neighbours`), |Σ wᵢxᵢ|²: an arm error that changes linearly with
    the pose is reproduced by a blend exactly at the weighted mean of its nodes, and left in
    proportion to the distance from it. Nearest: the squared geodesic angle to its node. Why
    the pose: the arm's error is a function of its pose, and fields one θs step apart can need
    the same pose or one 10° away (on the twin a nearest lookup's true error correlates with
    this reach at r = 0.93, with the field-key distance at r = 0.38)."""
    q = np.asarray(query_rotation, float)
    nodes = np.asarray(node_rotation, float)[np.asarray(idx, np.int64)]  # (Q, kk, 3, 3)
    x = log_map(np.swapaxes(q, -1, -2)[:, None] @ nodes)  # (Q, kk, 3)
    mean = np.einsum("qk,qki->qi", np.asarray(w, float), x)
    return np.asarray(np.einsum("qi,qi->q", mean, mean), float)


def variance_coefficients(angles: ArrayLike, terms: ArrayLike, floor_rad: float = 0.0
                          ) -> np.ndarray:
    """Non-negative coefficients c of the lookup's error variance per component,
    ``2·floor² + terms·c``, that maximise the Gaussian likelihood of a cross-validation's
    left-out angles (:meth:`CompensationTable.leave_one_out_neighbours`; three components
    each: ``angle² ~ 3·v``); ``terms (K, m)`` of the left-out fields. ``floor_rad`` as in
    :func:`distance_rate`. A term that is zero for every left-out field gets 0."""
    a2 = np.asarray(angles, float) ** 2
    T = np.asarray(terms, float)
    ok = np.isfinite(a2) & np.all(np.isfinite(T), axis=1)
    a2, T = a2[ok], T[ok]
    scale = T.max(axis=0, initial=0.0) if len(T) else np.zeros(T.shape[1])
    live = scale > 1e-300
    c = np.zeros(T.shape[1])
    if not live.any() or a2.size == 0:
        return c
    Tn = T[:, live] / scale[live]  # each term in [0, 1]: the optimiser's units
    a = 2.0 * float(floor_rad) ** 2
    top = float(np.max(a2)) / 3.0 + 1e-300

    def nll(u: np.ndarray) -> float:
        v = a + Tn @ (top * np.exp(u)) + 1e-300
        return float(np.sum(3.0 * np.log(v) + a2 / v))

    from scipy import optimize

    n = int(live.sum())
    best = min((optimize.minimize(nll, np.full(n, u0), method="L-BFGS-B",
                                  bounds=[(-40.0, 10.0)] * n) for u0 in (0.0, -6.0)),
               key=lambda r: float(r.fun))
    c[live] = top * np.exp(best.x) / scale[live]
    return c


def distance_rate(angles: ArrayLike, distances: ArrayLike, floor_rad: float = 0.0) -> float:
    """Growth of the lookup's error with key distance, from a cross-validation
    (:meth:`CompensationTable.leave_one_out`): ``r`` (rad per component per key unit) of the
    per-component variance ``2·floor² + (r·d)²`` that maximises the Gaussian likelihood of the
    left-out angles (three components each: ``angle² ~ 3·v(d)``). ``floor_rad`` is one
    calibrated correction's own error per component (the calibration's after-RMS): a left-out
    comparison carries two of them, which are not growth. 0 without distances."""
    w = np.asarray(angles, float) ** 2
    d2 = np.asarray(distances, float) ** 2
    ok = np.isfinite(w) & np.isfinite(d2)
    w, d2 = w[ok], d2[ok]
    far = d2 > 1e-18
    if not far.any():
        return 0.0
    a = 2.0 * float(floor_rad) ** 2
    if a <= 0.0:  # the maximum-likelihood rate has a closed form
        return float(np.sqrt(np.mean(w[far] / (3.0 * d2[far]))))

    def nll(log_r: float) -> float:
        v = a + math.exp(2.0 * log_r) * d2
        return float(np.sum(3.0 * np.log(v) + w / v))

    top = math.log(max(float(np.sqrt(np.max(w[far] / d2[far]))), 1e-12)) + 1.0
    from scipy import optimize

    best = optimize.minimize_scalar(nll, bounds=(top - 40.0, top), method="bounded",
                                    options={"xatol": 1e-6})
    return float(math.exp(best.x))
