"""Replay of a run in Rerun: what the .rrd holds, that Rerun accepts it, and what it looks like."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

from controller.errors import SetError
from controller.polytope import Polytope
from controller.scenario import builtin
from plant.simulation import simulate
from recordings.replay_rerun import ScreenshotError, export_rrd, screenshot
from recordings.run_data import RunData, run_data_from_trajectory

STEPS = 60
RERUN = Path(sys.executable).parent / "rerun"


@pytest.fixture(scope="module")
def event_run() -> RunData:
    scn = builtin("ch2-event")
    return run_data_from_trajectory(scn, simulate(scn, seed=0, steps=STEPS), 0, label="ch2-event")


@pytest.fixture(scope="module")
def periodic_run() -> RunData:
    scn = builtin("ch2-periodic")
    return run_data_from_trajectory(scn, simulate(scn, seed=0, steps=30), 0, label="ch2-periodic")


@pytest.fixture(scope="module")
def event_rrd(event_run, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("rrd") / "event.rrd"
    export_rrd(event_run, path)
    return path


def read_back(path: Path) -> dict[str, dict]:
    """Entity -> {"step": steps, "sim_time": ns, "<component>": values} over the recording's
    temporal chunks, rows sorted by step (stable), and {"static": {...}} for static data."""
    out: dict[str, dict] = {}
    for chunk in RrdReader(path).stream():
        rb = chunk.to_record_batch()
        cols = {}
        for name in rb.schema.names:
            if name == "rerun.controls.RowId":
                continue
            col = rb.column(name)
            if pa.types.is_duration(col.type) or pa.types.is_timestamp(col.type):
                col = col.cast(pa.int64())  # nanoseconds (datetime.timedelta would round to µs)
            cols[name] = col.to_pylist()
        entity = chunk.entity_path.lstrip("/")
        slot = out.setdefault(entity, {"static": {}})
        if chunk.is_static:  # the last write of a static component is what it holds
            slot["static"].update({name: values[-1:] for name, values in cols.items()})
            continue
        for name, values in cols.items():
            slot.setdefault(name, []).extend(values)
    for slot in out.values():
        if "step" in slot:
            order = np.argsort(np.asarray(slot["step"]), kind="stable")
            for name in list(slot):
                if name != "static":
                    slot[name] = [slot[name][i] for i in order]
    return out


def scalars(slot: dict) -> np.ndarray:
    return np.array([v[0] for v in slot["Scalars:scalars"]])


def test_rrd_holds_exactly_the_plant_values_of_the_recording(event_run, event_rrd):
    data = read_back(event_rrd)
    for i in range(event_run.n):
        slot = data[f"plant/state/x{i + 1}"]
        assert slot["step"] == list(range(STEPS + 1))
        assert np.array_equal(scalars(slot), event_run.x[:, i])
    slot = data["plant/input/u1"]
    assert slot["step"] == list(range(STEPS))
    assert np.array_equal(scalars(slot), event_run.u[:, 0])
    for i in range(event_run.n):
        assert np.array_equal(scalars(data[f"plant/disturbance/w{i + 1}"]), event_run.w[:, i])


def test_rrd_holds_exactly_the_controller_values_at_the_trigger_instants(event_run, event_rrd):
    data = read_back(event_rrd)
    tk = event_run.trigger_times
    assert data["controller/lambda/lambda1"]["step"] == tk
    assert np.array_equal(scalars(data["controller/lambda/lambda1"]), [p.lam[0] for p in event_run.plans])
    assert np.array_equal(scalars(data["controller/cost"]), [p.cost for p in event_run.plans])
    assert np.array_equal(scalars(data["controller/H"]), [p.horizon for p in event_run.plans])
    assert np.array_equal(scalars(data["controller/solve_time_us"]), np.array(event_run.solve_times_s) * 1e6)


def test_rrd_holds_every_trigger_with_its_reason(event_run, event_rrd):
    data = read_back(event_rrd)
    slot = data["trigger/reason"]
    assert slot["step"] == event_run.trigger_times
    assert [t[0] for t in slot["TextLog:text"]] == event_run.trigger_reasons
    # one inter-event series per reason, together exactly the triggers
    per_reason = {e.split("/")[1]: d for e, d in data.items()
                  if e.startswith("trigger/") and e.count("/") == 1 and e != "trigger/reason"}
    assert set(per_reason) == set(event_run.trigger_reasons)
    steps = sorted(s for d in per_reason.values() for s in d["step"])
    assert steps == event_run.trigger_times
    gaps = dict(zip(event_run.trigger_times, np.diff(event_run.trigger_times, prepend=0)))
    for reason, d in per_reason.items():
        assert np.array_equal(scalars(d), [gaps[s] for s in d["step"]])
    # and marked on the state and input plots
    for i in range(event_run.n):
        marks = data[f"trigger/on_state/x{i + 1}"]
        assert marks["step"] == event_run.trigger_times
        assert np.array_equal(scalars(marks), event_run.x[event_run.trigger_times, i])
    assert np.array_equal(scalars(data["trigger/on_input/u1"]), event_run.u[event_run.trigger_times, 0])


def test_rrd_holds_the_link_counters_delays_and_sizes_of_every_message(event_run, event_rrd):
    data = read_back(event_rrd)
    for link in ("uplink", "downlink"):
        msgs = event_run.messages(link)
        assert len(msgs) == len(event_run.trigger_times)
        assert np.array_equal(scalars(data[f"network/{link}/sent"]), np.arange(1, len(msgs) + 1))
        assert np.array_equal(scalars(data[f"network/{link}/delivered"]), np.arange(1, len(msgs) + 1))
        assert np.array_equal(scalars(data[f"network/{link}/bytes"]), [m.nbytes for m in msgs])
        assert np.array_equal(scalars(data[f"network/{link}/delay_ms"]), np.zeros(len(msgs)))
        assert data[f"network/{link}/sent"]["step"] == [m.step for m in msgs]
        assert f"network/{link}/dropped" not in data  # nothing was dropped


def test_rrd_has_both_timelines_with_sim_time_in_virtual_seconds(event_run, event_rrd):
    data = read_back(event_rrd)
    slot = data["plant/state/x1"]
    # durations come back as ns integers or timedeltas; both convert through numpy
    sim = np.array(slot["sim_time"], dtype="timedelta64[ns]").astype(np.int64)
    assert np.array_equal(sim, np.round(np.arange(STEPS + 1) * event_run.dt * 1e9).astype(np.int64))


def test_phase_plane_draws_each_threshold_polytope_around_its_nominal_prediction(event_run, event_rrd):
    data = read_back(event_rrd)
    nominal = data["phase/plan/nominal"]
    assert nominal["step"] == event_run.trigger_times
    plan = next(p for p in event_run.plans if p.horizon > 1 and p.G)
    k = event_run.trigger_times.index(plan.t)
    assert np.allclose(np.array(nominal["LineStrips2D:strips"][k][0]), plan.nominal[:, :2])
    strips = data["phase/plan/thresholds"]["LineStrips2D:strips"][k]
    assert len(strips) == plan.horizon - 1
    for i, strip in enumerate(strips, start=1):
        V = np.array(strip)
        assert np.allclose(V[0], V[-1])  # closed
        # positions travel as float32 in Rerun: about 1e-6 relative at |x| ~ 30
        e = V - plan.nominal[i]
        assert np.all(e @ plan.G[i - 1].T <= plan.g[i - 1] + 1e-4)
        # every vertex lies on the boundary of the threshold set
        assert np.all(np.max(e @ plan.G[i - 1].T - plan.g[i - 1], axis=1) > -1e-4)
    X = Polytope(np.array(event_run.scenario["X"]["H"]), np.array(event_run.scenario["X"]["h"]))
    Xv = np.array(data["phase/X"]["static"]["LineStrips2D:strips"][0][0])
    assert np.all(X.contains(Xv, tol=1e-9))


def test_rerun_rrd_verify_accepts_the_export(event_rrd, periodic_run, event_run, tmp_path):
    both = tmp_path / "both.rrd"
    export_rrd([periodic_run, event_run], both)
    res = subprocess.run([str(RERUN), "rrd", "verify", str(event_rrd), str(both)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr


def test_two_recordings_replay_side_by_side_under_their_labels(periodic_run, event_run, tmp_path):
    path = tmp_path / "both.rrd"
    export_rrd([periodic_run, event_run], path)
    reader = RrdReader(path)
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1
    data = read_back(path)
    for run in (periodic_run, event_run):
        slot = data[f"{run.label}/plant/state/x1"]
        assert np.array_equal(scalars(slot), run.x[:, 0])
        assert data[f"{run.label}/trigger/reason"]["step"] == run.trigger_times
    assert not any(e.startswith("plant/") for e in data)


def test_rows_go_to_rerun_in_pieces_with_waits_for_its_writer_and_read_back_the_same(event_run, event_rrd,
                                                                                      tmp_path, monkeypatch):
    """A spy on Rerun's own ``RecordingStream`` (the rows of each call into its API, from the
    time index passed): with pieces of 16 rows and a wait every 16, no call carries more than
    16 rows and at most 32 are sent between two blocking flushes (what Rerun can have queued,
    whatever the length of the run), and the .rrd read back through Rerun holds exactly what
    the fixture's export (one piece per entity: 60 steps, pieces of 8192) holds."""
    import rerun as rr

    import recordings.replay_rerun as replay

    calls: list[int] = []
    send_columns, flush = rr.RecordingStream.send_columns, rr.RecordingStream.flush

    def spy_send(self, entity, *, indexes, columns):
        calls.append(len(indexes[0].as_arrow_array()))
        return send_columns(self, entity, indexes=indexes, columns=columns)

    def spy_flush(self, *args, **kwargs):
        calls.append(-1)  # a blocking wait for the writer
        return flush(self, *args, **kwargs)

    monkeypatch.setattr(replay, "PIECE_ROWS", 16)
    monkeypatch.setattr(rr.RecordingStream, "send_columns", spy_send)
    monkeypatch.setattr(rr.RecordingStream, "flush", spy_flush)
    path = tmp_path / "pieces.rrd"
    export_rrd(event_run, path, flush_rows=16)
    sizes = [c for c in calls if c >= 0]
    assert max(sizes) == 16 and len(sizes) > 30  # 60 steps: the long entities went in pieces
    queued = 0
    for c in calls:
        queued = 0 if c < 0 else queued + c
        assert queued <= 32
    assert calls[-1] == -1
    ours, theirs = read_back(path), read_back(event_rrd)
    ours.pop("__properties", None)
    theirs.pop("__properties", None)
    assert ours == theirs


