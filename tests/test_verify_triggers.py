"""``ncs verify`` checks when the plant sent: forged trigger instants are named.

Route: recordings made by a plant whose trigger rule is wrong in a known way (the threshold
test from plan step 2 instead of 1; a rule that never fires on a threshold) but that are
otherwise self-consistent — every plan is what the controller computes for the measurement it
answers, every state follows from the recorded inputs — so only the trigger check can tell.
The expected step is found by hand from the two runs: the first step at which the faithful
and the forged loops differ.
"""

from __future__ import annotations

import numpy as np
import pytest

from controller.registry import build_controller
from controller.scenario import builtin
from plant import plan_buffer
from network.cli.verify import verify_file
from network.messages import FORMAT_VERSION
from plant.simulation import simulate
from recordings.run_data import messages_from_trajectory
from recordings.verify import verify_messages
from recordings.make_golden import GOLDEN_TOLERANCE

STEPS = 120


def _recording(scn, traj):
    return messages_from_trajectory(scn, traj, seed=0)


def _verify(msgs):
    return verify_messages(msgs, format_version=FORMAT_VERSION)


def _forged_run(monkeypatch, rule):
    """simulate() with PlanBuffer.trigger_reason replaced by ``rule(original, self, t, x)``."""
    original = plan_buffer.PlanBuffer.trigger_reason
    monkeypatch.setattr(plan_buffer.PlanBuffer, "trigger_reason",
                        lambda self, t, x: rule(original, self, t, x))
    scn = builtin("ch2-event").replace(steps=STEPS)
    traj = simulate(scn, seed=0, steps=STEPS, controller=build_controller(scn))
    monkeypatch.setattr(plan_buffer.PlanBuffer, "trigger_reason", original)
    return scn, traj


def _from_step_2(original, self, t, x):
    reason = original(self, t, x)
    if reason == plan_buffer.REASON_THRESHOLD and t - self.plan.t == 1:
        return None  # the planted bug: the threshold is tested from plan step 2 only
    return reason


def test_a_faithful_recording_passes_the_trigger_check():
    """Route: the run's trigger instants checked here against the rule (2.14) by numpy, from
    each plan's own sets and the recorded states (issue 32: the test had the same loop on both
    sides). Between two sampling instants t_k < t_k+1 every deviation e = x(t) - x̂_i (i = t - t_k)
    satisfies G_i e <= g_i; at t_k+1 it leaves T_i (reason threshold) or i = H (exhausted).
    On that recording, verify's trigger check, which re-drives the plant loop, must agree."""
    scn = builtin("ch2-event").replace(steps=STEPS)
    traj = simulate(scn, seed=0, steps=STEPS)
    times = [*traj.trigger_times, STEPS]
    assert len(traj.plans) == len(traj.trigger_times)
    reasons = {"threshold": 0, "exhausted": 0}
    for k, plan in enumerate(traj.plans):
        for t in range(times[k] + 1, min(times[k + 1], STEPS - 1) + 1):
            i = t - times[k]
            inside = i < plan.horizon and bool(np.all(plan.G[i - 1] @ (traj.x[t] - plan.nominal[i])
                                                       <= plan.g[i - 1] + 1e-9))
            if t < times[k + 1]:
                assert inside, (t, i)
            else:
                assert not inside, (t, i)
                reason = "exhausted" if i == plan.horizon else "threshold"
                assert traj.trigger_reasons[k + 1] == reason
                reasons[reason] += 1
    assert reasons["threshold"] > 0 and reasons["exhausted"] > 0  # both rules were exercised
    res = _verify(_recording(scn, traj))
    assert res.ok, res.first.line()
    assert res.counts["plans"] == len(traj.plans) and res.counts["states"] == STEPS


def test_a_threshold_tested_from_plan_step_2_is_named_at_the_first_skipped_trigger(monkeypatch):
    """The forged plant skips every threshold trigger at plan step 1: the first step where the
    faithful run sent and the forged one did not is the step verify must name."""
    scn, forged = _forged_run(monkeypatch, _from_step_2)
    faithful = simulate(scn, seed=0, steps=STEPS)
    first = next(t for t in faithful.trigger_times if t not in forged.trigger_times)
    res = _verify(_recording(scn, forged))
    assert not res.ok
    d = next(d for d in res.divergences if d.check == "trigger")
    assert d.time == first and d.replayed == "threshold" and d.recorded is None
    assert "missing measurement" in d.detail and "outside its trigger set T_1" in d.detail
    assert "x = " in d.detail and f"plan of step {first - 1}" in d.detail


def test_a_measurement_sent_without_reason_is_named(monkeypatch):
    """The forged plant also sends at step 3 whatever the state: a threshold measurement whose
    deviation is inside the set (the faithful run does not send at step 3: checked)."""
    faithful = simulate(builtin("ch2-event").replace(steps=STEPS), seed=0, steps=STEPS)
    extra = next(t for t in range(1, 20) if t not in faithful.trigger_times)

    def also_at_extra(original, self, t, x):
        reason = original(self, t, x)
        return plan_buffer.REASON_THRESHOLD if reason is None and t == extra else reason

    scn, forged = _forged_run(monkeypatch, also_at_extra)
    res = _verify(_recording(scn, forged))
    d = next(d for d in res.divergences if d.check == "trigger")
    assert d.time == extra and d.recorded == "threshold" and d.replayed is None
    assert "sent without reason" in d.detail and "inside its trigger set" in d.detail


@pytest.mark.parametrize("name", ["ch2-event-loss", "ch2-event-comp-delay-loss", "ch3-self-loss"])
def test_lossy_and_compensated_goldens_pass_the_trigger_check(name):
    """Route: the goldens were made by the plant node over Zenoh (recovery after loss, the
    delay-aware start-up): the re-driven loop must agree with every one of their instants."""
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "recordings" / "golden" / f"{name}.mcap"
    if not path.exists():
        pytest.skip(f"no golden {name}")
    res = verify_file(path, GOLDEN_TOLERANCE)
    assert res.ok, res.first.line()
    assert not [d for d in res.divergences if d.check == "trigger"]
