"""The scalar path of bsdf_uncertainty (Python floats) equals the array path and refuses the
same inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bsdf_instrument.bsdf import bsdf_uncertainty


def test_scalar_path_equals_the_array_path() -> None:
    rng = np.random.default_rng(7)
    for _ in range(500):
        args = [float(x) for x in (rng.normal(1e-9, 1e-9), abs(rng.normal(1e-11, 1e-11)),
                                   rng.uniform(1e-6, 2e-6), rng.uniform(0, 1e-8),
                                   rng.uniform(1e-5, 1e-3), rng.uniform(0, 1.5),
                                   rng.uniform(0, 0.05))]
        if rng.random() < 0.1:
            args[0] = 0.0  # zero signal: the std falls back to the absolute noise
        v, s = bsdf_uncertainty(*args)
        va, sa = bsdf_uncertainty(*(np.asarray(a) for a in args))
        assert type(v) is float and type(s) is float
        assert math.isclose(v, va, rel_tol=1e-13, abs_tol=0.0)
        assert math.isclose(s, sa, rel_tol=1e-13)


@pytest.mark.parametrize("bad", [(1e-9, 0.0, 1e-6, 0.0, 1e-4, 1.6, 0.0),   # θi ≥ 90°
                                 (1e-9, 0.0, 1e-6, 0.0, 0.0, 0.3, 0.0),    # Ω ≤ 0
                                 (1e-9, 0.0, 0.0, 0.0, 1e-4, 0.3, 0.0),    # S_src = 0
                                 (1e-9, 0.0, 1e-6, 0.0, 1e-4, math.nan, 0.0)])
def test_scalar_path_refuses_what_the_array_path_refuses(bad: tuple[float, ...]) -> None:
    with pytest.raises(ValueError) as scalar:
        bsdf_uncertainty(*bad)
    with pytest.raises(ValueError) as array:
        bsdf_uncertainty(*(np.asarray(a) for a in bad))
    assert str(scalar.value).split(",")[0] == str(array.value).split(",")[0]
