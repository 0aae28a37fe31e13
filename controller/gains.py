"""Gains and terminal weights: the LQR gain and the terminal-weight LMI of both chapters.

Chapter 2's (2.11)/(2.46) and chapter 3's terminal condition are one LMI,

    [[P - Qbar - Rbar, 0, Phi'P], [0, sigma I, E'P], [P Phi, P E, P]] >= 0,  P > 0,  min sigma,

with Phi the closed-loop (augmented) dynamics, Qbar and Rbar the stage weights seen through
them and E the disturbance input: chapter 2 takes the augmented system (2.7) with E = I,
chapter 3 (**reconstructed**) Phi = A + BK, Qbar = Q, Rbar = K'RK, E = I. By a Schur
complement it is the decrease condition V(Phi z + E d) - V(z) <= -z'(Qbar + Rbar)z + sigma |d|^2
of the terminal cost V(z) = z'Pz. P is not unique; sigma is (SPEC).

Solver status rule (one for both chapters): Clarabel's ``optimal`` is accepted and nothing
else, ``optimal_inaccurate`` included. The terminal weight is a certificate (Lemma 1); an
inaccurate solution need not satisfy the LMI (SPEC: SCS returns an inaccurate answer here,
and the thesis' P rounded to 5 digits already violates it), so the design fails with a
:class:`~controller.errors.DesignError` instead of running on an unchecked weight. SCS is not
used.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from controller.errors import DesignError, DesignInputError

if TYPE_CHECKING:
    import cvxpy as cp


def uncontrollable_modes(A: np.ndarray, B: np.ndarray, tol: float = 1e-9) -> list[tuple[complex, int]]:
    """The modes of A that B cannot move (PBH test), stable or not, with the controllability rank.

    Parameters
    ----------
    A : ndarray, shape (n, n)
    B : ndarray, shape (n, m)
    tol : float, optional
        Relative singular-value threshold of the rank test.

    Returns
    -------
    list of (complex, int)
        ``(lambda, rank of [B, AB, ...])`` per uncontrollable eigenvalue; empty for a
        controllable pair.
    """
    n = A.shape[0]
    out = []
    for lam in np.linalg.eigvals(A):
        s = np.linalg.svd(np.hstack([A - lam * np.eye(n), B]), compute_uv=False)
        if s[n - 1] <= tol * max(1.0, s[0]):
            C = np.hstack([np.linalg.matrix_power(A, k) @ B for k in range(n)])
            out.append((complex(lam).real if abs(complex(lam).imag) < 1e-12 else complex(lam),
                        int(np.linalg.matrix_rank(C))))
    return out


def check_stabilisable(A: np.ndarray, B: np.ndarray, tol: float = 1e-9) -> None:
    """Refuse a pair (A, B) with a mode |λ| >= 1 that B cannot move (PBH test).

    Parameters
    ----------
    A : ndarray, shape (n, n)
    B : ndarray, shape (n, m)
    tol : float, optional
        Relative singular-value threshold of the rank test.

    Raises
    ------
    DesignInputError
        Naming the mode and the rank of the controllability matrix.
    """
    n = A.shape[0]
    for lam, rank in uncontrollable_modes(A, B, tol):
        if abs(lam) < 1.0 - 1e-12:
            continue
        raise DesignInputError(f"uncontrollable pair (A, B): the mode lambda = {complex(lam).real:.4g}"
                               f"{'' if abs(complex(lam).imag) < 1e-12 else f'{complex(lam).imag:+.4g}j'}"
                               f" (|lambda| = {abs(lam):.4g} >= 1) cannot be moved by B "
                               f"(controllability rank {rank} < {n})")


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The discrete-time LQR gain K (u = K x, plus sign) from scipy's Riccati solver.

    Parameters
    ----------
    A : ndarray, shape (n, n)
    B : ndarray, shape (n, m)
    Q : ndarray, shape (n, n)
    R : ndarray, shape (m, m)

    Returns
    -------
    ndarray, shape (m, n)
    """
    import scipy.linalg as sla  # on use: a controller built from the design cache needs no Riccati

    S = sla.solve_discrete_are(A, B, Q, R)
    return -np.linalg.solve(R + B.T @ S @ B, B.T @ S @ A)


def _solve_min_sigma(prob: cp.Problem, what: str) -> None:
    """Solve with Clarabel and apply the status rule of the module docstring."""
    import cvxpy as cp  # lazily: about 1 s to import, for a design only
    try:
        prob.solve(solver=cp.CLARABEL)
    except cp.error.SolverError as exc:
        raise DesignError(f"{what}: solver failed: {exc}") from None
    if prob.status != cp.OPTIMAL:
        raise DesignError(f"{what} is {prob.status}: no quadratic terminal weight for these gains "
                          "(is the closed loop Schur?)")


