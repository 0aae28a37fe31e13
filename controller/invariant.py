"""Maximal robust positively invariant sets (Kolmanovsky–Gilbert recursion)."""

from __future__ import annotations

import numpy as np

from controller.polytope import Polytope, SetError, Zonotope, _WarmLP


class InvariantSetError(SetError):
    """The maximal RPI set does not exist or the recursion did not terminate."""


def spectral_radius(M: np.ndarray) -> float:
    """Largest modulus of the eigenvalues of a square matrix ``M``."""
    return float(np.max(np.abs(np.linalg.eigvals(M))))


def maximal_rpi(
    Phi: np.ndarray,
    constraints: Polytope,
    disturbance: Polytope | Zonotope,
    E: np.ndarray | None = None,
    max_iter: int = 1000,
    tol: float = 1e-9,
) -> Polytope:
    """Maximal robust positively invariant set of ``z+ = Phi z + E d``, ``d in D``, inside ``Y``.

    ``O_inf = {z : Y.H Phi^k z <= Y.h - sum_{i<k} h_D(E' Phi^i' Y.H') for all k >= 0}``; the
    recursion stops at the first k whose rows are all redundant for the set built so far
    (then every later row is redundant too, by invariance).

    Parameters
    ----------
    Phi : ndarray, shape (n, n)
        Closed-loop matrix; must be Schur (spectral radius < 1).
    constraints : Polytope
        State constraint set Y in R^n (input constraints enter as preimages).
    disturbance : Polytope or Zonotope
        D in R^q.
    E : ndarray, shape (n, q), optional
        Disturbance input matrix (identity by default).
    max_iter : int, optional
        Largest k of the recursion before giving up.
    tol : float, optional
        A row is redundant for the set built so far when its support there exceeds its
        bound by no more than ``tol``.

    Raises
    ------
    InvariantSetError
        If Phi is not Schur, the tightened constraints become empty, or the recursion
        reaches ``max_iter``.
    """
    Phi = np.asarray(Phi, dtype=float)
    n = Phi.shape[0]
    E = np.eye(n) if E is None else np.asarray(E, dtype=float)
    rho = spectral_radius(Phi)
    if rho >= 1.0:
        raise InvariantSetError(f"closed loop is not Schur (spectral radius {rho:.4f} >= 1)")
    Y = constraints.without_duplicate_rows()
    H0, h0 = Y.H, Y.h
    H_all = [H0]
    h_all = [h0]
    Hk = H0.copy()
    tightening = np.zeros_like(h0)
    lp = _WarmLP(H0, h0)  # the set built so far, re-solved from its last basis as rows arrive
    for k in range(1, max_iter + 1):
        # tightening accumulates h_D(E' (Phi^{k-1})' H_r) over k
        tightening = tightening + np.asarray(disturbance.support(Hk @ E))
        Hk = Hk @ Phi
        hk = h0 - tightening
        if np.any(hk < -tol):
            # 0 is in every RPI set of a disturbance set containing 0: a negative bound is empty
            raise InvariantSetError(f"maximal RPI set is empty: the disturbance is too large for the "
                                    f"constraints (a tightened bound turns negative after {k} step{'s' if k > 1 else ''})")
        redundant = True
        for r in range(Hk.shape[0]):
            try:
                val, _ = lp.argmax(Hk[r])
            except SetError:
                raise InvariantSetError(f"maximal RPI set is empty: the disturbance is too large for the "
                                        f"constraints (empty after {k} steps)") from None
            if val > hk[r] + tol:
                redundant = False
                break
        if redundant:
            O = Polytope(np.vstack(H_all), np.concatenate(h_all))
            if O.is_empty():
                raise InvariantSetError("maximal RPI set is empty: the disturbance is too large for the constraints")
            return O.minimal()
        H_all.append(Hk.copy())
        h_all.append(hk)
        for a, b in zip(Hk, hk):
            lp.add_row(a, b)
    raise InvariantSetError(f"maximal RPI recursion did not converge within {max_iter} steps (spectral radius "
                            f"{rho:.4f}; raise options.rpi_max_iter or use a faster low gain)")
