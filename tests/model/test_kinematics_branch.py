"""``on_branch`` (a linear move keeps its branch) and its one-pose scalar form agree."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bsdf_instrument.kinematics import (
    ARMS,
    branch,
    forward,
    forward_one,
    on_branch,
    on_branch_one,
    random_joints,
)


@pytest.mark.parametrize("name", list(ARMS))
def test_on_branch_returns_the_pose_on_that_branch_nearest_the_current_joints(name: str) -> None:
    m = ARMS[name]
    rng = np.random.default_rng(4)
    q = random_joints(m, 1000, rng, margin=0.05)
    R, p = forward(m, q)
    cur = q + rng.normal(scale=0.3, size=q.shape)
    b = branch(m, q)
    got, ok = on_branch(m, R, p, b, cur)
    assert ok.all()
    np.testing.assert_allclose(got, q + 2 * np.pi * np.round((cur - q) / (2 * np.pi)), atol=1e-9)
    other = (b + 1 + rng.integers(0, 7, size=b.shape)) % 8  # another branch: another solution
    q2, ok2 = on_branch(m, R, p, other, cur)
    assert np.all(branch(m, q2[ok2]) == other[ok2])
    for i in range(200):  # the scalar form is the same solution, to rounding
        for bb in (int(b[i]), int(other[i])):
            for fold in (True, False):
                far = cur[i] + (0.0 if fold else 2.5)  # unfolded copies may pass a limit
                qs, oks = on_branch_one(m, R[i], p[i], bb, far, fold=fold)
                qv, okv = on_branch(m, R[i], p[i], bb, far, fold=fold)
                assert oks == bool(okv)
                np.testing.assert_allclose(qs, qv if oks else far, atol=1e-12)


def test_a_pose_out_of_reach_is_refused_on_every_branch() -> None:
    m = ARMS["UR10e"]
    far = np.array([2.0, 0.5, 0.3])
    for b in range(8):
        q, ok = on_branch(m, np.eye(3), far, b, np.zeros(6))
        assert not ok and np.array_equal(q, np.zeros(6))
        q1, ok1 = on_branch_one(m, np.eye(3), far, b, np.zeros(6))
        assert not ok1 and np.array_equal(q1, np.zeros(6))


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(list(ARMS)), st.lists(st.floats(-7.0, 7.0), min_size=6, max_size=6),
       st.lists(st.floats(-0.01, 0.01), min_size=4, max_size=4))
def test_forward_one_is_forward_in_float_arithmetic(name: str, q: list[float],
                                                    dh: list[float]) -> None:
    """The one-pose forward kinematics (on_branch_one's verification) is forward's
    composition: equal to rounding on nominal and perturbed arms."""
    m = ARMS[name].perturbed(dd=dh[0], da=dh[1], dalpha=dh[2], dtheta=dh[3])
    R, p = forward(m, np.array(q))
    R1, p1 = forward_one(m, q)
    np.testing.assert_allclose(np.reshape(R1, (3, 3)), R, rtol=0, atol=1e-14)
    np.testing.assert_allclose(p1, p, rtol=0, atol=1e-14)
