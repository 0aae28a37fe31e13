"""The in-process engine (network/virtual.py, recordings/virtual_run.py) is exact against ``ncs run``.

Independent routes: the single-process reference simulation (perfect network), a brute-force
recount from the shim's keyed models (lossy and delayed links), the real launcher with its
four processes over Zenoh (slow test), and ``ncs verify`` of the engine's recording.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from controller.scenario import load_scenario
from network.cli.verify import verify_file
from network.shim import keyed_uniform
from network.virtual import TELEMETRY_BATCH, log_time_ns, run_in_process
from plant.simulation import simulate
from recordings.mcap_io import read_recording, vt_to_ns
from recordings.run_data import run_data_from_messages
from recordings.virtual_run import in_process_summary

# what differs between two runs of one configuration: wall-clock and solve-time keys
WALL_KEYS = ("wall_s", "pids", "peak_rss_MB", "cpu_ms", "solve_time_us", "recording")


def test_the_engine_shares_the_nodes_constants():
    """The telemetry batch and the log-time rounding are the plant node's and the recorder's."""
    from network.nodes.runtime import TELEMETRY_BATCH as NODE_BATCH

    assert TELEMETRY_BATCH == NODE_BATCH
    for vt, dt in ((0.0, 0.01), (3.4, 0.01), (17.123456789, 0.2), (999.5, 0.005)):
        assert log_time_ns(vt, dt) == vt_to_ns(vt, dt)


def test_a_perfect_network_gives_the_reference_simulation(ch2_design):
    """Perfect network: telemetry, trigger times and plans equal plant.simulation.simulate's."""
    from controller.interpolation import InterpolationMPC

    scn = load_scenario("ch2-event")
    factory = lambda s: InterpolationMPC.from_scenario(s, design=ch2_design)  # noqa: E731
    ref = simulate(scn, seed=2, steps=130, controller=factory(scn))
    run = run_data_from_messages(run_in_process(scn, 2, 130, controller_factory=factory).messages)
    assert np.array_equal(run.x, ref.x) and np.array_equal(run.u, ref.u) and np.array_equal(run.w, ref.w)
    assert run.trigger_times == ref.trigger_times and run.trigger_reasons == ref.trigger_reasons
    assert [p.inputs.tolist() for p in run.plans] == [p.inputs.tolist() for p in ref.plans]
    assert run.intact, run.problems


def test_a_lossy_delayed_link_drops_and_delays_what_the_keyed_models_draw(ch2_design):
    """Drops and delays per seq equal a brute-force recount from keyed_uniform (Bernoulli, jitter)."""
    from controller.interpolation import InterpolationMPC

    net = {"loss": 0.2, "delay_ms": 2.0, "jitter_ms": 5.0, "compensate_steps": 1}
    scn = load_scenario("ch2-event").replace(network=net)
    vr = run_in_process(scn, 4, 120, controller_factory=lambda s: InterpolationMPC.from_scenario(s, design=ch2_design))
    run = run_data_from_messages(vr.messages)
    for link in ("uplink", "downlink"):
        msgs = run.messages(link)
        assert msgs, link
        for msg in msgs:
            lost = keyed_uniform(4, link, msg.seq, 2) < 0.2
            assert msg.status == ("dropped" if lost else "delivered"), (link, msg.seq)
            if not lost:
                assert msg.delay_ms == 2.0 + 5.0 * keyed_uniform(4, link, msg.seq, 1)
    assert sum(m.status == "dropped" for m in [*run.messages("uplink"), *run.messages("downlink")]) > 0
    # every loss is seen by the plant, and recovered unless its timeout falls after the end
    counted = sum(1 for e in run.events if e["kind"] == "loss")
    assert counted == sum(m.status == "dropped" for m in [*run.messages("uplink"), *run.messages("downlink")])


