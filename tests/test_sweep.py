"""``ncs sweep``: the spec's errors, failed configurations, resume after a kill, the two engines,
the fronts, recordings, Table 2.1 and a two-node Ray cluster.

Kept lean: a few configurations of a few steps each. The independent routes are named in each
test: the scenario loader's and the design's own errors, an uninterrupted sweep, real
``ncs run`` processes, numpy over the parquet file, ``ncs verify``, ``reproduce_ch2``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from network.cli import main, parse_seeds
from network.sweeps.runner import JOURNAL, read_journal, run_sweep
from network.sweeps.spec import expand, load_spec

ROOT = Path(__file__).resolve().parent.parent
SPECS = ROOT / "docs" / "sweeps"


def _spec(tmp_path: Path, text: str, name: str = "spec.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _read(path: Path) -> list[dict]:
    import pyarrow.parquet as pq

    return pq.read_table(path).to_pylist()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# -- the spec's errors -------------------------------------------------------------------------
BAD_SPECS = {
    "not TOML": ("scenarios = [", "not valid TOML"),
    "an unknown spec field": ('scenarios = ["ch2-event"]\nseed = 3\n', "unknown field 'seed'"),
    "an unknown key": ('scenarios = ["ch2-event"]\n[grid]\n"foo.bar" = [1]\n', "unknown key 'foo.bar'"),
    "an unknown option": ('scenarios = ["ch2-event"]\n[grid]\n"options.beta" = [1, 2]\n',
                          "'options.beta' does not apply to scenario 'ch2-event'"),
    "an unknown network key": ('scenarios = ["ch2-event"]\n[grid]\n"network.lossy" = [0.1]\n',
                               "'network.lossy' does not apply"),
    "an empty grid": ('scenarios = ["ch2-event"]\n[grid]\n', "grid: empty"),
    "a key with no values": ('scenarios = ["ch2-event"]\n[grid]\n"N" = []\n', "non-empty list"),
    "a missing scenario file": ('scenarios = ["nowhere.toml"]\n', "no built-in scenario or file named 'nowhere.toml'"),
    "a value the loader rejects": ('scenarios = ["ch2-event"]\n[grid]\n"network.loss" = [1.5]\n', "network.loss"),
    "bad seeds": ('scenarios = ["ch2-event"]\nseeds = "9-3"\n', "seeds"),
}


@pytest.mark.parametrize("case", list(BAD_SPECS))
def test_a_bad_spec_exits_2_with_one_line(case, tmp_path, capsys):
    """Route: each message is the one the spec reader or the scenario loader raises (exit 2)."""
    text, expected = BAD_SPECS[case]
    status = main(["sweep", str(_spec(tmp_path, text)), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert status == 2
    assert len(err.strip().splitlines()) == 1, err
    assert expected in err
    assert not (tmp_path / "out" / JOURNAL).exists()  # nothing ran


def test_a_missing_spec_and_an_unreachable_ray_address_exit_2_with_one_line(tmp_path, capsys):
    """Route: a port nobody listens on (bound, then closed) refuses the connection."""
    assert main(["sweep", str(tmp_path / "none.toml")]) == 2
    assert "no such sweep spec" in capsys.readouterr().err
    spec = _spec(tmp_path, 'scenarios = ["ch2-event"]\nsteps = 5\n')
    assert main(["sweep", str(spec), "--out", str(tmp_path / "o"), "--ray", f"127.0.0.1:{_free_port()}"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "cannot reach a Ray cluster" in err


def test_an_optional_key_is_skipped_where_it_does_not_apply(tmp_path):
    """Route: ch2-event has no ``beta`` (the loader rejects it); ch3-self takes both values."""
    spec = load_spec(_spec(tmp_path, 'scenarios = ["ch2-event", "ch3-self"]\nseeds = "0-1"\nsteps = 5\n'
                                     'optional = ["options.beta"]\n[grid]\n"options.beta" = [2, 5]\n'))
    configs = expand(spec)
    by = {(c.scenario, c.values["options.beta"]) for c in configs}
    assert by == {("ch2-event", None), ("ch3-self", 2), ("ch3-self", 5)}
    assert len(configs) == 6 and len({c.config_hash for c in configs}) == 6
    assert [c.scenario_dict["options"]["beta"] for c in configs if c.scenario == "ch3-self"] == [2, 2, 5, 5]


# -- a failed configuration --------------------------------------------------------------------
def test_a_failed_configuration_is_recorded_with_its_error_and_the_others_finish(tmp_path):
    """Route: the chapter-2 controller itself refuses x(0) = [30, 10] (the same message)."""
    from controller.errors import NcsError
    from controller.interpolation import InterpolationMPC
    from controller.scenario import builtin

    with pytest.raises(NcsError) as exc:
        InterpolationMPC.from_scenario(builtin("ch2-event").replace(x0=np.array([30.0, 10.0])))
    spec = _spec(tmp_path, 'scenarios = ["ch2-event"]\nseeds = "0"\nsteps = 8\n[grid]\n"x0" = [[30, 10], [-30, 10]]\n')
    out = tmp_path / "out"
    assert main(["sweep", str(spec), "--out", str(out), "--workers", "1"]) == 0
    rows = {tuple(r["x0"]): r for r in _read(out / "results.parquet")}
    assert rows[(30, 10)]["status"] == "failed" and str(exc.value) in rows[(30, 10)]["error"]
    assert rows[(30, 10)]["Jp"] is None
    assert rows[(-30, 10)]["status"] == "ok" and rows[(-30, 10)]["error"] is None and rows[(-30, 10)]["steps"] == 8


# -- resume after a kill -----------------------------------------------------------------------
RESUME_SPEC = 'scenarios = ["ch2-periodic", "ch2-event"]\nseeds = "0-3"\nsteps = 6\n'


@pytest.fixture(scope="module")
def reference_sweep(tmp_path_factory):
    """One uninterrupted sweep of :data:`RESUME_SPEC` on the local pool (2 workers)."""
    d = tmp_path_factory.mktemp("reference")
    spec = load_spec(_spec(d, RESUME_SPEC))
    result = run_sweep(expand(spec), spec.keys, d / "out", workers=2)
    return spec, result


def _comparable(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "recording"} for r in rows]


def test_a_killed_sweep_resumes_and_computes_no_configuration_twice(tmp_path, reference_sweep):
    """Route: an uninterrupted sweep's table; the journal shows which run computed what."""
    spec_path = _spec(tmp_path, RESUME_SPEC)
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, "-m", "network.cli", "sweep", str(spec_path), "--out", str(out),
                             "--workers", "1"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    journal = out / JOURNAL
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if journal.exists() and len(journal.read_text().splitlines()) >= 2:
                break
            time.sleep(0.01)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the sweep and its worker
        proc.wait()
    first = read_journal(journal)
    total = len(expand(load_spec(spec_path)))
    assert 2 <= len(first) < total, "the sweep was not killed midway"
    result = run_sweep(expand(load_spec(spec_path)), [], out, workers=1)
    lines = [json.loads(line) for line in journal.read_text().splitlines() if line.strip()]
    hashes = [e["config_hash"] for e in lines]
    assert len(hashes) == len(set(hashes)) == total  # each configuration computed once
    assert result.computed == total - len(first)
    assert _comparable(result.rows) == _comparable(reference_sweep[1].rows)
    assert _comparable(_read(out / "results.parquet")) == _comparable(_read(reference_sweep[1].results))


