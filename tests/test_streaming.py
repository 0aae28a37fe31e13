"""Reading a recording keeps memory bounded: one streaming pass, no code path holds every message.

Issue 11, items 3 and 4: the launcher's summary and ``ncs analyze``
(:func:`recordings.mcap_io.run_counts_from_file`: counts, nothing per step), ``ncs replay``
(:func:`recordings.mcap_io.run_data_from_file`: compact columns) and ``ncs verify``
(:func:`recordings.verify.verify_messages`) read a recording once, reducing each message as it
arrives. Shown by construction, not by timing:

* a counting fake: every message (and every dict inside it) is an object the test can watch
  with a weak reference; the largest number alive at once during the pass, and after it, must
  stay a small constant (the metadata, the design, the messages in flight), the same for a
  run ten times longer;
* tracemalloc: the peak of reading a real MCAP file of 2000 steps against one of 200 grows by
  less per message than one decoded message weighs (what holding the file would cost), which
  the whole-file reader (:func:`recordings.mcap_io.read_recording`, kept for ``ncs play``) is
  shown to exceed, so the bound can fail; the summary's counts grow by a few packed numbers
  per message and by nothing per step, bounds the column reader is shown to exceed;
* tracemalloc on the export to .rrd (``ncs replay``): above the run it is given, it grows per
  step by less than holding the columns it sends would (a holding Rerun stream exceeds it),
  and once done it leaves nothing per step.
"""

from __future__ import annotations

import gc
import tracemalloc
import weakref

import pytest

from controller.registry import build_controller
from controller.scenario import builtin
from network.messages import FORMAT_VERSION, encode
from plant.simulation import simulate
from recordings.mcap_io import RecordingWriter, read_recording, run_counts_from_file, run_data_from_file
from recordings.run_counts import run_counts
from recordings.run_data import messages_from_trajectory, run_data_from_messages
from recordings.verify import verify_messages

SHORT, LONG = 200, 2000


class Msg(dict):
    """A decoded message the test can watch (a dict that takes weak references)."""

    __slots__ = ("__weakref__",)


class Alive:
    """How many watched objects are alive (counted down by their weak references' callbacks)."""

    def __init__(self) -> None:
        self.n = 0
        self.refs: list = []

    def __len__(self) -> int:
        return self.n

    def add(self, obj) -> None:
        self.n += 1
        self.refs.append(weakref.ref(obj, self._gone))

    def _gone(self, _ref) -> None:
        self.n -= 1


def _watched(obj, alive: Alive):
    if isinstance(obj, dict):
        out = Msg({k: _watched(v, alive) for k, v in obj.items()})
        alive.add(out)
        return out
    if isinstance(obj, list):
        return [_watched(v, alive) for v in obj]
    return obj


@pytest.fixture(scope="module")
def runs(ch2_design):
    scn = builtin("ch2-event")
    ctrl = build_controller(scn)
    out = {}
    for steps in (SHORT, LONG):
        traj = simulate(scn, seed=0, steps=steps, controller=ctrl)
        out[steps] = messages_from_trajectory(scn, traj, 0, run_id=f"s{steps}")
    return out


def _stream(messages, alive: Alive, peak: list):
    """The messages as fresh watched objects, one at a time (as a file reader decodes them),
    noting the most alive at once."""
    for topic, ts, msg in messages:
        item = _watched(encode_roundtrip(msg), alive)
        yield topic, ts, item
        del item
        peak[0] = max(peak[0], len(alive))


def encode_roundtrip(msg: dict) -> dict:
    import orjson

    return orjson.loads(encode(msg))


@pytest.mark.parametrize("reader", ["summary", "analysis", "verify"])
def test_no_code_path_holds_the_messages_of_a_long_run(runs, reader):
    """Counting fake: at most a constant number of decoded message objects is alive at any
    time of the pass, and the same constant for a run of 2000 steps as for one of 200 (a
    reader that kept the messages would hold about 8000 of them)."""
    peaks = {}
    for steps, msgs in runs.items():
        alive = Alive()
        peak = [0]
        stream = _stream(msgs, alive, peak)
        if reader == "verify":
            res = verify_messages(stream, format_version=FORMAT_VERSION)
            assert res.ok, res.first.line()
            kept = res
        elif reader == "summary":
            kept = run_counts(stream)
            assert kept.steps == steps
        else:
            kept = run_data_from_messages(stream, plans="full")
            assert kept.steps == steps
        gc.collect()
        peaks[steps] = (peak[0], len(alive))
        del kept
    (short_peak, _short_after), (long_peak, long_after) = peaks[SHORT], peaks[LONG]
    assert len(runs[LONG]) > 4 * LONG * 0.7  # the long run has thousands of messages
    assert long_peak <= 200 and long_after <= 200, peaks
    assert long_peak <= short_peak + 20, peaks


def _write(messages, path):
    meta = {k: v for k, v in messages[0][2].items() if k != "type"}
    w = RecordingWriter(path, {**meta, "format_version": FORMAT_VERSION})
    for topic, ts, msg in messages:
        w.add(topic, msg["type"], encode(msg), ts)
    w.close()
    return path


def _peak(fn) -> int:
    gc.collect()
    tracemalloc.start()
    try:
        result = fn()
        _current, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    del result
    return peak