def test_export_refuses_two_runs_with_the_same_label(event_run, tmp_path):
    with pytest.raises(ValueError, match="distinct labels"):
        export_rrd([event_run, event_run], tmp_path / "x.rrd")


def _ensure_vulkan() -> str | None:
    """None when a Vulkan driver is present (installing Debian's mesa-vulkan-drivers if we
    can), else the reason to skip."""
    icd = Path("/usr/share/vulkan/icd.d")
    if icd.is_dir() and any(icd.glob("lvp_icd*.json")):
        return None
    apt = shutil.which("apt-get")
    if apt is None:
        return "no Vulkan driver and no apt-get to install mesa-vulkan-drivers"
    import os

    if os.geteuid() != 0:
        return "no Vulkan driver, and installing mesa-vulkan-drivers needs root"
    res = subprocess.run([apt, "install", "-y", "mesa-vulkan-drivers"], capture_output=True, text=True,
                         timeout=300)
    if res.returncode != 0:  # package lists may be missing on a fresh machine
        subprocess.run([apt, "update", "-qq"], capture_output=True, text=True, timeout=300)
        res = subprocess.run([apt, "install", "-y", "mesa-vulkan-drivers"], capture_output=True, text=True,
                             timeout=300)
    if res.returncode != 0 or not any(icd.glob("lvp_icd*.json")):
        return f"could not install mesa-vulkan-drivers: {res.stderr.strip()[-300:]}"
    return None