def terminal_weight(Phi: np.ndarray, Qbar: np.ndarray, Rbar: np.ndarray,
                    E: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """P and the minimal sigma of the terminal-weight LMI (module docstring), by Clarabel.

    Parameters
    ----------
    Phi : ndarray, shape (nz, nz)
        Closed-loop dynamics (chapter 2: the augmented Phi of (2.7); chapter 3: A + BK).
    Qbar, Rbar : ndarray, shape (nz, nz)
        State and input weights seen through the closed loop.
    E : ndarray, shape (nz, nd), optional
        Disturbance input (default the identity).

    Returns
    -------
    P : ndarray, shape (nz, nz)
        Symmetric positive definite.
    sigma : float

    Raises
    ------
    DesignError
        When Clarabel does not return ``optimal`` (module docstring).
    """
    import cvxpy as cp  # lazily: about 1 s to import, for a design only
    nz = Phi.shape[0]
    E = np.eye(nz) if E is None else E
    nd = E.shape[1]
    P = cp.Variable((nz, nz), symmetric=True)
    sigma = cp.Variable()
    Z = np.zeros((nz, nd))
    M = cp.bmat([
        [P - Qbar - Rbar, Z, Phi.T @ P],
        [Z.T, sigma * np.eye(nd), E.T @ P],
        [P @ Phi, P @ E, P],
    ])
    # M is symmetric by construction; cvxpy needs to be told through (M + M')/2.
    prob = cp.Problem(cp.Minimize(sigma), [(M + M.T) / 2 >> 0, P >> 1e-6 * np.eye(nz)])
    _solve_min_sigma(prob, "terminal-weight LMI (2.46)")
    Pv = (P.value + P.value.T) / 2
    return Pv, float(sigma.value)


def lmi_residual(P: np.ndarray, sigma: float, Phi: np.ndarray, Qbar: np.ndarray, Rbar: np.ndarray,
                 E: np.ndarray | None = None) -> float:
    """Minimum eigenvalue of the terminal-weight LMI's matrix (>= 0 means the LMI holds).

    Parameters
    ----------
    P : ndarray, shape (nz, nz)
    sigma : float
    Phi, Qbar, Rbar : ndarray, shape (nz, nz)
        As in :func:`terminal_weight`.
    E : ndarray, shape (nz, nd), optional
        Disturbance input (default the identity).

    Returns
    -------
    float
    """
    nz = Phi.shape[0]
    E = np.eye(nz) if E is None else E
    nd = E.shape[1]
    Z = np.zeros((nz, nd))
    M = np.block([[P - Qbar - Rbar, Z, Phi.T @ P], [Z.T, sigma * np.eye(nd), E.T @ P], [P @ Phi, P @ E, P]])
    return float(np.min(np.linalg.eigvalsh((M + M.T) / 2)))


def terminal_weight_lmi(A: np.ndarray, B: np.ndarray, K: np.ndarray, Q: np.ndarray,
                        R: np.ndarray) -> tuple[np.ndarray, float]:
    """Chapter 3's terminal weight for a fixed K **(reconstructed)**: :func:`terminal_weight` of A + BK.

    ``[[P - Q - K'RK, 0, A_K'P], [0, sigma I, P], [P A_K, P, P]] >= 0``, i.e.
    ``F(A_K x + v) - F(x) <= -L(x, Kx) + sigma |v|^2`` with F(x) = x'Px (SPEC, chapter 3
    terminal ingredients).

    Parameters
    ----------
    A : ndarray, shape (n, n)
    B : ndarray, shape (n, m)
    K : ndarray, shape (m, n)
    Q : ndarray, shape (n, n)
    R : ndarray, shape (m, m)

    Returns
    -------
    P : ndarray, shape (n, n)
    sigma : float

    Raises
    ------
    DesignError
        When Clarabel does not return ``optimal`` (e.g. A + BK not Schur).
    """
    return terminal_weight(A + B @ K, Q, K.T @ R @ K)


def joint_terminal_design(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray, float]:
    """K, P and sigma designed jointly **(reconstructed)**: the LMI in (S, Y) = (P^-1, K P^-1).

    Congruence of the fixed-K LMI with diag(S, I, S) and Schur complements of the Q and R
    terms give, linear in (S, Y, sigma)::

        [[S, 0, S A' + Y'B', S Q^1/2, Y'R^1/2],
         [0, sigma I, I, 0, 0],
         [A S + B Y, I, S, 0, 0],
         [Q^1/2 S, 0, 0, I, 0],
         [R^1/2 Y, 0, 0, 0, I]] >= 0,

    minimise sigma; then K = Y S^-1, P = S^-1. sigma is no larger than for any fixed K.

    Parameters
    ----------
    A : ndarray, shape (n, n)
    B : ndarray, shape (n, m)
    Q : ndarray, shape (n, n)
    R : ndarray, shape (m, m)

    Returns
    -------
    K : ndarray, shape (m, n)
    P : ndarray, shape (n, n)
    sigma : float

    Raises
    ------
    DesignError
        When Clarabel does not return ``optimal``.
    """
    import cvxpy as cp  # lazily: about 1 s to import, for a design only
    n, m = B.shape
    S = cp.Variable((n, n), symmetric=True)
    Y = cp.Variable((m, n))
    sigma = cp.Variable()
    import scipy.linalg as sla

    Qh, Rh = sla.sqrtm(Q).real, sla.sqrtm(R).real
    Zn, Znm, Zmn = np.zeros((n, n)), np.zeros((n, m)), np.zeros((m, n))
    In = np.eye(n)
    M = cp.bmat([
        [S, Zn, S @ A.T + Y.T @ B.T, S @ Qh, Y.T @ Rh],
        [Zn, sigma * In, In, Zn, Znm],
        [A @ S + B @ Y, In, S, Zn, Znm],
        [Qh @ S, Zn, Zn, In, Znm],
        [Rh @ Y, Zmn, Zmn, Zmn, np.eye(m)],
    ])
    prob = cp.Problem(cp.Minimize(sigma), [(M + M.T) / 2 >> 0, S >> 1e-6 * In])
    _solve_min_sigma(prob, "joint terminal LMI")
    Sv = (S.value + S.value.T) / 2
    P = np.linalg.inv(Sv)
    return Y.value @ P, (P + P.T) / 2, float(sigma.value)
