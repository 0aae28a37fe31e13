"""``ncs audit``: the thesis' guarantees checked on a recording, each with its premises (ours).

The thesis proves guarantees under premises: chapter 2 (dynamic event-triggered tube MPC)
recursive feasibility, constraint satisfaction and an ISS-type bound as long as w ∈ W with
neither delay nor loss; chapter 3 (self-triggered min-max MPC) robust constraint satisfaction
and ISpS as long as d ∈ D and each measurement is on time. A recording holds what is needed to
check both, step by step: the scenario (hence the design, computed again here exactly as the
controller computed it), the plans, the plant's telemetry (x, u, w and the trigger reasons
of every step) and the shim's verdicts (drops, delivery times).

Each :class:`Check` is evaluated at every step and reports the steps where it failed. A
:class:`Guarantee` is a conclusion with its premises: ``held`` when the conclusion never
failed; ``first_broken_step`` the first step where it did; ``explained_by`` the first premise,
in the order listed (the disturbance and the network before a reading of the thesis), broken at
or before that step, or None. A guarantee broken with no premise broken by
then is *unexplained*: a bug, a wrong controller, or a reading of the thesis that does not hold.

What the checks do not take on trust: a plan's feasibility is its own problem's constraints
evaluated at the plan (chapter 2: the rows of (2.13) at λ*; chapter 3: the tightened rows at
the plan's offsets; nonlinear: every scenario on the model), not the solver's status.

Premises (every family):

``w in W``
    the disturbance drawn at each step lies in W (telemetry ``w``; E·W with an E).
``no loss``
    no measurement and no plan was dropped (the shim's drop notices).
``plans on time``
    every plan reached the plant no later than the step it was computed for (its delivery
    time, against the step of the measurement it answers).
``x(0) feasible``
    the problem at x(0) is feasible, solved again here by a fresh controller.

Chapter 2 (``event``, ``periodic``):

``trigger rule (2.17)``
    at every step without a measurement inside an event plan, the deviation from the nominal
    prediction lies in that step's threshold set T_i (rebuilt from the design's trigger tables
    and λ*).
``constraints``
    x(t) ∈ X and u(t) ∈ U at every step.
``recursive feasibility``
    every solve after a feasible one is feasible: λ* satisfies the rows of (2.13) at its x.
``terminal set``
    each plan's terminal nominal augmented state z*(N) = (x*(N), λ_p Φ_p^N x) lies in Z_f.
``value decrease (2.11)``
    Lemma 1's decrease V(z+) - V(z) <= -(x'Qx + u'Ru) + σ|d|², summed over each inter-event
    interval and applied to the optimal value J* = z'Pz + Λ'ΓΛ of (2.13): at each trigger
    J*(t_{k+1}) <= J*(t_k) - Σ_{t_k <= t < t_{k+1}} (x'Qx + u'Ru) + σ Σ |d(t)|², d = (w, λ* w).
    The thesis' stability argument uses (2.11) on the shifted candidate; that candidate is
    feasible only under the literal reading of (2.13h). Recursive feasibility and this
    decrease therefore have the premise ``(2.13h) read literally``: it is broken at step 0
    by our default x-block reading (SPEC: the literal reading makes x(0) infeasible), which is
    where the proof needs more than the x-block reading gives.

Chapter 3 (``ch3-self``, ``ch3-periodic``, ``ch3-tube-self``, and the nonlinear families):

``constraints``, ``feasibility`` (each plan satisfies its own tightened constraints),
``H* by the rule`` (the horizon chosen is the rule's on the values of every H, solved again
by a controller driven through the same measurements), ``realised cost <= worst case`` (the
realised relaxed cost over [t_k, t_k + H) is at most the plan's predicted worst case),
``ISpS decrease`` (the last two for the min-max scheme only: the tube baseline's value is
its nominal cost; reconstructed: V(t_{k+1}) <= V(t_k) - (1/β) Σ_{t_k <= t < t_{k+1}} L +
H σ v̄², V the plan's worst-case value, σ the terminal LMI's, v̄ the largest |v| in V). The
nonlinear controller's max is over its scenario set (constant vertex sequences), so its
guarantees have the premise ``d in the scenario set``: the disturbance and parameters held at
one vertex of D over each horizon, broken at the first step where they are not (always under a
random law).

Classic baselines (``etc-relative``, ``stc-lqr``, ``periodic-h``): ``relative rule`` (the
measurement was sent exactly at the steps where ``||x - x(t_k)|| > σ ||x||`` or the plan ran
out; for stc-lqr, H is the first step where the rule predicted with w = 0 fires; for
periodic-h, every h steps) and ``constraints``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from controller.plan import Plan, RelativeRule
from controller.polytope import Polytope, Zonotope
from controller.scenario import (CH2_FAMILIES, CH3_LINEAR_FAMILIES, CH3_NONLINEAR_FAMILIES, RELATIVE_FAMILIES,
                                 SAMPLED_CH2_FAMILIES, Scenario, scenario_from_mapping)

TOL = 1e-7
"""Slack of every inequality checked (the solvers' tolerances are about 1e-9 relative)."""


@dataclass
class Check:
    """One premise or conclusion, evaluated at every step: the steps where it failed."""

    name: str
    failed: list[int] = field(default_factory=list)
    note: str = ""

    @property
    def first(self) -> int | None:
        """The first step where it failed, or None."""
        return min(self.failed) if self.failed else None

    def fail(self, step: int) -> None:
        """Record a failure at ``step``."""
        self.failed.append(int(step))


@dataclass
class Guarantee:
    """A conclusion with its premises, as the audit reports it."""

    name: str
    premises: list[str]
    conclusion: str

    def report(self, checks: dict[str, Check]) -> dict:
        """``{"name", "premises", "premises_held", "held", "first_broken_step", "explained_by"}``."""
        c = checks[self.conclusion]
        first = c.first
        # the first premise, in the order listed (the disturbance's and the network's before a
        # reading of the thesis, which a whole run breaks at step 0), broken at or before the
        # conclusion: a loss that came before a break explains it rather than the reading
        broken = [p for p in self.premises if checks[p].first is not None]
        explained = next((p for p in broken if first is not None and checks[p].first <= first), None)
        return {"name": self.name, "premises": list(self.premises), "premises_held": not broken,
                "held": first is None, "first_broken_step": first, "explained_by": explained}


# -- reading the recording -----------------------------------------------------------------------
@dataclass
class AuditData:
    """What the checks read: the scenario, the per-step arrays, the plans and the network's verdicts."""

    scn: Scenario
    seed: int
    x: np.ndarray
    u: np.ndarray
    w: np.ndarray
    reason: list
    plans: list[Plan]
    plan_steps: list[int]
    measurements: dict[int, int]          # measurement seq -> its step
    dropped: dict[str, list[int]]         # link -> steps of the dropped messages
    plan_delivered: dict[int, float]      # a plan's own step -> its delivery (virtual time, steps)
    design_tables: Any = None

    @property
    def steps(self) -> int:
        """T."""
        return int(self.u.shape[0])


def audit_data(rec) -> AuditData:
    """The audit's view of a :class:`recordings.mcap_io.Recording`.

    Raises
    ------
    ValueError, KeyError
        A recording without a run's metadata or telemetry.
    """
    from network import messages as wire
    from recordings.mcap_io import plant_trajectory

    scn = scenario_from_mapping(dict(rec.metadata["scenario"]))
    seed = int(rec.metadata.get("seed", scn.seed))
    tr = plant_trajectory(rec)
    n, m = scn.n, scn.m
    design = rec.on("controller/design")
    tables = wire.tables_from_design(design[0].data, n) if design else None
    meas: dict[int, int] = {}
    for msg in rec.on("tx/uplink/measurement"):
        meas[int(msg.data["seq"])] = int(msg.data["t"])
    plans, steps = [], []
    for msg in rec.on("tx/downlink/plan"):
        body = msg.data["plan"]
        try:
            plans.append(wire.plan_from_wire(body, n, m, tables))
        except Exception:  # noqa: BLE001 - an unreadable plan is a plan that satisfies nothing
            continue
        steps.append(int(body["t"]))
    dropped: dict[str, list[int]] = {"uplink": [], "downlink": []}
    for link in ("uplink", "downlink"):
        for msg in rec.on(f"shim/{link}/drop"):
            dropped[link].append(int(np.floor(float(msg.data["vt"]))))
    delivered: dict[int, float] = {}
    for msg in rec.on("rx/downlink/plan"):
        # the step the plan was computed for: its own t (the measurement's, or later under compensation)
        t = int(msg.data["plan"]["t"])
        hop = msg.data.get("hop") or {}
        delivered[t] = float(hop.get("vt_delivered", msg.data["vt"]))
    T = int(np.asarray(tr["u"]).shape[0])
    return AuditData(scn=scn, seed=seed, x=np.asarray(tr["x"], float), u=np.asarray(tr["u"], float).reshape(T, m),
                     w=np.asarray(tr["w"], float).reshape(T, -1), reason=list(tr["trigger"])[:T], plans=plans,
                     plan_steps=steps, measurements=meas, dropped=dropped, plan_delivered=delivered,
                     design_tables=tables)


# -- premises ------------------------------------------------------------------------------------
def _in_set(S: Polytope | Zonotope, w: np.ndarray, tol: float = 1e-9) -> bool:
    if isinstance(S, Polytope):
        return bool(np.all(S.H @ w <= S.h + tol))
    G, c = S.G, S.c
    if G.shape[0] == G.shape[1] and abs(np.linalg.det(G)) > 1e-12:
        return bool(np.max(np.abs(np.linalg.solve(G, w - c))) <= 1 + 1e-9)
    from scipy.optimize import linprog

    k = G.shape[1]
    res = linprog(np.zeros(max(k, 1)), A_eq=G if k else np.zeros((len(w), 1)), b_eq=w - c,
                  bounds=[(-1 - tol, 1 + tol)] * max(k, 1), method="highs")
    return res.status == 0


def premise_checks(d: AuditData, x0_feasible: bool) -> dict[str, Check]:
    """The premises every family shares (module docstring)."""
    W = d.scn.disturbance_set
    in_w = Check("w in W")
    for t in range(d.steps):
        if not _in_set(W, d.w[t]):
            in_w.fail(t)
    loss = Check("no loss")
    for link in ("uplink", "downlink"):
        for t in d.dropped[link]:
            loss.fail(t)
    late = Check("plans on time")
    for t, vt in d.plan_delivered.items():
        if vt > t + 1e-9:
            late.fail(t)
    x0 = Check("x(0) feasible", note="the problem at x(0), solved again by a fresh controller")
    if not x0_feasible:
        x0.fail(0)
    return {c.name: c for c in (in_w, loss, late, x0)}


def constraint_check(d: AuditData) -> Check:
    """x(t) ∈ X for t = 0..T and u(t) ∈ U for t < T (the step of the first violation)."""
    c = Check("constraints")
    X, U = d.scn.X, d.scn.U
    for t in range(d.steps + 1):
        ok_x = t >= len(d.x) or bool(np.all(X.H @ d.x[t] <= X.h + 1e-9))
        ok_u = t >= d.steps or bool(np.all(U.H @ d.u[t] <= U.h + 1e-9))
        if not (ok_x and ok_u):
            c.fail(t)
    return c


def _close(a, b) -> bool:
    """Equal to the solvers' tolerance, relative to the larger entry (a plan read back from the wire)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return a.shape == b.shape and bool(np.all(np.abs(a - b) <= 1e-9 * np.maximum(1.0, np.abs(b))))


def _intervals(d: AuditData) -> list[tuple[int, Plan, int]]:
    """(t_k, plan, t_{k+1}) for each plan within the intact steps, the next plan's step (or T)
    closing its interval."""
    out = []
    for k, (t, plan) in enumerate(zip(d.plan_steps, d.plans)):
        if t >= d.steps:
            break  # a truncated recording: plans past its intact steps have nothing to check against
        nxt = d.plan_steps[k + 1] if k + 1 < len(d.plan_steps) else d.steps
        out.append((t, plan, min(nxt, d.steps)))
    return out


# -- chapter 2 -----------------------------------------------------------------------------------
def audit_ch2(d: AuditData, build: Callable[[Scenario], Any]) -> tuple[dict[str, Check], list[Guarantee]]:
    """The chapter-2 checks and guarantees (module docstring)."""
    from controller.interpolation import QPTemplate

    ctrl = build(d.scn)
    des = ctrl.design
    x0_ok = ctrl.step(0, d.x[0]).plan.status == "optimal"
    ctrl.reset()
    checks = premise_checks(d, x0_ok)
    literal = Check("(2.13h) read literally", note=f"this run's reading: {des.terminal_reading}")
    if des.terminal_reading != "literal":
        literal.fail(0)
    checks[literal.name] = literal
    checks["constraints"] = constraint_check(d)
    trig, feas, term, dec = (Check("trigger rule (2.17)"), Check("recursive feasibility"), Check("terminal set"),
                             Check("value decrease (2.11)"))
    qp = QPTemplate(des)
    n, v, N = des.n, des.v, des.N
    powers = [np.linalg.matrix_power(des.Phi_p[p], N) for p in range(v + 1)]
    feasible_before = False
    values: list[tuple[int, float, np.ndarray]] = []
    for t, plan, nxt in _intervals(d):
        lam = np.asarray(plan.lam, float).reshape(-1)
        x = np.asarray(plan.nominal[0], float)  # the state the problem was solved at (x(t), or predicted under compensation)
        if lam.size == v and plan.status == "optimal":
            data = qp.at(x)
            us, xs = ctrl.nominal(x, lam)  # the inputs and states λ* defines (2.13c-e)
            ok = (bool(np.all(data.A_in @ lam <= data.b_in + TOL * np.maximum(1.0, np.abs(data.b_in))))
                  and bool(np.all(lam >= -TOL)) and float(lam.sum()) <= 1 + TOL
                  and _close(plan.inputs[:N], us) and _close(plan.nominal[:N + 1], xs))
            if feasible_before and not ok:
                feas.fail(t)
            feasible_before = feasible_before or ok
            z = np.concatenate([powers[0] @ x * (1 - lam.sum()) + sum(powers[p] @ x * lam[p - 1] for p in range(1, v + 1)),
                                *[powers[p] @ x * lam[p - 1] for p in range(1, v + 1)]])
            if not bool(np.all(des.Zf.H @ z <= des.Zf.h + TOL * np.maximum(1.0, np.abs(des.Zf.h)))):
                term.fail(t)
            zt = np.concatenate([x, *[lam[p] * x for p in range(v)]])
            values.append((t, float(zt @ des.P @ zt + lam @ des.Gamma @ lam), lam))
        elif feasible_before:
            feas.fail(t)  # an infeasible solve answered by the fallback (no λ*)
        if plan.kind == "event" and d.design_tables is not None and lam.size == v:
            sets = d.design_tables.sets_of(lam)
            for s in range(t + 1, min(nxt, t + plan.horizon, d.steps)):
                i = s - t
                if d.reason[s] is None and not sets.contains(i, d.x[s] - plan.nominal[i]):
                    trig.fail(s)
    Q, R, sigma = d.scn.Q, d.scn.R, float(des.sigma)
    for (t0, j0, lam), (t1, j1, _) in zip(values, values[1:]):
        stage = sum(float(d.x[s] @ Q @ d.x[s] + d.u[s] @ R @ d.u[s]) for s in range(t0, t1))
        dist = sum(float(d.w[s] @ d.w[s]) * (1.0 + float(lam @ lam)) for s in range(t0, t1))
        if j1 > j0 - stage + sigma * dist + TOL * max(1.0, abs(j0)):
            dec.fail(t1)
    for c in (trig, feas, term, dec):
        checks[c.name] = c
    base = ["w in W", "no loss", "plans on time", "x(0) feasible"]
    guarantees = [
        Guarantee("trigger rule (2.17)", base, "trigger rule (2.17)"),
        Guarantee("constraint satisfaction", base, "constraints"),
        Guarantee("recursive feasibility", base + [literal.name], "recursive feasibility"),
        Guarantee("terminal set Z_f", base, "terminal set"),
        Guarantee("value decrease (2.11), ISS-type bound", base + [literal.name], "value decrease (2.11)"),
    ]
    if d.scn.controller == "periodic":
        guarantees = [g for g in guarantees if g.name != "trigger rule (2.17)"]
    return checks, guarantees


# -- chapter 3 -----------------------------------------------------------------------------------
def _offsets(plan: Plan, K: np.ndarray, H: int, N: int) -> np.ndarray:
    """The decision c of a plan: u_j for j < H, u_j - K x*_j after (the policy of chapter 3)."""
    u, xs = np.asarray(plan.inputs, float)[:N], np.asarray(plan.nominal, float)[:N]
    c = u.copy()
    for j in range(H, N):
        c[j] = u[j] - K @ xs[j]
    return c.reshape(-1)


def _scenario_premise(d: AuditData) -> Check:
    """``d in the scenario set``: the nonlinear max covers constant vertex sequences only."""
    c = Check("d in the scenario set", note="the max is over constant vertex sequences of D (controller/nonlinear_minmax.py)")
    law = getattr(d.scn.opts, "parameter_law", "uniform")
    lo, hi = d.scn.model.disturbance_box
    for t, plan, nxt in _intervals(d):
        block = d.w[t:min(nxt, d.steps)]
        at_vertex = np.all(np.isclose(block, lo) | np.isclose(block, hi), axis=1)
        constant = bool(np.all(np.abs(block - block[:1]) <= 1e-15)) if len(block) else True
        if not (constant and np.all(at_vertex)) or law not in ("nominal", "low", "high"):
            c.fail(t)
            break
    return c


def audit_ch3(d: AuditData, build: Callable[[Scenario], Any]) -> tuple[dict[str, Check], list[Guarantee]]:
    """The chapter-3 checks and guarantees (module docstring)."""
    from controller.minmax import choose_horizon

    nonlinear = d.scn.controller in CH3_NONLINEAR_FAMILIES
    probe = build(d.scn)
    x0_ok = probe.step(0, d.x[0]).plan.status == "optimal"
    replay = build(d.scn)
    checks = premise_checks(d, x0_ok)
    checks["constraints"] = constraint_check(d)
    feas, rule, cost, isps = (Check("feasibility"), Check("H* by the rule"), Check("realised cost <= worst case"),
                              Check("ISpS decrease"))
    N = d.scn.N
    K = np.asarray(probe.K, float)
    beta = float(getattr(probe, "beta", None) or getattr(getattr(probe, "settings", None), "beta", 1.0))
    if nonlinear:
        h_rule, tie = probe.h_rule, 1e-9
        sigma = float(probe.sigma)
        vb = np.max(np.sum(np.maximum(np.abs(d.scn.model.disturbance_box[0]), np.abs(d.scn.model.disturbance_box[1])) ** 2))
    else:
        h_rule, tie = probe.settings.h_rule, probe.settings.tie_tol
        sigma = float(probe.sigma)
        V = d.scn.disturbance_set
        verts = V.vertices()
        vb = float(np.max(np.sum(verts ** 2, axis=1)))
    Q, R = d.scn.Q, d.scn.R
    values: list[tuple[int, float, int]] = []
    for t, plan, nxt in _intervals(d):
        x = np.asarray(plan.nominal[0], float)  # the state the problem was solved at
        H = int(plan.horizon)
        if plan.status != "optimal":
            feas.fail(t)
            replay.step(t, x)
            continue
        c = _offsets(plan, K, H, N)
        if nonlinear:
            got = probe._evaluate_points(x, [(c, H)])[0]
            # every scenario within its constraints, and the plan's prediction the nominal scenario's
            ok = got[8] <= 1e-7 and _close(plan.nominal[:N + 1], got[5][0])
        else:
            tab = probe.tables.get(H)
            ok = (tab is not None and bool(np.all(tab.Ac @ c <= tab.bc - tab.Ax @ x + TOL * np.maximum(1.0, np.abs(tab.bc))))
                  and _close(plan.nominal[:N + 1], (tab.Sx @ x + tab.Su @ c).reshape(N + 1, -1)))
        if not ok:
            feas.fail(t)
        replay.step(t, x)
        sols = [s for s in replay.last_solutions]
        try:
            if choose_horizon(sols, h_rule, tie, getattr(replay, "origin_values", None)).H != H:
                rule.fail(t)
        except Exception:  # noqa: BLE001 - no H feasible on the replay: the rule has nothing to choose
            rule.fail(t)
        realised = sum((1.0 / beta if j < H else 1.0) * float(d.x[t + j] @ Q @ d.x[t + j] + d.u[t + j] @ R @ d.u[t + j])
                       for j in range(min(H, d.steps - t)))
        if realised > float(plan.cost) + TOL * max(1.0, abs(float(plan.cost))):
            cost.fail(t)
        values.append((t, float(plan.cost), H))
    for (t0, j0, H0), (t1, j1, _) in zip(values, values[1:]):
        stage = sum((1.0 / beta) * float(d.x[s] @ Q @ d.x[s] + d.u[s] @ R @ d.u[s]) for s in range(t0, t1))
        if j1 > j0 - stage + (t1 - t0) * sigma * vb + TOL * max(1.0, abs(j0)):
            isps.fail(t1)
    for c_ in (feas, rule, cost, isps):
        checks[c_.name] = c_
    base = ["w in W", "no loss", "plans on time", "x(0) feasible"]
    if nonlinear:
        sc = _scenario_premise(d)
        checks[sc.name] = sc
        base = base + [sc.name]
    guarantees = [Guarantee("constraint satisfaction", base, "constraints"),
                  Guarantee("feasibility", base, "feasibility"),
                  Guarantee("H* chosen by the rule", ["plans on time", "no loss"], "H* by the rule")]
    if nonlinear or probe.settings.worst_case:
        # the min-max scheme's: its plan's value is a worst case (the tube baseline's is nominal)
        guarantees += [Guarantee("realised cost <= predicted worst case", base, "realised cost <= worst case"),
                       Guarantee("ISpS decrease (reconstructed)", base, "ISpS decrease")]
    return checks, guarantees


# -- classic baselines ---------------------------------------------------------------------------
def audit_classic(d: AuditData) -> tuple[dict[str, Check], list[Guarantee]]:
    """The classic baselines' checks: the rule fired exactly when it should, and constraints."""
    checks = premise_checks(d, True)
    checks["constraints"] = constraint_check(d)
    rule = Check("relative rule")
    opts = d.scn.opts
    for t, plan, nxt in _intervals(d):
        H = int(plan.horizon)
        if d.scn.controller == "etc-relative":
            rel = plan.relative
            for s in range(t + 1, min(t + H, d.steps)):
                fires = rel.fires(d.x[s])
                sent = d.reason[s] is not None
                if fires != sent:
                    rule.fail(s)
                if sent:
                    break
        elif d.scn.controller == "stc-lqr":
            rel = plan.relative or RelativeRule(opts.sigma, opts.norm, np.asarray(plan.nominal[0], float))
            want = next((i for i in range(1, opts.max_interval) if rel.fires(plan.nominal[i])), opts.max_interval)
            if H != want:
                rule.fail(t)
        else:  # periodic-h
            if H != opts.h:
                rule.fail(t)
    checks[rule.name] = rule
    base = ["no loss", "plans on time"]
    return checks, [Guarantee("the rule fired exactly when it should", base, "relative rule"),
                    Guarantee("constraint satisfaction", ["w in W"] + base, "constraints")]


def audit_recording(rec, build: Callable[[Scenario], Any] | None = None) -> dict:
    """The audit of one recording: ``{"recording", "controller", "guarantees", "unexplained"}``.

    Parameters
    ----------
    rec : Recording
        :func:`recordings.mcap_io.read_recording` of the file.
    build : callable, optional
        ``Scenario -> Controller`` for the re-solves (default: the cached design's controller,
        :func:`network.design_cache.cached_controller`).

    Returns
    -------
    dict
        ``guarantees``: one dict per guarantee (:meth:`Guarantee.report`), ``unexplained``:
        how many broke with no premise broken by then, ``checks``: each check's failing steps
        (at most 20 listed) and count.
    """
    if build is None:
        from network.design_cache import cached_controller

        build = cached_controller
    d = audit_data(rec)
    fam = d.scn.controller
    if fam in CH2_FAMILIES:
        checks, guarantees = audit_ch2(d, build)
    elif fam in CH3_LINEAR_FAMILIES or fam in CH3_NONLINEAR_FAMILIES:
        checks, guarantees = audit_ch3(d, build)
    elif fam in RELATIVE_FAMILIES or fam in SAMPLED_CH2_FAMILIES:
        checks, guarantees = audit_classic(d)
    else:
        raise ValueError(f"no guarantees declared for controller {fam!r}")
    reports = [g.report(checks) for g in guarantees]
    unexplained = sum(1 for r in reports if not r["held"] and r["explained_by"] is None)
    return {"recording": str(rec.path), "controller": fam, "steps": d.steps, "guarantees": reports,
            "unexplained": unexplained,
            "checks": {c.name: {"failed_steps": sorted(set(c.failed))[:20], "count": len(set(c.failed)),
                                **({"note": c.note} if c.note else {})} for c in checks.values()}}


def verdict(audit: dict) -> str:
    """The one-line verdict ``ncs analyze`` prints."""
    broken = [g for g in audit["guarantees"] if not g["held"]]
    if not broken:
        return f"audit: all {len(audit['guarantees'])} guarantees held"
    parts = [f"{g['name']} broke at step {g['first_broken_step']} "
             f"({'explained by ' + g['explained_by'] if g['explained_by'] else 'UNEXPLAINED'})" for g in broken]
    return f"audit: {len(broken)} of {len(audit['guarantees'])} broke, {audit['unexplained']} unexplained: " + "; ".join(parts)


LANE_HELD, LANE_PREMISE_BROKEN, LANE_BROKEN = 0, 1, 2
"""The values of a guarantee's lane in ``ncs replay``: held, a premise broken, the guarantee broken."""


def lanes(audit: dict) -> dict[str, np.ndarray]:
    """One lane per guarantee, one value per step (:data:`LANE_HELD`, ...), for ``ncs replay``.

    Parameters
    ----------
    audit : dict
        :func:`audit_recording` of a recording.

    Returns
    -------
    dict
        Guarantee name -> int array of shape (steps,): 2 from its first broken step on, else 1
        from the first step where one of its premises broke, else 0.
    """
    T = int(audit["steps"])
    t = np.arange(T)
    firsts = {name: (c["failed_steps"][0] if c["count"] else None) for name, c in audit["checks"].items()}
    out = {}
    for g in audit["guarantees"]:
        lane = np.full(T, LANE_HELD, dtype=np.int64)
        premise = [firsts[p] for p in g["premises"] if firsts.get(p) is not None]
        if premise:
            lane[t >= min(premise)] = LANE_PREMISE_BROKEN
        if g["first_broken_step"] is not None:
            lane[t >= g["first_broken_step"]] = LANE_BROKEN
        out[g["name"]] = lane
    return out