def test_headless_screenshot_of_a_replay_is_produced_and_not_blank(event_rrd, tmp_path):
    reason = _ensure_vulkan()
    if reason:
        pytest.skip(reason)
    import matplotlib.image as mpimg

    try:
        out = screenshot(event_rrd, tmp_path / "shot.png", width=1280, height=720)
    except ScreenshotError as exc:
        pytest.fail(str(exc))
    img = mpimg.imread(out)
    assert img.shape[0] >= 720 and img.shape[1] >= 1280
    rgb = (img[..., :3] * 255).astype(np.uint8).reshape(-1, 3)
    colours = np.unique(rgb, axis=0)
    assert len(colours) > 200  # plots, text and the phase plane, not a flat frame
    assert rgb.std() > 10


def test_threshold_polygons_are_those_of_the_polytope_module(event_run):
    from recordings.replay_rerun import threshold_polygon

    def canonical(V):
        return np.roll(V, -np.lexsort((V[:, 1], V[:, 0]))[0], axis=0)

    sets = [(G, g) for p in event_run.plans[:10] for G, g in zip(p.G, p.g)]
    assert sets
    for G, g in sets:
        fast, exact = threshold_polygon(G, g), Polytope(G, g).polygon()
        assert fast.shape == exact.shape
        assert np.allclose(canonical(fast), canonical(exact), atol=1e-9)


def test_the_batched_polygons_are_qhulls(event_run):
    """Route: the polytope module's own vertex enumeration (qhull's halfspace intersection and
    hull), set by set, against the batched facet clipping of ``threshold_polygons``: on the
    run's threshold sets (12 to 48 rows), on random sets with redundant and repeated rows, and
    None (the exact route) where the origin is not inside or the set is unbounded."""
    from recordings.replay_rerun import threshold_polygons

    def canonical(V):
        return np.roll(V, -np.lexsort((V[:, 1], V[:, 0]))[0], axis=0)

    rng = np.random.default_rng(7)
    sets = [(np.asarray(G, float), np.asarray(g, float)) for p in event_run.plans[:20] for G, g in zip(p.G, p.g)]
    assert {G.shape[0] for G, _ in sets} >= {12, 48}
    for k in (3, 5, 9, 30):
        for _ in range(20):
            ang = rng.uniform(0, 2 * np.pi, k)
            G = np.column_stack([np.cos(ang), np.sin(ang)]) * rng.uniform(0.5, 2.0, (k, 1))
            g = rng.uniform(0.2, 1.0, k)
            G = np.vstack([G, G[:2], 0.1 * G[:1]])  # two repeated rows and one far outside (redundant)
            g = np.concatenate([g, g[:2], [1.0]])
            try:
                Polytope(G, g).polygon()
            except SetError:  # an unbounded draw (about a fifth of them)
                continue
            sets.append((G, g))
    assert len(sets) > 100
    got = threshold_polygons(sets)
    for (G, g), V in zip(sets, got):
        exact = Polytope(G, g).polygon()
        assert V is not None and V.shape == exact.shape
        assert np.allclose(canonical(V), canonical(exact), atol=1e-9)
    half_plane = (np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]]), np.ones(3))  # unbounded below
    off_origin = (np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0]]), np.array([1.0, 1.0, -0.5]))
    assert threshold_polygons([half_plane, off_origin]) == [None, None]


def test_ncs_replay_of_an_mcap_recording_holds_exactly_its_values(tmp_path, capsys):
    """Through the recorder's writer and reader, the verb, and Rerun's own reader."""
    from network.cli import main
    from network.messages import encode
    from recordings.mcap_io import RecordingWriter, plant_trajectory, read_recording
    from recordings.run_data import messages_from_trajectory

    scn = builtin("ch2-event")
    traj = simulate(scn, seed=1, steps=40)
    mcap = tmp_path / "ev.mcap"
    w = RecordingWriter(mcap, {"run_id": "ev"})
    for topic, ts, m in messages_from_trajectory(scn, traj, 1, run_id="ev", batch=10):
        w.add(topic, m["type"], encode(m), ts)
    w.close()
    out = tmp_path / "ev.rrd"
    assert main(["replay", str(mcap), "--rrd", str(out)]) == 0
    assert f"{out}: " in capsys.readouterr().out

    rec = read_recording(mcap)
    plant = plant_trajectory(rec)
    data = read_back(out)
    for i in range(2):
        assert np.array_equal(scalars(data[f"plant/state/x{i + 1}"]), plant["x"][:, i])
        assert np.array_equal(scalars(data[f"plant/disturbance/w{i + 1}"]), plant["w"][:, i])
    assert np.array_equal(scalars(data["plant/input/u1"]), plant["u"][:, 0])
    meas = rec.on("tx/uplink/measurement")
    assert data["trigger/reason"]["step"] == [m.data["t"] for m in meas]
    assert [t[0] for t in data["trigger/reason"]["TextLog:text"]] == [m.data["reason"] for m in meas]
    assert np.array_equal(scalars(data["network/uplink/bytes"]), [len(m.raw) for m in meas])
    plans = rec.on("tx/downlink/plan")
    assert np.array_equal(scalars(data["controller/lambda/lambda1"]), [m.data["plan"]["lam"][0] for m in plans])
    assert np.array_equal(scalars(data["network/downlink/bytes"]), [len(m.raw) for m in plans])