def test_the_recording_of_the_engine_passes_ncs_verify(tmp_path, ch2_design):
    """A recording written from the engine is read back whole, summarised the same, and verified."""
    from controller.interpolation import InterpolationMPC

    scn = load_scenario("ch2-event").replace(network={"loss": 0.1, "delay_ms": 3.0})
    factory = lambda s: InterpolationMPC.from_scenario(s, design=ch2_design)  # noqa: E731
    path = tmp_path / "r.mcap"
    got = in_process_summary(scn, 1, 80, record=path, controller_factory=factory)
    assert got["recording"] == str(path)
    rec = read_recording(path)
    assert rec.complete
    # the file holds the engine's messages in the engine's order (the recorder's)
    vr = run_in_process(scn, 1, 80, controller_factory=factory)
    assert [(m.topic, m.log_time_ns, m.data) for m in rec.messages if "/diag" not in m.topic] == \
        [(topic, t, msg) for topic, t, msg, _ in vr.messages if "/diag" not in topic]
    assert [len(m.raw) for m in rec.messages if "/diag" not in m.topic] == \
        [nbytes for topic, *_, nbytes in vr.messages if "/diag" not in topic]
    again = in_process_summary(scn, 1, 80, controller_factory=factory)
    from recordings.analysis import recorded_summary
    from recordings.mcap_io import run_counts_from_file

    from_file = recorded_summary(run_counts_from_file(path))
    for key in got:
        if key not in WALL_KEYS + ("run_id",):
            assert from_file[key] == got[key] == again[key], key
    result = verify_file(path)
    assert result.ok, result.first


def test_timing_in_process_against_the_reference_simulation(ch2_design):
    """Print the engine's cost over simulate's for 1000 steps of ch2-event (same process, same
    design, both warmed up first); the bound asserted is loose, the printed ratio is the figure."""
    from controller.interpolation import InterpolationMPC

    scn = load_scenario("ch2-event")
    factory = lambda s: InterpolationMPC.from_scenario(s, design=ch2_design)  # noqa: E731
    simulate(scn, seed=0, steps=50, controller=factory(scn))
    run_in_process(scn, 0, 50, controller_factory=factory)
    t = time.perf_counter()
    simulate(scn, seed=0, steps=1000, controller=factory(scn))
    t_sim = time.perf_counter() - t
    t = time.perf_counter()
    run_in_process(scn, 0, 1000, controller_factory=factory)
    t_eng = time.perf_counter() - t
    print(f"\n1000 steps ch2-event: simulate {t_sim:.3f} s, in process {t_eng:.3f} s, ratio {t_eng / t_sim:.2f}")
    assert t_eng < 4 * t_sim + 1.0  # a shared machine: only a gross slowdown fails


# -- against the real launcher: four processes over Zenoh ------------------------------------------
CASES = [
    ("ch2-event", {}),
    ("ch3-self", {"loss": 0.15}),
    ("ch2-event", {"delay_ms": 4.0, "jitter_ms": 3.0, "loss": 0.05}),
    ("ch2-event", {"delay_ms": 6.0, "compensate_steps": 1, "loss": 0.05}),
]


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_in_process_equals_ncs_run_key_by_key(tmp_path):
    """Perfect, lossy, delayed and compensated networks, chapter 2 and 3: every summary key of
    the real multi-process run (network.launcher.run) equals the engine's, and so does every
    recorded message outside the wall-clock channels."""
    from network.launcher import RunConfig, run

    for name, net in CASES:
        real = run(RunConfig(scenario=name, seed=3, steps=120, out=str(tmp_path), network=net, watchdog_s=30.0,
                             overwrite=True))  # the cases of one scenario share its default run id
        scn = load_scenario(name).replace(network={**load_scenario(name).network, **net})
        mine = in_process_summary(scn, 3, 120, record=tmp_path / f"virtual-{len(net)}.mcap")
        for key in set(real) | set(mine):
            if key not in WALL_KEYS:
                assert mine.get(key) == real.get(key), (name, net, key)
        a = read_recording(real["recording"]).content()
        b = read_recording(mine["recording"]).content()
        # as a multiset: the real recorder writes a late report in its time's place when it
        # arrives before the last batch is flushed, which is a race (seen in one of three runs of the lossy case)
        strip = lambda c: sorted(item for item in c if not item[0].endswith("/meta"))  # noqa: E731
        assert strip(a) == strip(b), (name, net)
