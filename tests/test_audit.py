"""``ncs audit``: every golden audits with nothing unexplained, and every planted break is named.

Routes: recordings altered by hand at a chosen step (a state moved out of its threshold set, a
disturbance outside W, a plan's input changed), whose expected verdict is known by
construction (the step and the check the alteration targets); a wrong controller (its plans'
inputs negated, loaded through ``--controller-factory``) run over real processes on a perfect
network, which no premise explains; and runs of the README's network conditions (bursty loss,
delay) in the in-process engine, which the premise that broke must explain.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from network.cli import main as ncs
from recordings.audit import audit_recording
from recordings.make_golden import GOLDEN_DIR
from recordings.mcap_io import read_recording

GOLDENS = sorted(GOLDEN_DIR.glob("*.mcap"))


def _rewrite(src: Path, dst: Path, alter) -> Path:
    """test_golden's copy of a recording through ``alter``, returning the copy's path."""
    from test_golden import _rewrite as rewrite

    rewrite(src, dst, alter)
    return dst


def _guarantee(audit: dict, name: str) -> dict:
    return next(g for g in audit["guarantees"] if g["name"] == name)


@pytest.mark.parametrize("path", GOLDENS, ids=lambda p: p.stem)
def test_every_golden_audits_with_nothing_unexplained(path):
    audit = audit_recording(read_recording(path))
    assert audit["unexplained"] == 0, [g for g in audit["guarantees"] if not g["held"]]
    assert all(set(g) == {"name", "premises", "premises_held", "held", "first_broken_step", "explained_by"}
               for g in audit["guarantees"])


def _telemetry_alter(step: int, field: str, value):
    def alter(topic, data):
        if topic.endswith("plant/telemetry") and int(data["t0"]) <= step < int(data["t1"]):
            data = dict(data)
            rows = [list(r) for r in data[field]]
            rows[step - int(data["t0"])] = [float(v) for v in value]
            data[field] = rows
            return data
        return None
    return alter


def test_a_state_moved_out_of_its_threshold_set_breaks_the_trigger_rule_unexplained(tmp_path, capsys):
    """Step 1 of ch2-event is inside the plan of step 0 with no measurement (a hand reading of the
    golden); moving x(1) by 3 in x1 puts its deviation outside T_1 (|e| far beyond W's 0.2)."""
    src = GOLDEN_DIR / "ch2-event.mcap"
    rec = read_recording(src)
    tel = next(m.data for m in rec.on("plant/telemetry") if int(m.data["t0"]) == 0)
    assert tel["trigger"][1] is None  # no measurement at step 1
    x1 = np.array(tel["x"][1]) + np.array([0.0, 3.0])
    bad = _rewrite(src, tmp_path / "moved.mcap", _telemetry_alter(1, "x", x1))
    audit = audit_recording(read_recording(bad))
    g = _guarantee(audit, "trigger rule (2.17)")
    assert (g["held"], g["first_broken_step"], g["explained_by"]) == (False, 1, None)
    assert audit["unexplained"] >= 1
    assert ncs(["audit", str(bad)]) == 1
    assert "UNEXPLAINED" in capsys.readouterr().out


def test_a_disturbance_outside_w_is_named_as_the_broken_premise(tmp_path):
    """w(7) = (0.5, 0) is outside W = [-0.2, 0.2]^2: the premise ``w in W`` fails at step 7, and
    only there."""
    src = GOLDEN_DIR / "ch2-event.mcap"
    bad = _rewrite(src, tmp_path / "w.mcap", _telemetry_alter(7, "w", [0.5, 0.0]))
    audit = audit_recording(read_recording(bad))
    assert audit["checks"]["w in W"]["failed_steps"] == [7]
    assert all(not g["premises_held"] for g in audit["guarantees"])


def test_a_tampered_plan_fails_its_own_problems_constraints(tmp_path):
    """The second plan of ch3-self with its first input set to 4.5 (inside U, so the plant's
    checks pass): its offsets no longer give its nominal prediction, so it does not satisfy its
    own problem; the audit does not take the recorded status on trust."""
    src = GOLDEN_DIR / "ch3-self.mcap"
    seen = {}

    def alter(topic, data):
        if topic.endswith("tx/downlink/plan") and data["seq"] == 1:
            data = dict(data, plan=dict(data["plan"]))
            data["plan"]["inputs"] = [list(r) for r in data["plan"]["inputs"]]
            data["plan"]["inputs"][0][0] = 4.5
            seen["t"] = data["plan"]["t"]
            return data
        return None

    bad = _rewrite(src, tmp_path / "plan.mcap", alter)
    audit = audit_recording(read_recording(bad))
    g = _guarantee(audit, "feasibility")
    assert (g["held"], g["first_broken_step"], g["explained_by"]) == (False, seen["t"], None)


NEGATED = '''
import dataclasses

from network.design_cache import cached_controller


class Negated:
    """The scenario's own controller with every plan's inputs negated (a wrong controller)."""

    def __init__(self, inner):
        self.inner = inner

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def step(self, t, x, u_ahead=None):
        d = self.inner.step(t, x, u_ahead)
        return dataclasses.replace(d, plan=dataclasses.replace(d.plan, inputs=-d.plan.inputs))


def build(scn):
    return Negated(cached_controller(scn))
'''


@pytest.mark.slow
def test_a_wrong_controller_over_a_perfect_network_is_unexplained_and_exit_1(tmp_path):
    factory = tmp_path / "negated.py"
    factory.write_text(NEGATED)
    run = subprocess.run([sys.executable, "-m", "network.cli", "run", "ch3-self", "--steps", "40", "--out",
                          str(tmp_path), "--run-id", "negated", "--controller-factory", f"{factory}:build", "--json"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode in (0, 1), run.stderr
    rec = tmp_path / "negated.mcap"
    out = subprocess.run([sys.executable, "-m", "network.cli", "audit", str(rec), "--json"], capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 1, out.stderr
    audit = json.loads(out.stdout)
    assert audit["unexplained"] >= 1
    broken = {g["name"]: g for g in audit["guarantees"] if not g["held"]}
    assert broken["feasibility"]["explained_by"] is None and broken["feasibility"]["first_broken_step"] == 0
    assert all(g["premises_held"] for g in audit["guarantees"])  # the network was perfect


@pytest.mark.parametrize("network, premise", [
    ({"loss": 0.2, "loss_model": "gilbert-elliott", "burst_len": 4}, "no loss"),
    ({"delay_ms": 4.0}, "plans on time"),
])
def test_the_network_runs_are_explained_by_the_premise_that_broke(network, premise, tmp_path):
    """The README's network conditions on ch2-event (in process: what ncs run records)."""
    from controller.scenario import builtin
    from recordings.virtual_run import in_process_summary

    scn = builtin("ch2-event").replace(network=network)
    path = tmp_path / "run.mcap"
    in_process_summary(scn, 0, 300, record=path)
    audit = audit_recording(read_recording(path))
    broken = [g for g in audit["guarantees"] if not g["held"]]
    assert broken, "the network broke nothing"
    assert audit["unexplained"] == 0
    assert _guarantee(audit, "constraint satisfaction")["explained_by"] in (premise, None)
    assert any(g["explained_by"] == premise for g in broken)


def test_a_foreign_file_is_one_line_and_exit_2(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_text("not an mcap")
    r = subprocess.run([sys.executable, "-m", "network.cli", "audit", str(p)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1


def test_ncs_analyze_prints_the_audits_verdict(capsys):
    """Route: ncs audit's own JSON of the same recording, against analyze's last line."""
    path = GOLDEN_DIR / "ch2-event-delay-loss.mcap"
    assert ncs(["analyze", str(path)]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    audit = audit_recording(read_recording(path))
    broken = [g for g in audit["guarantees"] if not g["held"]]
    assert last.startswith(f"audit: {len(broken)} of {len(audit['guarantees'])} broke, 0 unexplained")
    for g in broken:
        assert f"{g['name']} broke at step {g['first_broken_step']} (explained by {g['explained_by']})" in last
    assert ncs(["analyze", str(path), "--no-audit"]) == 0
    assert "audit:" not in capsys.readouterr().out


def test_ncs_replay_draws_a_lane_per_guarantee_and_marks_where_one_breaks(tmp_path):
    """Route: the golden's audit read by hand -- on ch2-event-delay-loss the premise "plans on
    time" breaks at step 0 and the trigger rule at step 1, so its lane is 1 at step 0 and 2
    from step 1; the terminal-set guarantee never breaks while its premises do (lane 1 from 0).
    Read back through Rerun's RrdReader (data) and the blueprint's views (test_replay_rerun's
    readers)."""
    from test_replay_rerun import blueprint_back, read_back, scalars

    path = GOLDEN_DIR / "ch2-event-delay-loss.mcap"
    rrd = tmp_path / "a.rrd"
    assert ncs(["replay", str(path), "--rrd", str(rrd)]) == 0
    data = read_back(rrd)
    trig = scalars(data["audit/trigger_rule_2_17"])
    assert trig[0] == 1 and set(trig[1:]) == {2}
    assert set(scalars(data["audit/terminal_set_z_f"])) == {1}
    marks = data["audit/broken"]
    assert 1 in marks["step"]
    texts = [t[0] if isinstance(t, list) else t for t in marks["TextLog:text"]]
    assert any(t.startswith("trigger rule (2.17) broke at step 1 (explained by plans on time)") for t in texts)
    views = blueprint_back(rrd)
    audit = audit_recording(read_recording(path))
    for g in audit["guarantees"]:
        assert f"{g['name']}: 0 held, 1 premise broken, 2 broken" in views
    rrd2 = tmp_path / "b.rrd"
    assert ncs(["replay", str(path), "--rrd", str(rrd2), "--no-audit"]) == 0
    assert not any(k.startswith("audit/") for k in read_back(rrd2))
