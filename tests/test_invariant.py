"""The maximal robust positively invariant set: invariant (by LP), inside the constraints, maximal."""

from __future__ import annotations

import numpy as np
import pytest

from controller.invariant import InvariantSetError, maximal_rpi
from controller.polytope import Polytope, Zonotope, cartesian_power


def is_robustly_invariant(O: Polytope, Phi: np.ndarray, D, E=None, tol=1e-7) -> bool:
    """max_{z in O} H_r Φ z + h_D(E' Φ... ) <= h_r for every row: one LP per row."""
    E = np.eye(Phi.shape[0]) if E is None else E
    grow = O.support(O.H @ Phi) + np.asarray(D.support(O.H @ E))
    return bool(np.all(grow <= O.h + tol))


def test_scalar_example_matches_closed_form():
    """Route: by hand, an example whose maximal RPI set is strictly inside the constraint set
    (issue 32: the old example's answer was the constraint set itself, which a recursion that
    stopped at k = 0 also returns). x+ = -0.5 x + w, |w| <= 1, x in Y = [-10, 2]. The rows of
    k = 1 are -0.5 x + 1 <= 2 (x >= -2) and -0.5 x - 1 >= -10 (x <= 18); later rows are looser
    (k = 2: 0.25 x + 1.5 <= 2, x <= 2; k = 3: x >= -2 again), so O_inf = [-2, 2]. It is
    invariant (-0.5 [-2, 2] + [-1, 1] = [-2, 2]) and maximal (x < -2 gives -0.5 x + 1 > 2)."""
    O = maximal_rpi(np.array([[-0.5]]), Polytope.box([-10], [2]), Polytope.box([-1], [1]))
    assert np.isclose(O.support(np.array([1.0])), 2.0, atol=1e-9)
    assert np.isclose(O.support(np.array([-1.0])), 2.0, atol=1e-9)
    # the first example: 0.5 * 10 + 1 <= 10, so there the set is all of |x| <= 10
    O = maximal_rpi(np.array([[0.5]]), Polytope.box([-10], [10]), Polytope.box([-1], [1]))
    assert np.isclose(O.support(np.array([1.0])), 10.0)


def test_rejects_unstable_closed_loop():
    with pytest.raises(InvariantSetError, match="not Schur"):
        maximal_rpi(np.array([[1.2]]), Polytope.box([-1], [1]), Polytope.box([-0.1], [0.1]))


def test_reports_empty_set_when_disturbance_too_large():
    with pytest.raises(InvariantSetError):
        maximal_rpi(np.array([[0.9]]), Polytope.box([-1], [1]), Polytope.box([-0.5], [0.5]))


def test_terminal_set_zf_is_robustly_invariant_and_inside_constraints(ch2_design):
    d = ch2_design
    D = cartesian_power(d.Wset, d.v + 1)
    assert is_robustly_invariant(d.Zf, d.Phi, D)
    # inside x ∈ X and K_0 x + K̄ x̄ ∈ U: every vertex satisfies them
    V = d.Zf.vertices()
    n = d.n
    assert np.all(d.X.contains(V[:, :n], tol=1e-7))
    u = V[:, :n] @ d.K[0].T + V[:, n:] @ (d.K[1] - d.K[0]).T
    assert np.all(d.U.contains(u, tol=1e-7))


def test_zonotope_disturbance_gives_same_set_as_polytope():
    Phi = np.array([[0.5, 0.2], [0.0, 0.6]])
    Y = Polytope.box([-2, -2], [2, 2])
    Wb = Polytope.box([-0.1, -0.1], [0.1, 0.1])
    O1 = maximal_rpi(Phi, Y, Wb)
    O2 = maximal_rpi(Phi, Y, Zonotope.from_box([-0.1, -0.1], [0.1, 0.1]))
    assert np.isclose(O1.volume(), O2.volume())
