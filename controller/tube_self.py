"""Tube-based self-triggered MPC baseline (Brunner, Heemels, Allgöwer, Automatica 2016).

**(reconstructed)** The paper's exact rules are not in our sources (SPEC, chapter 3
baselines), so this is the parameterised version SPEC describes:

* open-loop inputs between sampling instants (u_j = c_j for j < H) and the feedback
  u_j = K x_j + c_j afterwards, as in :mod:`controller.minmax`;
* the constraints tightened by the error sets that grow through A while open loop and through
  A_K afterwards: the very tables of the min-max scheme (for the same K and X_f the feasible
  sets coincide, which SPEC records and ``tests/test_tube_self.py`` checks);
* a *nominal* cost (the disturbance-free prediction) with the same 1/beta relaxation of the
  first H stages, instead of the worst case;
* the sampling rule a parameter: ``"min"`` (minimiser of the relaxed nominal value, ties to the
  larger H) or ``"threshold"`` (largest H whose value does not exceed that of H = 1).

The Mayne-type variant with a fixed invariant tube (it needs the known initial error fed back
through the open-loop phase, SPEC) exists only as a region of attraction:
:func:`recordings.report_ch3.mayne_feasible_set`; there is no controller for it.
"""

from __future__ import annotations

from dataclasses import replace

from controller.minmax import SelfTriggeredMinMaxMPC
from controller.settings import MinMaxSettings


class TubeSelfTriggeredMPC(SelfTriggeredMinMaxMPC):
    """Constraint-tightening tube self-triggered MPC with a nominal relaxed cost.

    Same construction as :class:`~controller.minmax.SelfTriggeredMinMaxMPC` with
    ``worst_case=False``; options ``beta``, ``h_rule``, ``horizons``, ``K``.
    """

    family = "ch3-tube-self"

    def __init__(self, A, B, Q, R, X, U, V, N, K, P, sigma, Xf, settings: MinMaxSettings) -> None:
        # the baseline's cost is nominal whatever the settings say
        super().__init__(A, B, Q, R, X, U, V, N, K, P, sigma, Xf, replace(settings, worst_case=False))