# -- in process equals real processes ----------------------------------------------------------
@pytest.mark.slow
def test_in_process_equals_processes_on_a_lossy_delayed_configuration(tmp_path):
    """Route: the configuration also as a real ``ncs run`` (four processes over Zenoh), its
    scenario written as TOML for the nodes. (The engine's own test covers more networks.)"""
    spec = load_spec(_spec(tmp_path, 'scenarios = ["ch2-event"]\nseeds = "1"\nsteps = 12\n'
                                     '[grid]\n"network.loss" = [0.3]\n"network.delay_ms" = [4]\n'))
    configs = expand(spec)
    a = run_sweep(configs, spec.keys, tmp_path / "a", workers=1)
    b = run_sweep(configs, spec.keys, tmp_path / "b", workers=1, processes=True)
    assert [r["status"] for r in b.rows] == ["ok"], [r["error"] for r in b.rows]
    assert b.rows[0]["transmissions"]["uplink"]["dropped"] > 0  # the lossy network reached the shim
    assert _comparable(a.rows) == _comparable(b.rows)


# -- the fronts --------------------------------------------------------------------------------
def test_the_fronts_mean_and_interval_are_numpys_over_the_parquet(reference_sweep):
    """Route: numpy's mean and 5th/95th percentiles of the columns read back from the parquet."""
    from recordings.fronts import front_points

    spec, result = reference_sweep
    rows = _read(result.results)
    points = {p["scenario"]: p for p in front_points(rows, spec.keys)}
    assert set(points) == {"ch2-event", "ch2-periodic"}
    for name, p in points.items():
        mine = [r for r in rows if r["scenario"] == name]
        jp = np.array([r["Jp"] for r in mine])
        tx = np.array([(r["transmissions"]["uplink"]["sent"] + r["transmissions"]["downlink"]["sent"]) / r["steps"]
                       for r in mine])
        by = np.array([(r["transmissions"]["uplink"]["bytes"] + r["transmissions"]["downlink"]["bytes"]) / r["steps"]
                       for r in mine])
        for key, v in (("Jp", jp), ("tx_per_step", tx), ("bytes_per_step", by)):
            assert p[key]["mean"] == pytest.approx(v.mean(), rel=1e-12)
            assert p[key]["lo"] == pytest.approx(np.percentile(v, 5), rel=1e-12)
            assert p[key]["hi"] == pytest.approx(np.percentile(v, 95), rel=1e-12)
        assert p["seeds"] == list(range(4))
    # periodic: one uplink and one downlink message at every step
    assert points["ch2-periodic"]["tx_per_step"]["mean"] == 2.0