GOLDEN_DELAY_LOSS = Path(__file__).resolve().parent.parent / "recordings" / "golden" / "ch2-event-delay-loss.mcap"


@pytest.mark.skipif(not GOLDEN_DELAY_LOSS.exists(), reason="golden recording ch2-event-delay-loss.mcap not present")
def test_replay_of_a_lossy_delayed_recording_holds_its_delays_drops_and_delivery_times(tmp_path):
    from network.cli.replay import load_run
    from recordings.mcap_io import read_recording

    rec = read_recording(GOLDEN_DELAY_LOSS)
    run = load_run(GOLDEN_DELAY_LOSS)
    out = tmp_path / "dl.rrd"
    export_rrd(run, out)
    data = read_back(out)
    dt_ns = run.dt * 1e9
    for link, kind in (("uplink", "measurement"), ("downlink", "plan")):
        sent = rec.on(f"tx/{link}/{kind}")
        rx = sorted(rec.on(f"rx/{link}/{kind}"), key=lambda m: (m.data["hop"]["vt_delivered"], m.data["seq"]))
        drops = rec.on(f"shim/{link}/drop")
        assert rx and drops  # the scenario delays and drops on both links
        assert scalars(data[f"network/{link}/sent"])[-1] == len(sent)
        assert np.array_equal(scalars(data[f"network/{link}/dropped"]), np.arange(1, len(drops) + 1))
        delays = data[f"network/{link}/delay_ms"]
        order = np.argsort(np.array(delays["sim_time"], dtype="timedelta64[ns]").astype(np.int64), kind="stable")
        assert np.array_equal(scalars(delays)[order], [m.data["hop"]["delay_ms"] for m in rx])
        got_ns = np.sort(np.array(delays["sim_time"], dtype="timedelta64[ns]").astype(np.int64))
        want_ns = np.round(np.array([m.data["hop"]["vt_delivered"] for m in rx]) * dt_ns).astype(np.int64)
        assert np.all(np.abs(got_ns - want_ns) <= 1)
        # a delivery is seen at the step during which it arrives
        assert delays["step"] == sorted(int(np.floor(m.data["hop"]["vt_delivered"] + 1e-9)) for m in rx)


GOLDEN_EVENT = GOLDEN_DELAY_LOSS.with_name("ch2-event.mcap")


