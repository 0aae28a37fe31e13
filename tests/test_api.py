"""The Python API of each folder (``controller``, ``plant``, ``network``, ``recordings``).

Routes: the frame against the trajectory of :func:`plant.simulation.simulate` itself; a golden
recording's frame against the simulation of its own scenario and seed (the recording was made
over real processes, so the two come from different code paths that the project holds equal);
Jp recomputed with numpy from the frame's columns; overrides against the same scenario
written out as TOML by hand.
"""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import controller
import network
import plant
import recordings
from controller.errors import NcsError, ScenarioError, UsageError
from recordings.make_golden import GOLDEN_DIR
from recordings.mcap_io import read_recording

SYSTEMS = Path(__file__).resolve().parent / "systems"


def test_importing_the_four_folders_loads_neither_cvxpy_nor_zenoh():
    code = ("import sys, controller, plant, network, recordings\n"
            "print(sorted(m for m in ('cvxpy', 'zenoh', 'scipy', 'numba', 'sympy', 'pandas', 'mcap', 'rerun') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[]"


def test_each_folder_exports_its_names():
    assert callable(controller.load_scenario) and callable(controller.design)
    assert callable(plant.simulate) and callable(network.run) and callable(network.sweep)
    assert callable(recordings.read) and recordings.Result.__name__ == "Result"
    with pytest.raises(AttributeError):
        controller.no_such_name  # noqa: B018


def test_dotted_overrides_equal_the_same_scenario_written_as_a_file(tmp_path):
    """Route: the overrides written into a TOML file over the built-in by hand."""
    got = controller.load_scenario("ch2-event", steps=120, **{"network.loss": 0.1, "options.qp_solver": "osqp"})
    path = tmp_path / "s.toml"
    path.write_text('base = "ch2-event"\nsteps = 120\n[network]\nloss = 0.1\n[options]\nqp_solver = "osqp"\n')
    want = controller.load_scenario(str(path))
    assert got.to_dict() == want.to_dict()
    with pytest.raises(ScenarioError, match="options.beta"):
        controller.load_scenario("ch3-self", **{"options.beta": 0.5})


def test_the_frame_is_the_trajectory_one_row_per_step():
    """Route: the arrays of plant.simulation.simulate for the same scenario and seed."""
    from network.design_cache import cached_controller
    from plant.simulation import simulate

    scn = controller.load_scenario("ch2-event", steps=80)
    traj = simulate(scn, seed=3, controller=cached_controller(scn))
    f = plant.simulate(scn, seed=3).frame()
    assert list(f.columns) == ["t", "time_s", "x0", "x1", "u0", "w0", "w1", "triggered", "reason", "plan_t", "source"]
    assert len(f) == 80 and f["t"].tolist() == list(range(80))
    np.testing.assert_array_equal(f[["x0", "x1"]].to_numpy(), traj.x[:80])
    np.testing.assert_array_equal(f[["u0"]].to_numpy(), traj.u)
    np.testing.assert_array_equal(f[["w0", "w1"]].to_numpy(), traj.w)
    assert f.index[f["triggered"]].tolist() == traj.trigger_times
    assert f.loc[f["triggered"], "reason"].tolist() == traj.trigger_reasons
    assert f["reason"][~f["triggered"]].isna().all()
    assert f["source"].tolist() == traj.sources and f["plan_t"].tolist() == traj.plan_t
    np.testing.assert_allclose(f["time_s"], np.arange(80) * 0.01, rtol=0, atol=1e-15)


def test_jp_from_the_frame_equals_the_summary():
    """Route: (1/T) sum x'Qx + u'Ru with numpy on the frame's columns (Q = I, R = 1 here)."""
    res = plant.simulate("ch2-event", seed=0, steps=200)
    f = res.frame()
    x, u = f[["x0", "x1"]].to_numpy(), f[["u0"]].to_numpy()
    jp = float(np.mean(np.sum(x * x, axis=1) + np.sum(u * u, axis=1)))
    assert jp == pytest.approx(res.summary["Jp"], rel=1e-12)
    assert res.summary["solves"] == int(f["triggered"].sum())


def test_a_model_names_its_columns():
    res = plant.simulate(str(SYSTEMS / "pendulum.toml"), seed=0, steps=30)
    f = res.frame()
    assert {"theta", "omega", "tau"} <= set(f.columns)
    assert f["theta"].equals(f["x0"]) and f["tau"].equals(f["u0"])


GOLDENS = sorted(GOLDEN_DIR.glob("*.mcap"))


@pytest.mark.parametrize("path", GOLDENS, ids=lambda p: p.stem)
def test_a_goldens_frame_equals_the_simulation_it_came_from(path):
    """Route: the golden was recorded over real processes (ncs run); its scenario and seed,
    simulated in this process (over the in-process network engine where the golden's network
    delays or drops), give the same frame, column by column, and the same messages."""
    got = recordings.read(path)
    seed = int(read_recording(path).metadata["seed"])
    want = plant.simulate(got.scenario, seed=seed, steps=got.steps)
    pd.testing.assert_frame_equal(got.frame(), want.frame(), check_exact=True)
    pd.testing.assert_frame_equal(got.messages(), want.messages(), check_exact=True)
    assert got.recording == path and got.summary["steps"] == got.steps


def test_errors_are_the_projects_never_system_exit(tmp_path):
    with pytest.raises(ScenarioError):
        controller.load_scenario("no-such-scenario")
    with pytest.raises(UsageError):
        recordings.read(tmp_path / "missing.mcap")
    (tmp_path / "x.mcap").write_text("not a recording")
    with pytest.raises(NcsError):
        recordings.read(tmp_path / "x.mcap")


def test_design_returns_the_cached_design_and_its_report():
    """Route: the thesis' sigma = 8186.2 of (2.46) (SPEC). Tolerance 0.1: the thesis prints one
    decimal, truncated (the LMI's minimum is 8186.27, which would round to 8186.3)."""
    d = controller.design("ch2-event")
    assert 8186.2 <= d.report["sigma"] < 8186.3
    assert len(d.design_hash) == 64 and d.cached in (True, False)
    assert controller.design("ch2-event").cached is True


def test_sweep_returns_the_results_table(tmp_path):
    """Route: the spec's own size: 2 loss values x 2 seeds = 4 rows, the grid's values as columns."""
    df = network.sweep({"scenarios": ["ch2-event"], "seeds": "0-1", "steps": 30,
                        "grid": {"network.loss": [0.0, 0.2]}}, out=tmp_path / "sw", workers=1)
    assert isinstance(df, pd.DataFrame) and len(df) == 4
    assert sorted(df["network.loss"].unique().tolist()) == [0.0, 0.2]
    assert set(df["seed"]) == {0, 1} and (df["status"] == "ok").all()


@pytest.mark.slow
def test_run_over_processes_gives_the_frame_and_messages_of_the_simulation(tmp_path):
    """Route: plant.simulate of the same scenario and seed (one process, no Zenoh)."""
    scn = controller.load_scenario(str(SYSTEMS / "van-der-pol.toml"), steps=40)
    got = network.run(scn, seed=2, out=tmp_path)
    assert got.recording.exists() and got.summary["recording"] == str(got.recording)
    want = plant.simulate(scn, seed=2)
    pd.testing.assert_frame_equal(got.frame(), want.frame(), check_exact=True)
    pd.testing.assert_frame_equal(got.messages(), want.messages(), check_exact=True)
    lossy = network.run("ch2-event", seed=1, steps=40, out=tmp_path, loss=0.3)
    m = lossy.messages()
    assert (m["delivered"] == False).any()  # noqa: E712  (the shim's drops)
    assert lossy.summary["transmissions"]["uplink"]["dropped"] == int((~m.loc[m.link == "uplink", "delivered"].astype(bool)).sum())


@pytest.mark.parametrize("fmt", ["parquet", "csv"])
def test_ncs_export_writes_the_frame(fmt, tmp_path, capsys):
    """Route: the file read back by pyarrow (parquet) or the csv module, against the API's frame."""
    from network.cli import main as ncs

    rec = GOLDEN_DIR / "ch2-event-loss.mcap"
    out = tmp_path / f"f.{fmt}"
    assert ncs(["export", str(rec), "--format", fmt, "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    want = recordings.read(rec).frame()
    if fmt == "parquet":
        import pyarrow.parquet as pq

        table = pq.read_table(out)
        assert table.column_names == list(want.columns)
        np.testing.assert_array_equal(np.asarray(table.column("x0")), want["x0"].to_numpy())
        assert table.column("reason").to_pylist() == want["reason"].tolist()
    else:
        import csv

        rows = list(csv.DictReader(out.open()))
        assert len(rows) == len(want) and list(rows[0]) == list(want.columns)
        assert [float(r["u0"]) for r in rows] == want["u0"].tolist()  # repr of a float reads back exactly
        assert [r["triggered"] == "True" for r in rows] == want["triggered"].tolist()


def test_ncs_export_of_a_missing_file_is_one_line_and_exit_2(tmp_path):
    r = subprocess.run([sys.executable, "-m", "network.cli", "export", str(tmp_path / "none.mcap")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("module", ["controller", "plant", "network.api"])
def test_the_documented_examples_run(module):
    """The Examples sections of the API's docstrings, run by doctest (their printed results are the expectation)."""
    import doctest
    import importlib

    mod = importlib.import_module(module)
    finder = doctest.DocTestFinder(exclude_empty=True)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    tests = [t for t in finder.find(mod, module, globs={}) if t.examples]
    assert tests, f"{module} documents no example"
    for t in tests:
        runner.run(t)
    assert runner.summarize(verbose=False).failed == 0


def test_network_sweep_stays_the_function_after_the_sweep_engine_is_imported():
    """The engine's package is network.sweeps: importing it binds network.sweeps, not network.sweep."""
    import network.sweeps.runner  # noqa: F401

    assert network.sweep.__module__ == "network.api" and callable(network.sweep)


def test_a_sweep_keeps_frames_and_audit_columns(tmp_path):
    """Route: plant.simulate of each configuration's own scenario and seed (the sweep runs them
    in its in-process engine); the audit columns against ncs audit's own verdict of a run
    recorded by the same sweep."""
    from network.cli.sweep import sweep as cli_sweep
    from network.sweeps.spec import expand, load_spec
    from recordings.audit import audit_recording

    spec = tmp_path / "s.toml"
    spec.write_text('scenarios = ["ch3-self"]\nseeds = "0-1"\nsteps = 25\n[grid]\n"network.loss" = [0.0, 0.3]\n')
    out = tmp_path / "sw"
    cli_sweep(spec, out, workers=1, frames=True, record=True)
    df = pd.read_parquet(out / "results.parquet")
    assert df["audit_unexplained"].dtype == np.int64 and (df["audit_unexplained"] == 0).all()
    for c in expand(load_spec(spec)):
        frame = pd.read_parquet(out / "frames" / f"{c.config_hash}.parquet")
        from controller.scenario import scenario_from_mapping

        want = plant.simulate(scenario_from_mapping(c.scenario_dict), seed=c.seed, steps=c.steps).frame()
        # parquet reads the text columns back as pandas' string dtype: compare the values
        for col in ("reason", "source"):
            assert [None if pd.isna(v) else v for v in frame[col]] == list(want[col])
        pd.testing.assert_frame_equal(frame.drop(columns=["reason", "source"]), want.drop(columns=["reason", "source"]),
                                      check_exact=True)
        row = df[df["config_hash"] == c.config_hash].iloc[0]
        audit = audit_recording(read_recording(row["recording"]))
        firsts = [g["first_broken_step"] for g in audit["guarantees"] if g["first_broken_step"] is not None]
        want_first = min(firsts) if firsts else None
        assert (None if pd.isna(row["audit_first_broken"]) else int(row["audit_first_broken"])) == want_first