def test_the_fronts_page_embeds_its_pictures(reference_sweep, tmp_path):
    """Route: the HTML holds each PNG's bytes as base64 and one table row per point."""
    import base64

    from recordings.fronts import front_points
    from recordings.fronts_plots import write_fronts

    spec, result = reference_sweep
    points = front_points(result.rows, spec.keys)
    files = write_fronts(points, tmp_path)
    page = (tmp_path / "fronts.html").read_text()
    for png in files[:-1]:
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert base64.b64encode(png.read_bytes()).decode() in page
    assert page.count("<tr><td>") == len(points)


# -- recordings --------------------------------------------------------------------------------
def test_record_leaves_mcaps_that_ncs_verify_accepts(tmp_path, capsys):
    """Route: ``ncs verify`` re-drives a fresh controller and plant from each recording."""
    spec = _spec(tmp_path, 'scenarios = ["ch2-event"]\nseeds = "0-1"\nsteps = 10\n')
    out = tmp_path / "out"
    assert main(["sweep", str(spec), "--out", str(out), "--workers", "1", "--record", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert set(printed) == {"runs", "failed", "results", "fronts", "wall_s"}
    rows = _read(out / "results.parquet")
    paths = [r["recording"] for r in rows]
    assert len(paths) == 2 and all(Path(p).exists() for p in paths)
    assert main(["verify", *paths]) == 0


# -- Table 2.1 ---------------------------------------------------------------------------------
def test_table21_spec_is_what_reproduce_ch2_computes(tmp_path):
    """Route: ``reproduce_ch2`` (``ncs reproduce ch2``) on the same seeds and steps.

    The shipped spec holds reproduce's default seeds and the built-in's steps; the sweep runs
    on two seeds and 40 steps here (cheap), and the table's means, minima and maxima are equal.
    """
    from controller.scenario import builtin
    from recordings.report_ch2 import reproduce_ch2

    spec = load_spec(SPECS / "table21.toml")
    assert spec.seeds == parse_seeds("0-9") and spec.steps == builtin("ch2-event").steps
    assert sorted(spec.scenarios) == ["ch2-event", "ch2-periodic"] and not spec.grid
    small = dataclasses.replace(spec, seeds=[0, 1], steps=40)
    rows = run_sweep(expand(small), small.keys, tmp_path / "out", workers=2).rows
    ref = reproduce_ch2(builtin("ch2-event").replace(steps=40), [0, 1])
    for mode in ("periodic", "event"):
        mine = [r for r in rows if r["scenario"] == f"ch2-{mode}"]
        for key, stat in ref["table"][mode].items():
            v = np.array([r[key] for r in mine], dtype=float)
            assert {"mean": float(v.mean()), "min": float(v.min()), "max": float(v.max())} == stat, key


def test_study_spec_expands_to_the_readme_study():
    """Route: the study README describes: 5 controllers x 4 losses x 2 delays x 2 x 10 seeds."""
    spec = load_spec(SPECS / "study.toml")
    assert spec.grid == {"network.loss": [0, 0.05, 0.1, 0.2], "network.delay_ms": [0, 4],
                         "network.compensate_steps": [0, 1]}
    assert len(expand(spec)) == 5 * 4 * 2 * 2 * 10


# -- Ray ---------------------------------------------------------------------------------------
@pytest.mark.slow
def test_a_two_node_ray_cluster_gives_the_local_pools_table(reference_sweep):
    """Route: the local pool's table of the same configurations (reference sweep)."""
    ray = pytest.importorskip("ray", reason="Ray is an extra: pip install 'ncs-cosim[ray]'")
    from ray.cluster_utils import Cluster

    spec, local = reference_sweep
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    try:
        cluster.add_node(num_cpus=1)
        ray.init(address=cluster.address, logging_level="ERROR", log_to_driver=False,
                 runtime_env={"env_vars": {"PYTHONPATH": str(ROOT)}})
        cluster.wait_for_nodes()
        assert len([n for n in ray.nodes() if n["Alive"]]) == 2
        import tempfile

        with tempfile.TemporaryDirectory() as d:
            result = run_sweep(expand(spec), spec.keys, d, ray=cluster.address)
            pids = {e["pid"] for e in read_journal(Path(d) / JOURNAL).values()}
        assert _comparable(result.rows) == _comparable(local.rows)
        assert len(pids) >= 2  # the work was spread over more than one worker
    finally:
        ray.shutdown()
        cluster.shutdown()


def test_the_classic_baselines_sweep_like_the_thesis_controllers(tmp_path):
    """Issue 14: the classic rules in a sweep, on a perfect and a lossy network. Route: each
    row's Jp, solves and trigger times equal ``ncs simulate``'s (plant.simulation.simulate) on
    the perfect network, and the lossy rows drop what the shim's keyed loss model draws (at
    least one loss over these runs, and the controllers still answer every delivered one)."""
    from controller.scenario import load_scenario
    from plant.simulation import simulate

    names = ["etc-relative", "stc-lqr", "periodic-h2"]
    spec = _spec(tmp_path, f'scenarios = {json.dumps(names)}\nseeds = "0"\nsteps = 60\n'
                 '[grid]\n"network.loss" = [0, 0.2]\n')
    out = tmp_path / "out"
    assert main(["sweep", str(spec), "--out", str(out), "--workers", "1"]) == 0
    rows = _read(out / "results.parquet")
    assert len(rows) == 6 and all(r["status"] == "ok" for r in rows)
    for r in rows:
        if r["network.loss"] == 0:
            traj = simulate(load_scenario(r["scenario"]), seed=0, steps=60)
            assert r["trigger_times"] == [int(t) for t in traj.trigger_times], r["scenario"]
            assert r["solves"] == len(traj.trigger_times)
            assert r["Jp"] == pytest.approx(float(np.mean(
                np.einsum("ti,ij,tj->t", traj.x[:60], load_scenario(r["scenario"]).Q, traj.x[:60])
                + np.einsum("ti,ij,tj->t", traj.u, load_scenario(r["scenario"]).R, traj.u))), rel=1e-12)
    lossy = [r for r in rows if r["network.loss"] == 0.2]
    assert sum(r["transmissions"]["uplink"]["dropped"] + r["transmissions"]["downlink"]["dropped"] for r in lossy) > 0


# -- one schema ---------------------------------------------------------------------------------
def test_two_sweeps_tables_concatenate_whatever_their_rows_hold(tmp_path):
    """Issue 32, item 9: a column null in every row (``error`` where nothing failed,
    ``recording`` without ``--record``, ``H`` of chapter-2 runs) was written as Arrow type null,
    and two sweeps' tables did not concatenate. Route: three real sweeps, one with nothing
    failed and nothing recorded, one with a failure and recordings, one of chapter 3; pyarrow's
    own ``concat_tables`` (which refuses differing schemas) joins them, and the columns keep
    the types written here by hand."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    plain = _spec(tmp_path, 'scenarios = ["ch2-event"]\nseeds = "0"\nsteps = 5\n[grid]\n"x0" = [[-30, 10]]\n', "a.toml")
    failing = _spec(tmp_path, 'scenarios = ["ch2-event"]\nseeds = "0"\nsteps = 5\n[grid]\n"x0" = [[30, 10], [-30, 10]]\n',
                    "b.toml")
    ch3 = _spec(tmp_path, 'scenarios = ["ch3-self"]\nseeds = "0"\nsteps = 5\n[grid]\n"x0" = [[-10, 4]]\n', "c.toml")
    tables = []
    for spec, extra in ((plain, []), (failing, ["--record"]), (ch3, [])):
        out = tmp_path / spec.stem
        assert main(["sweep", str(spec), "--out", str(out), "--workers", "1", *extra]) == 0
        tables.append(pq.read_table(out / "results.parquet"))
    a, b, c = tables
    assert [r["error"] for r in a.to_pylist()] == [None] and [r["recording"] for r in a.to_pylist()] == [None]
    assert any(r["error"] for r in b.to_pylist()) and any(r["recording"] for r in b.to_pylist())
    assert c.to_pylist()[0]["H"]
    for t in tables:
        assert t.schema.field("error").type == pa.string()
        assert t.schema.field("recording").type == pa.string()
        assert t.schema.field("H").type == pa.list_(pa.int64())
        assert t.schema.field("Jp").type == pa.float64()
        assert t.schema.field("x0").type == pa.list_(pa.int64())
    joined = pa.concat_tables(tables)
    assert joined.num_rows == 4


def test_config_hash_is_what_readme_says_it_is(tmp_path):
    """Issue 32, item 11: README called ``config_hash`` a SHA-256, and it is 16 hex digits.
    Route: hashlib's SHA-256 of the canonical JSON written here, cut to the length README
    states, against the hash a real sweep's table holds."""
    import hashlib
    import re

    from docs_text import documentation_text

    readme = documentation_text()
    said = re.search(r"`config_hash` \(the first (\d+) hex digits of the SHA-256 of the resolved\s+scenario, "
                     r"seed and steps\)", readme)
    assert said, "README's config_hash wording"
    spec = _spec(tmp_path, 'scenarios = ["ch2-event"]\nseeds = "3"\nsteps = 4\n')
    (config,) = expand(load_spec(spec))
    text = json.dumps({"scenario": config.scenario_dict, "seed": 3, "steps": 4}, sort_keys=True, separators=(",", ":"), allow_nan=True)
    assert config.config_hash == hashlib.sha256(text.encode()).hexdigest()[:int(said.group(1))]


# -- the fronts' pictures and statistics (issue 32, item 10) --------------------------------------
def _row(scenario: str, system: str, seed: int, Jp: float, sent: int, loss: float = 0.0) -> dict:
    """A results row by hand: ``sent`` messages on each link over 100 steps, 100 bytes each."""
    link = {"sent": sent, "bytes": 100 * sent}
    return {"scenario": scenario, "controller": scenario, "system": system, "status": "ok", "seed": seed,
            "steps": 100, "Jp": Jp, "transmissions": {"uplink": link, "downlink": link}, "network.loss": loss}


@pytest.fixture
def drawn(monkeypatch):
    """The figures ``write_fronts`` saves, caught at ``Figure.savefig`` (then saved as usual)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    figures = []
    save = Figure.savefig

    def keep(self, *args, **kwargs):
        figures.append(self)
        return save(self, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", keep)
    return figures


def _two_systems_two_conditions() -> list[dict]:
    rows = []
    for loss in (0.0, 0.1):
        for seed in range(3):
            rows.append(_row("ch2-event", "sys-ch2", seed, 20.0 + seed, 150, loss))
            rows.append(_row("ch3-self", "sys-ch3", seed, 1.5 + seed / 10, 190, loss))
    return rows


def test_the_fronts_title_fits_in_a_figure_of_two_conditions(drawn, tmp_path):
    """The title was clipped on both sides with two conditions. Route: matplotlib's own
    renderer, the suptitle's drawn extent inside the figure's."""
    from recordings.fronts import front_points
    from recordings.fronts_plots import write_fronts

    write_fronts(front_points(_two_systems_two_conditions(), ["network.loss"]), tmp_path,
                 title="ncs sweep docs/sweeps/study.toml")
    assert len(drawn) == 2
    for fig in drawn:
        fig.canvas.draw()
        box, title = fig.bbox, fig._suptitle.get_window_extent()
        assert box.x0 <= title.x0 and title.x1 <= box.x1 and title.y1 <= box.y1, (title, box)


def test_the_fronts_mark_each_system_and_define_jp(drawn, tmp_path):
    """Points of different systems shared axes without a mark: each system has its marker
    (ch2-event's and ch3-self's differ), the legend names both systems, and the Jp axis reads
    its definition, (1/T) Σ x'Qx + u'Ru. Route: the drawn lines' own markers and labels."""
    from recordings.fronts import front_points
    from recordings.fronts_plots import write_fronts

    write_fronts(front_points(_two_systems_two_conditions(), ["network.loss"]), tmp_path)
    fig = drawn[0]
    ax = fig.axes[0]
    markers = {c.get_label(): c.lines[0].get_marker() for c in ax.containers}  # errorbar: (data line, caps, bars)
    assert set(markers) == {"ch2-event", "ch3-self"} and markers["ch2-event"] != markers["ch3-self"], markers
    legend_texts = [t.get_text() for leg in fig.legends for t in leg.get_texts()]
    assert "system sys-ch2" in legend_texts and "system sys-ch3" in legend_texts, legend_texts
    assert ax.get_xlabel().startswith("Jp = (1/T) Σ_{t<T} x(t)ᵀQ x(t) + u(t)ᵀR u(t)"), ax.get_xlabel()


def test_stat_median_ranks_the_points_by_their_medians():
    """``--stat median`` beside the mean: one diverging seed moves a mean, not a median. Route:
    numpy's median of the rows, and a Pareto verdict worked by hand. A: Jp over seeds 25, 25,
    25, 25, 100 (mean 40, median 25) at 1.0 message per step; B: Jp 30 on every seed at 0.9.
    By the means B dominates A (30 < 40, 0.9 < 1.0); by the medians neither does (25 < 30 but
    1.0 > 0.9)."""
    from recordings.fronts import front_points

    rows = [_row("A", "s", seed, jp, 50) for seed, jp in enumerate([25, 25, 25, 25, 100])]
    rows += [_row("B", "s", seed, 30.0, 45) for seed in range(5)]
    by_mean = {p["scenario"]: p for p in front_points(rows, [])}
    by_median = {p["scenario"]: p for p in front_points(rows, [], stat="median")}
    assert by_mean["A"]["Jp"]["median"] == np.median([25, 25, 25, 25, 100]) == 25.0
    assert by_mean["A"]["Jp"]["mean"] == 40.0 and by_mean["A"]["tx_per_step"]["median"] == 1.0
    assert by_mean["A"]["front"]["tx_per_step"] is False and by_mean["B"]["front"]["tx_per_step"] is True
    assert by_median["A"]["front"]["tx_per_step"] is True and by_median["B"]["front"]["tx_per_step"] is True
    with pytest.raises(ValueError, match="stat"):
        front_points(rows, [], stat="mode")


def test_ncs_sweep_takes_stat_median(tmp_path, capsys):
    """The option on the command line: ``--stat median`` is accepted and its fronts are drawn
    (the points printed carry it); a statistic not offered is one line, exit 2."""
    spec = _spec(tmp_path, 'scenarios = ["ch2-event"]\nseeds = "0-1"\nsteps = 4\n')
    assert main(["sweep", str(spec), "--out", str(tmp_path / "out"), "--workers", "1", "--stat", "median",
                 "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert {p["stat"] for p in printed["fronts"]["points"]} == {"median"}
    with pytest.raises(SystemExit) as stop:
        main(["sweep", str(spec), "--stat", "mode"])
    assert stop.value.code == 2


def test_the_journal_finishes_a_line_a_kill_cut_before_it_appends(tmp_path):
    """Issue 32's blind spot: the resume test always killed between whole lines, so the repair
    of a cut last line could be inverted unseen. Route: a journal written by hand, one whole
    line and one cut mid-line (no newline), then one entry appended: the file's lines are the
    whole one, the cut one alone, the new one; the journal reads the whole and the new entries
    (the cut run is computed again). A journal that ends on a whole line gets no blank line."""
    from network.sweeps.runner import Journal

    path = tmp_path / JOURNAL
    whole = json.dumps({"config_hash": "aaaa", "status": "ok"})
    cut = json.dumps({"config_hash": "bbbb", "status": "ok"})[:17]
    path.write_text(whole + "\n" + cut)
    journal = Journal(path)
    journal.append({"config_hash": "cccc", "status": "ok"})
    journal.close()
    assert path.read_text().split("\n") == [whole, cut, json.dumps({"config_hash": "cccc", "status": "ok"}), ""]
    assert set(read_journal(path)) == {"aaaa", "cccc"}
    journal = Journal(path)  # now ends on a whole line
    journal.append({"config_hash": "dddd", "status": "ok"})
    journal.close()
    assert "" not in path.read_text().split("\n")[:-1]
    assert set(read_journal(path)) == {"aaaa", "cccc", "dddd"}