@pytest.mark.skipif(not GOLDEN_EVENT.exists(), reason="golden recording ch2-event.mcap not present")
def test_replay_of_a_truncated_file_shows_the_intact_part_and_warns(tmp_path, capsys):
    from network.cli import main

    cut = tmp_path / "cut.mcap"
    data = GOLDEN_EVENT.read_bytes()
    # half the file: format 4's plans are small, so a third no longer holds a telemetry batch
    cut.write_bytes(data[: len(data) // 2])
    out = tmp_path / "cut.rrd"
    assert main(["replay", str(cut), "--rrd", str(out)]) == 0
    err = capsys.readouterr().err
    assert "warning: cut: the file is truncated or damaged" in err
    assert "plant telemetry is intact for steps 0.." in err
    steps = read_back(out)["plant/input/u1"]["step"]
    assert 0 < len(steps) < 300 and steps == list(range(len(steps)))
    res = subprocess.run([str(RERUN), "rrd", "verify", str(out)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr


def test_threshold_sets_of_a_recording_are_rebuilt_from_its_design_message(ch2_design):
    """Format 4: the plans of a real `ncs run` recording carry λ*; their sets (what the phase
    plane draws) come from the recording's design message, bit for bit the controller's."""
    from controller.interpolation import InterpolationMPC
    from recordings.make_golden import GOLDEN_DIR
    from recordings.mcap_io import read_recording, run_data_from_recording
    from recordings.run_data import is_event_plan

    run = run_data_from_recording(read_recording(GOLDEN_DIR / "ch2-event.mcap"))
    ctrl = InterpolationMPC(ch2_design, "event")
    plans = [p for p in run.plans if is_event_plan(p)][:20]
    assert len(plans) == 20
    for p in plans:
        q = ctrl.step(p.t, run.x[p.t]).plan  # the measurement (nominal[0] is Σ w_p x, not x bit for bit)
        assert len(p.G) == ch2_design.N - 1
        assert all(np.array_equal(a, b) for a, b in zip(p.G + p.g, q.G + q.g))


def test_the_constraint_sets_polygon_is_the_qhull_one():
    """Route: Polytope.polygon (Chebyshev LP and qhull) against set_polygon's clipping, for the
    built-in scenarios' X and U x U sets and a box that does not contain the origin (which
    takes the exact route: the same vertices)."""
    from controller.scenario import BUILTINS, builtin
    from recordings.replay_rerun import set_polygon

    def canonical(V):
        return np.roll(np.asarray(V), -np.lexsort((V[:, 1], V[:, 0]))[0], axis=0)

    sets = [builtin(name).X for name in BUILTINS if builtin(name).X.dim == 2]
    sets.append(Polytope(np.vstack([np.eye(2), -np.eye(2)]), np.array([3.0, 2.0, -1.0, 1.0])))  # x1 in [1, 3]
    assert len(sets) >= 3
    for P in sets:
        np.testing.assert_allclose(canonical(set_polygon(P)), canonical(P.polygon()), atol=1e-9)


def test_strips_built_at_once_equal_rerun_s_own_conversion():
    """The plan overlays' strips go to Rerun as one Arrow array (replay_rerun._strips: the
    points joined with numpy). Route: Rerun's own conversion of the same list of strips, one
    strip at a time; ragged lengths, a single point, and no strip at all."""
    import rerun as rr

    from recordings.replay_rerun import _strips

    rng = np.random.default_rng(3)
    for sizes in ([5, 3, 9, 1, 4], [2], []):
        strips = [rng.normal(size=(k, 2)) * 30 for k in sizes]
        ours = _strips(strips)
        theirs = rr.components.LineStrip2DBatch(strips).as_arrow_array()
        assert ours.type == theirs.type
        assert ours.to_pylist() == theirs.to_pylist()


def _strips_are_the_plans_own_sets(run, cap: int, tmp_path) -> int:
    """Export ``run`` with ``cap`` overlays and check each drawn plan's strips against its own
    sets (the route of the test below); returns how many sets were checked and the report."""
    out = tmp_path / "overlays.rrd"
    report = export_rrd(run, out, max_plan_overlays=cap)
    data = read_back(out)
    strips = data["phase/plan/thresholds"]["LineStrips2D:strips"]
    plans = list(run.plans[:cap])
    assert data["phase/plan/nominal"]["step"] == [p.t for p in plans]
    assert len(strips) == len(plans)
    eps32 = float(np.finfo(np.float32).eps)
    drawn = 0
    for k, plan in enumerate(plans):
        expected = []
        for i, (G, g) in enumerate(zip(plan.G, plan.g), start=1):
            if i >= plan.nominal.shape[0]:
                break
            expected.append(plan.nominal[i, :2] + Polytope(np.asarray(G), np.asarray(g)).polygon())
        got = [np.array(s) for s in strips[k]]
        assert len(got) == len(expected), plan.t
        for V, E in zip(got, expected):
            assert np.array_equal(V[0], V[-1])  # closed
            V = V[:-1]
            assert V.shape == E.shape
            # the same vertices, whatever the first one is: each of ours is one of theirs and
            # each of theirs one of ours, within float32's rounding of the positions
            dist = np.abs(V[:, None, :] - E[None, :, :]).max(axis=2)
            tol = 4 * eps32 * max(1.0, float(np.abs(E).max()))
            assert np.all(dist.min(axis=1) <= tol) and np.all(dist.min(axis=0) <= tol)
            drawn += 1
    return drawn, report


@pytest.mark.parametrize("source", ["simulated", "list of plans", "recorded"])
def test_each_plan_s_threshold_strips_are_its_own_sets(source, event_run, tmp_path):
    """The overlays build the threshold sets of many plans at once
    (TriggerTables.step_halfspaces; from a run's plan columns without building a Plan).
    Route: each plan on its own, its half-spaces as the plant rebuilds them (Plan.G / Plan.g,
    format 3's numbers) and the polytope module's vertex enumeration (qhull), moved to the
    plan's nominal state; the .rrd's strips read back must be those sets, plan by plan and step
    by step, within float32's rounding (4 eps32 of the largest coordinate). On a simulated run
    (its plans packed: a PlanSeries), the same run with its plans as a list of Plan, and the
    event golden read from its file (overlays capped at 150 of its plans)."""
    import dataclasses

    from recordings.make_golden import GOLDEN_DIR
    from recordings.mcap_io import run_data_from_file

    if source == "recorded":
        run = run_data_from_file(GOLDEN_DIR / "ch2-event.mcap", plans=150)
    else:
        run = event_run if source == "simulated" else dataclasses.replace(event_run, plans=list(event_run.plans))
    drawn, report = _strips_are_the_plans_own_sets(run, 150, tmp_path)
    assert drawn >= (100 if source == "recorded" else 40)
    if source == "recorded":
        assert any("first 150 of 225 plans (raise max_plan_overlays" in n for n in report.notes)


def test_overlays_stop_at_the_plans_read_whole_and_say_so(tmp_path):
    """A run read with only its first 20 plans whole (run_data_from_file(plans=20)) draws
    those 20 however many overlays are asked for, each its own sets (route as above), and the
    note says why, not to raise the cap; a negative cap draws none."""
    from recordings.make_golden import GOLDEN_DIR
    from recordings.mcap_io import run_data_from_file

    run = run_data_from_file(GOLDEN_DIR / "ch2-event.mcap", plans=20)
    drawn, report = _strips_are_the_plans_own_sets(run, 20, tmp_path)
    assert drawn >= 20
    out = tmp_path / "more.rrd"
    report = export_rrd(run, out, max_plan_overlays=150)
    assert len(read_back(out)["phase/plan/nominal"]["step"]) == 20
    assert any("first 20 of 225 plans (the run was read with only these plans whole)" in n for n in report.notes)
    report = export_rrd(run, tmp_path / "none.rrd", max_plan_overlays=-1)
    assert "phase/plan/nominal" not in report.entities


def test_ncs_replay_refuses_a_negative_overlay_cap(tmp_path, capsys):
    """--max-overlays N < 0 is bad input: exit status 2 and a message naming the option."""
    from network.cli import main
    from recordings.make_golden import GOLDEN_DIR

    assert main(["replay", str(GOLDEN_DIR / "ch2-event.mcap"), "--rrd", str(tmp_path / "x.rrd"),
                 "--max-overlays", "-1"]) == 2
    assert "--max-overlays" in capsys.readouterr().err
    assert not (tmp_path / "x.rrd").exists()


# -- issue 31: a view a control engineer reads at a glance ---------------------------------------
def blueprint_back(path: Path) -> dict[str, dict]:
    """The .rrd's blueprint read back through Rerun's RrdReader: ``{view name: {"class",
    "origin", "contents", "bounds" (x_range, y_range) or None}}`` and ``"time_panel"``."""
    reader = RrdReader(path)
    entities: dict[str, dict] = {}
    for chunk in reader.stream(store=reader.blueprints()[0]):
        rb = chunk.to_record_batch()
        slot = entities.setdefault(chunk.entity_path, {})
        for name in rb.schema.names:
            values = rb.column(name).to_pylist()
            if values and values[-1] is not None:
                slot[name] = values[-1]
    views = {}
    for path_, comps in entities.items():
        if "ViewBlueprint:display_name" in comps:
            rng = entities.get(f"{path_}/VisualBounds2D", {}).get("VisualBounds2D:range")
            views[comps["ViewBlueprint:display_name"][0]] = {
                "class": comps["ViewBlueprint:class_identifier"][0], "origin": comps["ViewBlueprint:space_origin"][0],
                "contents": entities.get(f"{path_}/ViewContents", {}).get("ViewContents:query", []),
                "bounds": None if rng is None else (rng[0]["x_range"], rng[0]["y_range"])}
    views["time_panel"] = entities.get("/time_panel", {})
    return views


def test_phase_plane_turns_y_up_and_its_view_bounds_frame_x_with_room_for_axes_and_legend(event_run, tmp_path):
    """The 2-D view (y down in Rerun) shows the plane under a transform that flips y: read back
    from the .rrd, ``phase`` carries scale (1, -1, 1); the view's bounds, read back from the
    .rrd's blueprint, are the frame's with y negated, and hold X's box, which holds x(0)."""
    rrd = tmp_path / "ev.rrd"
    report = export_rrd(event_run, rrd)
    static = read_back(rrd)["phase"]["static"]
    scale = next(v for k, v in static.items() if k.endswith("scale"))
    assert np.array(scale).reshape(-1).tolist() == [1.0, -1.0, 1.0]
    views = blueprint_back(rrd)
    view = views["phase plane (x1, x2)"]
    assert view["class"] == "2D" and view["contents"] == ["/phase/**"] and view["origin"] == "/"
    xr, yr = view["bounds"]
    (vx0, vy0), (vx1, vy1) = report.layouts[0].frame.bounds
    assert np.allclose(xr, [vx0, vx1]) and np.allclose(yr, [-vy1, -vy0])
    (x0, y0), (x1, y1) = report.layouts[0].frame.box
    assert (x0, y0, x1, y1) == (-30, -10, 30, 10)  # X of ch2-event
    assert vx0 < x0 < x1 < vx1 and vy0 < y0 < y1 < vy1
    assert np.array_equal(event_run.x[0], [-30.0, 10.0])  # the upper left corner of X, y up
    assert views["time_panel"]["TimePanelBlueprint:timeline"] == ["sim_time"]  # time in seconds


def test_phase_plane_has_axes_with_ticks_and_state_names_and_a_legend_of_every_set(event_run, event_rrd):
    data = read_back(event_rrd)
    ticks = data["phase/axes/ticks"]["static"]
    labels = ticks["Points2D:labels"][0]
    # X is [-30, 30] x [-10, 10]: both axes labelled from end to end, round steps
    assert labels[:7] == ["-30", "-20", "-10", "0", "10", "20", "30"] and labels[7:] == ["-10", "0", "10"]
    names = data["phase/axes/names"]["static"]["Points2D:labels"][0]
    assert names == ["x1 →", "↑ x2"]
    legend = data["phase/legend"]["static"]["Points2D:labels"][0]
    for entity, text in (("phase/X", "X (constraints)"), ("phase/sets/feasible", "feasible region"),
                         ("phase/sets/terminal", "terminal region (Z_f)"),
                         ("phase/sets/rpi", "minimal RPI set")):
        assert entity in data and text in legend
    assert "threshold sets (plan in force)" in legend
    assert "trigger states (colour: reason)" in legend


def test_design_sets_are_nested_as_the_design_says():
    """Route: each set against what defines it. x(0) is feasible (the controller accepted it),
    so the feasible region holds it; every set lies in X; the RPI set holds the origin and lies
    in the terminal set, which lies in the feasible region. ch3-self: X_f is the controller's
    own (its vertices)."""
    from scipy.spatial import Delaunay

    from recordings.phase_sets import design_sets

    def inside(poly, pts, tol=1e-6):
        c = poly.mean(axis=0)
        grown = c + (poly - c) * (1 + tol)
        return Delaunay(grown).find_simplex(np.atleast_2d(pts)) >= 0

    for name in ("ch2-event", "ch3-self"):
        scn = builtin(name)
        sets = {s.key: s.polygons[0] for s in design_sets(scn.to_dict()).sets}
        assert set(sets) == {"X", "feasible", "terminal", "rpi"}
        assert inside(sets["feasible"], 0.99 * scn.x0).all()  # x(0) is a corner of X: just inside it
        for key in ("feasible", "terminal", "rpi"):
            assert np.all(scn.X.contains(sets[key], tol=1e-6)), (name, key)
        assert inside(sets["rpi"], np.zeros(2)).all()
        assert inside(sets["terminal"], sets["rpi"]).all()
        assert inside(sets["feasible"], 0.999 * sets["terminal"]).all(), name  # the terminal set is feasible
    from network.design_cache import cached_controller

    ctrl = cached_controller(builtin("ch3-self"))
    assert np.allclose(np.sort(sets["terminal"], axis=0), np.sort(ctrl.Xf.polygon(), axis=0), atol=1e-9)


def test_lanes_draw_the_bounds_of_x_and_u_over_the_run(event_run, event_rrd):
    from recordings.phase_sets import interval_bounds

    data = read_back(event_rrd)
    for name, comp, dims in (("X", "x", event_run.n), ("U", "u", event_run.m)):
        lo, hi = interval_bounds(event_run.polytope(name))
        for i in range(dims):
            for side, value in (("min", lo[i]), ("max", hi[i])):
                slot = data[f"constraints/{name}/{comp}{i + 1}_{side}"]
                assert slot["step"] == [0, STEPS] and np.array_equal(scalars(slot), [value, value])
    views = blueprint_back(event_rrd)
    assert {"/constraints/X/**", "/plant/state/**"} <= set(views["state x1, x2 and X"]["contents"])
    assert "/constraints/U/**" in views["input u1 and U"]["contents"]
    assert views["state x1, x2 and X"]["class"] == "TimeSeries"


def _in_view(entity: str, queries: list[str]) -> bool:
    """Whether Rerun's view query (``/a/**`` a subtree, ``- /a/**`` excluded) takes ``entity``."""
    def hit(q: str) -> bool:
        return f"/{entity}" == q or (q.endswith("/**") and f"/{entity}".startswith(q[:-2]))

    return any(hit(q) for q in queries if not q.startswith("- ")) and not any(
        hit(q[2:]) for q in queries if q.startswith("- "))


@pytest.mark.parametrize("two", [False, True], ids=["one run", "two runs"])
def test_each_lane_s_legend_has_no_more_entries_than_it_shows_at_1280x720(two, event_run, periodic_run, tmp_path):
    """A series' name is its legend entry, and equal names are one entry (the bounds of a
    component, the trigger dots). At 1280x720 (docs/replay-*.png, at --at-step) the state and
    input lanes show 9 entries, the transmissions lane 6, the others 4 (their heights).
    Route: the .rrd's blueprint and the series' names, read back through Rerun's reader."""
    rrd = tmp_path / "lanes.rrd"
    export_rrd([periodic_run, event_run] if two else event_run, rrd)
    data, views = read_back(rrd), blueprint_back(rrd)
    names = {e: (d["static"].get("SeriesLines:names") or d["static"].get("SeriesPoints:names") or [[None]])[0][0]
             for e, d in data.items()}
    for view_name, view in views.items():
        if view_name == "time_panel" or view["class"] != "TimeSeries":
            continue
        shown = {n for e, n in names.items() if n and _in_view(e, view["contents"])}
        cap = 9 if view_name.startswith(("state", "input")) else 6 if view_name.startswith(
            ("transmissions", "deliveries", "observed", "message")) else 4
        assert 0 < len(shown) <= cap, (view_name, shown)


def test_series_and_axes_take_the_model_s_state_and_input_names(tmp_path):
    """A scenario with a [model] table names its states and inputs (tests/systems/pendulum.toml:
    theta, omega, tau): the legend's series names and the phase plane's axes use them."""
    from controller.scenario import load_scenario
    from recordings.replay_rerun import series_names

    scn = load_scenario(str(Path(__file__).parent / "systems" / "pendulum.toml"))
    xs, us = series_names(scn.to_dict())
    assert xs == ["theta (x1)", "omega (x2)"] and us == ["tau (u1)"]
    from recordings.replay_rerun import PhaseLayout

    assert PhaseLayout.of(scn.to_dict(), compute_sets=False).frame.names == ("theta", "omega")


def test_plane_i_j_projects_an_n3_system_onto_the_chosen_states(tmp_path, capsys):
    """--plane 1,3 on the triple integrator (n = 3): the trajectory drawn is (x1, x3), X is
    its box's projection, the view is named for the two states; a plane outside 1..n is refused."""
    from controller.scenario import load_scenario
    from network.cli import main
    from recordings.phase_sets import parse_plane

    scn = load_scenario(str(Path(__file__).parent / "systems" / "triple-integrator.toml"))
    run = run_data_from_trajectory(scn, simulate(scn, seed=0, steps=20), 0, label="tri")
    out = tmp_path / "tri.rrd"
    report = export_rrd(run, out, plane=(0, 2))
    data = read_back(out)
    traj = np.array(data["phase/trajectory"]["static"]["LineStrips2D:strips"][0][0])
    assert np.allclose(traj, run.x[:, [0, 2]], atol=1e-5)
    X = np.array(data["phase/X"]["static"]["LineStrips2D:strips"][0][0])
    assert np.allclose(X.min(axis=0), [-10, -5]) and np.allclose(X.max(axis=0), [10, 5])
    assert "phase plane (x1, x3)" in report.views
    assert parse_plane("2,3", 3) == (1, 2)
    for bad in ("1,1", "0,2", "1,4", "x"):
        with pytest.raises(ValueError, match="--plane"):
            parse_plane(bad, 3)


def test_ncs_replay_refuses_at_step_without_screenshot_and_beyond_the_run(tmp_path, capsys):
    from network.cli import main
    from recordings.make_golden import GOLDEN_DIR

    rec = str(GOLDEN_DIR / "ch2-event.mcap")
    assert main(["replay", rec, "--rrd", str(tmp_path / "x.rrd"), "--at-step", "3"]) == 2
    assert "--at-step" in capsys.readouterr().err
    assert main(["replay", rec, "--rrd", str(tmp_path / "x.rrd"), "--screenshot", str(tmp_path / "x.png"),
                 "--at-step", "100000"]) == 2
    assert "--at-step" in capsys.readouterr().err
    assert main(["replay", rec, "--rrd", str(tmp_path / "x.rrd"), "--plane", "1,3"]) == 2
    assert "--plane" in capsys.readouterr().err


def test_screenshot_draws_x0_of_ch2_event_in_the_upper_left_of_x(event_run, tmp_path):
    """The phase view alone, at step 0 (the white dot is the state at the time cursor): its
    pixel is computed from the view's known bounds (Rerun fits them into the view keeping one
    scale for both axes, centred), y up; the dot found in the picture is there, in the upper
    left quarter of X's frame, and not at the y-down mirror image."""
    reason = _ensure_vulkan()
    if reason:
        pytest.skip(reason)
    import matplotlib.image as mpimg

    rrd = tmp_path / "ev.rrd"
    report = export_rrd(event_run, rrd)
    (name,) = [v for v in report.views if v.startswith("phase plane")]
    try:
        png = screenshot(rrd, tmp_path / "phase.png", view=report.views[name], at_s=1e-6)
    except ScreenshotError as exc:
        pytest.fail(str(exc))
    img = (mpimg.imread(png)[..., :3] * 255).astype(int)
    H, W = img.shape[:2]
    (vx0, vy0), (vx1, vy1) = report.layouts[0].frame.bounds
    s = min(W / (vx1 - vx0), H / (vy1 - vy0))
    cx, cy = 0.5 * (vx0 + vx1), 0.5 * (vy0 + vy1)

    def pixel(x, y):  # y up: larger y is a smaller row
        return W / 2 + (x - cx) * s, H / 2 - (y - cy) * s

    want = pixel(*event_run.x[0])
    (bx0, by0), (bx1, by1) = report.layouts[0].frame.box
    left, top = pixel(bx0, by1)
    right, bottom = pixel(bx1, by0)
    assert want[0] < (left + right) / 2 and want[1] < (top + bottom) / 2  # the upper left quarter
    # the dot is shaded (brightest at its centre); X's border and the frame are greys <= 215
    rows, cols = np.nonzero(np.all(img >= 225, axis=2))
    near = (np.abs(cols - want[0]) <= 10) & (np.abs(rows - want[1]) <= 10)
    assert near.sum() >= 12, f"no white state dot near {want} (white pixels: {len(rows)})"
    assert abs(cols[near].mean() - want[0]) <= 3 and abs(rows[near].mean() - want[1]) <= 3
    mirror = pixel(event_run.x[0][0], -event_run.x[0][1])
    assert not np.any((np.abs(cols - mirror[0]) <= 4) & (np.abs(rows - mirror[1]) <= 4))


def test_a_self_triggered_plan_s_tube_is_its_prediction_plus_the_disturbance_s_reach(tmp_path):
    """ch3-self: each plan's tube, drawn to its next sample, is nominal[j] + R_j, j = 1..H.
    Route: R_j = V + A V + ... + A^(j-1) V for the box V = [-v, v] has the half-widths
    sum_i |A^i| v (support along each axis); each strip's extent about nominal[j] is that."""
    from network.design_cache import cached_controller

    scn = builtin("ch3-self")
    run = run_data_from_trajectory(scn, simulate(scn, seed=0, steps=30), 0, label="s")
    out = tmp_path / "s.rrd"
    export_rrd(run, out)
    data = read_back(out)
    ctrl = cached_controller(scn)
    v = np.asarray(ctrl.V.support(np.eye(2)), float)
    tubes = data["phase/plan/tube"]["LineStrips2D:strips"]
    assert data["phase/plan/tube"]["step"] == run.trigger_times
    checked = 0
    for plan, strips in zip(run.plans, tubes):
        assert len(strips) == min(plan.horizon, plan.nominal.shape[0] - 1, ctrl.N)
        for j, strip in enumerate(strips, start=1):
            half = sum(np.abs(np.linalg.matrix_power(ctrl.A, i)) @ v for i in range(j))
            V = np.array(strip) - plan.nominal[j]
            assert np.allclose(V.max(axis=0), half, atol=1e-4) and np.allclose(V.min(axis=0), -half, atol=1e-4)
            checked += 1
    assert checked >= len(run.plans)


def test_phase_plane_ticks_are_round_inside_the_range_and_at_least_two():
    from recordings.phase_sets import nice_ticks

    assert nice_ticks(-30, 30, 7).tolist() == [-30, -20, -10, 0, 10, 20, 30]
    assert nice_ticks(-0.5, 0.5, 2).tolist() == [-0.5, 0, 0.5]  # a smaller round step, not one "0"
    assert nice_ticks(-0.4, 0.4, 2).tolist() == [-0.4, 0.4]  # no round step fits a narrow axis: its ends
    for lo, hi, k in ((-2, 2, 5), (0, 1, 2), (-10, 10, 3), (-0.08, 0.08, 4), (-7, 13, 6)):
        t = nice_ticks(lo, hi, k)
        assert len(t) >= 2 and t[0] >= lo - 1e-12 and t[-1] <= hi + 1e-12 and np.all(np.diff(t) > 0), (lo, hi, t)