def test_reading_a_long_recording_grows_memory_by_less_than_one_message_per_message(runs, tmp_path):
    """tracemalloc, on real MCAP files: the streaming pass (the launcher's summary, and
    verify) grows by well under the weight of a decoded message per message, while the
    whole-file reader, measured the same way, grows by more than that bound."""
    files = {steps: _write(msgs, tmp_path / f"r{steps}.mcap") for steps, msgs in runs.items()}
    extra = len(runs[LONG]) - len(runs[SHORT])

    def per_message(fn) -> float:
        return (_peak(lambda: fn(files[LONG])) - _peak(lambda: fn(files[SHORT]))) / extra

    whole = per_message(lambda p: read_recording(p))
    columns = per_message(lambda p: run_data_from_file(p, plans="headers"))
    bound = 250.0  # bytes per message: a few columns' worth; a decoded plan alone is kilobytes
    assert whole > 4 * bound, f"the whole-file reader grows by only {whole:.0f} B per message"
    assert columns < bound, f"the column reader's pass grows by {columns:.0f} B per message"
    # the summary's counts: per transmission (five messages: two hops of two sides, one
    # diagnostic) about 100 bytes of packed numbers, so about 20 per message; the column
    # reader keeps about 75 and copies them once more into its tables
    counts = per_message(lambda p: run_counts_from_file(p))
    assert counts < 40.0 < columns, f"the counts grow by {counts:.0f} B per message (columns: {columns:.0f})"


def test_the_summary_keeps_nothing_per_step(runs, tmp_path):
    """tracemalloc, on real MCAP files of the plant's telemetry alone: the long run's batches
    repeated 2 and 10 times (4000 and 20000 steps, every chunk of both files full). The
    summary's pass keeps nothing per step (Jp is summed in a block of fixed size, violations and
    fallbacks counted, the last few states kept): its peak differs between the two by less than
    a chunk of the file (the chunk being read, about 60 KB, falls differently), under 10 bytes a
    step over the 16000, while the column reader, measured the same way, keeps 64 bytes a
    step."""
    head = [m for m in runs[LONG] if m[2]["type"] in ("meta", "design")]
    batches = [m for m in runs[LONG] if m[2]["type"] == "telemetry"]

    def telemetry(times: int):
        meta = head[0]
        out = [(meta[0], meta[1], {**meta[2], "steps": LONG * times}), *head[1:]]
        span = batches[-1][1] + 1  # log times shifted too: the file stays in step order
        for k in range(times):
            out += [(t, ts + k * span, {**b, "t0": b["t0"] + k * LONG, "t1": b["t1"] + k * LONG})
                    for t, ts, b in batches]
        return out

    files = {times: _write(telemetry(times), tmp_path / f"t{times}.mcap") for times in (2, 10)}
    extra = 8 * LONG

    def per_step(fn) -> float:
        return (_peak(lambda: fn(files[10])) - _peak(lambda: fn(files[2]))) / extra

    counts = per_step(lambda p: run_counts_from_file(p))
    columns = per_step(lambda p: run_data_from_file(p, plans="headers"))
    assert counts < 10.0 < 40.0 < columns, f"per step: counts {counts:.1f} B, columns {columns:.1f} B"


def test_replay_holds_nothing_per_step_beyond_the_run_it_was_given(runs, tmp_path, monkeypatch):
    """tracemalloc, on real exports to .rrd of the 200- and 2000-step runs (``ncs replay``'s
    route: :func:`recordings.replay_rerun.export_rrd` with ``release=True``; plan overlays
    capped at 20, a fixed cost), the run built under the same tracing. The independent routes
    are the run's own columns, measured the same way (about 400 bytes a step), and what
    holding the columns sent to Rerun would cost: at least their two time indexes, 16 bytes a
    row, over the rows a step that the report counts (about 19). Per step of the longer run:

    * during the export, memory above the run's grows by less than half of that holding cost,
      while a Rerun stream that keeps what it is sent (as the deferred export did), measured
      the same way on the longer run, goes above the export's by more than half of it;
    * after it, what is left grows by less than a twentieth of the run's columns: they are let
      go once sent (a caller keeping its run would leave all of them, traced as they are).
    """
    import rerun as rr

    from recordings.replay_rerun import export_rrd

    export_rrd(run_data_from_messages(iter(runs[SHORT])), tmp_path / "warm.rrd", max_plan_overlays=20)  # one-offs
    held: list = []
    send_columns = rr.RecordingStream.send_columns

    def holding(self, *args, **kwargs):
        held.append((args, kwargs))
        return send_columns(self, *args, **kwargs)

    def measure(steps: int) -> tuple[int, int, int, int]:
        """(the run's memory, the export's peak above it, what is left after, rows sent)."""
        tracemalloc.start()
        try:
            run = run_data_from_messages(iter(runs[steps]))
            own = tracemalloc.get_traced_memory()[0]
            tracemalloc.reset_peak()
            report = export_rrd(run, tmp_path / f"r{steps}.rrd", max_plan_overlays=20, release=True)
            gc.collect()
            left, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
            held.clear()
        return own, peak - own, left, sum(report.entities.values())

    short, long = measure(SHORT), measure(LONG)
    own, above, left, rows = ((b - a) / (LONG - SHORT) for a, b in zip(short, long))
    monkeypatch.setattr(rr.RecordingStream, "send_columns", holding)
    held = measure(LONG)
    assert own > 200 and rows > 10, (own, rows)
    assert above < 16 * rows / 2, f"per step: the export {above:.0f} B above the run, holding {16 * rows:.0f} B"
    assert held[1] - long[1] > 16 * long[3] / 2, f"holding: {held[1] - long[1]} B more, {16 * long[3]} B sent"
    assert left < own / 20, f"per step: {left:.0f} B left after the export, the run held {own:.0f} B"
