"""The user systems of tests/systems over real processes: run == simulate, verify, replay.

Route: ``ncs run`` (four processes over Zenoh, virtual time, perfect network) against the
single-process ``simulate`` of the same scenario and seed — trigger instants and states equal
exactly —; then ``ncs verify`` re-drives a fresh controller and plant loop from the recording
(exit 0), and the Rerun export read back through ``rerun.chunk.RrdReader`` holds the run's
states. The reference takes its controller from the design cache (``network.design_cache``),
as the nodes do: the design is computed once (the mass chain's takes about 15 s), and what is
compared is the co-simulation, not two designs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from controller.scenario import load_scenario
from plant.simulation import simulate

SYSTEMS = Path(__file__).resolve().parent / "systems"
STEPS = 60

pytestmark = pytest.mark.slow


NONLINEAR = ["pendulum", "inverted-pendulum", "van-der-pol", "motor-pendulum"]  # [model] files (chapter 3)


@pytest.mark.parametrize("name", ["double-integrator", "triple-integrator", "two-carts", "cart-pole",
                                  "stable-2d", "mass-chain", *NONLINEAR])
def test_user_system_runs_over_processes_as_simulated_and_verifies_and_replays(name, tmp_path, capsys):
    from network.cli.replay import load_run
    from network.cli.verify import verify_file
    from network.design_cache import cached_controller
    from network.launcher import RunConfig, run
    from recordings.mcap_io import plant_trajectory, read_recording
    from recordings.replay_rerun import export_rrd

    spec = str(SYSTEMS / f"{name}.toml")
    scn = load_scenario(spec)
    ref = simulate(scn, seed=0, steps=STEPS, controller=cached_controller(scn))
    got = run(RunConfig(scenario=spec, seed=0, steps=STEPS, out=str(tmp_path), watchdog_s=120.0))
    assert got["trigger_times"] == ref.trigger_times
    assert got["constraint_violations"] == 0 and got["infeasible_solves"] == 0
    rec_path = Path(got["recording"])
    tr = plant_trajectory(read_recording(rec_path))
    assert np.array_equal(tr["x"], ref.x) and np.array_equal(tr["u"], ref.u)
    res = verify_file(rec_path)
    assert res.ok, res.first.line()
    rrd = tmp_path / f"{name}.rrd"
    export_rrd(load_run(rec_path), rrd)
    from rerun.chunk import RrdReader

    entities = {chunk.entity_path.lstrip("/") for chunk in RrdReader(rrd).stream()}
    assert any(e.startswith("plant/state") for e in entities), sorted(entities)
    from network.cli import main as ncs

    capsys.readouterr()
    assert ncs(["analyze", str(rec_path)]) == 0
    assert name in capsys.readouterr().out
