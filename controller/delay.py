"""The delay-aware loop (ours, not the thesis): predict the state at which a plan will start.

Without compensation a plan computed from x(t) that arrives during step t is applied from its
index 1 at t + 1: its first input is never applied while its later inputs assume it was, and
for the chapter 2 plant (A = [[1.1, 1], [0, 1.3]]) that closed loop is unstable under any
delay. With ``network.compensate_steps = d >= 1`` the measurement of step t carries
``u_ahead``, the d inputs the plant will apply at t .. t+d-1 from what it already holds, and
the controller answers with a plan that *starts* at t + d from the predicted state

    x̂(t+d) = A^d x(t) + sum_{k=0}^{d-1} A^{d-1-k} B u_ahead[k],

so that the plant applies every input of the plan, in the order the optimiser meant, as long
as the answer arrives within d steps.

What this does not guarantee: the real x(t+d) differs from x̂(t+d) by the d disturbances
(and, for a late or lost answer, by inputs that were not those of ``u_ahead``). That deviation
is propagated disturbance that the thesis' tubes and trigger sets were not tightened for, so
the thesis' recursive feasibility and constraint satisfaction do not cover this loop: what it
achieves is measured (docs/cosim.md, "Delay-aware loop (ours)"), not proved.
"""

from __future__ import annotations


import numpy as np

from controller.plan import Decision
from controller.protocols import Controller, Wrapper
from controller.scenario import Scenario, ScenarioError

from controller.settings import COMPENSATE_KEY


def predict_state(A: np.ndarray, B: np.ndarray, x: np.ndarray, u_ahead: np.ndarray) -> np.ndarray:
    """x̂(t+d) from x(t) and the d inputs of steps t .. t+d-1, disturbance-free.

    Parameters
    ----------
    A : ndarray, shape (n, n)
    B : ndarray, shape (n, m)
    x : ndarray, shape (n,)
    u_ahead : ndarray, shape (d, m)

    Returns
    -------
    ndarray, shape (n,)
    """
    xh = np.asarray(x, dtype=float)
    # stepping the recursion is A^d x + sum A^{d-1-k} B u_k, without forming powers of A
    for u in np.asarray(u_ahead, dtype=float):
        xh = A @ xh + B @ u
    return xh


class DelayCompensated(Wrapper):
    """A controller that answers the measurement of step t with a plan starting at t + d.

    Pure (no I/O): the same object runs in the controller node, in
    :func:`plant.simulation.simulate` and in :mod:`recordings.verify`.

    Parameters
    ----------
    inner : Controller
        Any controller (:class:`controller.protocols.Controller`); it is called as
        ``inner.step(t, x)``.
    A : ndarray, shape (n, n)
    B : ndarray, shape (n, m)
        The nominal linear model used for the prediction.
    d : int
        Steps to compensate (>= 1).

    Notes
    -----
    The measurement of step 0 is answered with ``inner.step(0, x(0))``: the plant applies that
    answer from step 0 whatever its delay (the loop is closed before the plant starts moving).
    The gap x(t+d) - x̂(t+d) is disturbance the thesis' guarantees do not cover (module
    docstring): measured, not proved.
    """

    def __init__(self, inner: Controller, A: np.ndarray, B: np.ndarray, d: int) -> None:
        if isinstance(d, bool) or not isinstance(d, int) or d < 1:
            raise ValueError(f"DelayCompensated needs d >= 1 steps, got {d!r}")
        self.inner = inner
        self.A = np.asarray(A, dtype=float)
        self.B = np.asarray(B, dtype=float)
        self.d = d

    def step(self, t: int, x: np.ndarray, u_ahead: np.ndarray | list | None = None) -> Decision:
        """The plan answering the measurement ``(t, x, u_ahead)``.

        Parameters
        ----------
        t : int
            Step of the measurement.
        x : ndarray, shape (n,)
        u_ahead : array_like, shape (d, m), optional
            Inputs the plant applies at t .. t+d-1 (ignored at t = 0; required after).

        Returns
        -------
        Decision
            For t = 0 the inner controller's answer to x(0); otherwise its answer at step
            t + d to x̂(t+d) (``plan.t == t + d``, ``plan.nominal[0] == x̂``).

        Raises
        ------
        ValueError
            When ``u_ahead`` is not of shape (d, m) at t > 0.
        """
        x = np.asarray(x, dtype=float)
        if t == 0:
            return self.inner.step(0, x)
        u = np.asarray(() if u_ahead is None else u_ahead, dtype=float).reshape(-1, self.B.shape[1])
        if u.shape[0] != self.d:
            raise ValueError(f"u_ahead: expected {self.d} inputs (compensate_steps), got {u.shape[0]}")
        return self.inner.step(t + self.d, predict_state(self.A, self.B, x, u))


def compensation_of(scn: Scenario) -> int:
    """The scenario's ``compensate_steps``, checked against its plant.

    Raises
    ------
    ScenarioError
        For a bad ``compensate_steps``, or compensation asked of a nonlinear plant (the
        prediction uses the linear model A, B).
    """
    d = scn.net.compensate_steps
    if d and scn.plant != "linear":
        raise ScenarioError(f"network.{COMPENSATE_KEY} = {d}: the delay-aware loop predicts with the linear "
                            f"model (A, B); scenario {scn.name!r} has a nonlinear plant: use compensate_steps = 0")
    return d


def compensated(scn: Scenario, inner: Controller) -> Controller:
    """``inner`` itself when the scenario's ``compensate_steps`` is 0, else it wrapped.

    Parameters
    ----------
    scn : Scenario
    inner : Controller

    Returns
    -------
    Controller
        ``inner``, or :class:`DelayCompensated` around it.

    Raises
    ------
    ScenarioError
        As :func:`compensation_of`.
    """
    d = compensation_of(scn)
    return inner if d == 0 else DelayCompensated(inner, scn.A, scn.B, d)
