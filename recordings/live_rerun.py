"""The live view: a run streamed to Rerun by the recorder, as it records (``ncs run --rerun``).

``--rerun spawn`` starts a viewer on 127.0.0.1:9876 (or uses the one there), ``connect`` (or
``connect=rerun+http://HOST:PORT/proxy``) streams to a running one, ``save=FILE.rrd`` writes
what a viewer would be sent. The stream
holds the entities of the replay (:mod:`recordings.replay_rerun`), under the same blueprint
(:func:`recordings.replay_rerun.blueprint` and :class:`recordings.replay_rerun.PhaseLayout`:
one layout code path), and each entity's rows are the replay's rows of the same recording:
its values are logged by the replay's own logger (``_Logger.scalars``, ``send``, ``axes``,
``plan_overlays``), here fed a message at a time instead of a run's columns.

Off the link path: the recorder hands each message to :meth:`LiveView.feed` as it writes it
(:class:`TeeWriter`, in the file's order), which only queues it; a thread of the recorder's
process decodes and sends. The recorder never waits for it during the run (the queue is not
bounded); a viewer that goes away is Rerun's to handle (its sink drops what it cannot send)
and an error of the live view stops the live view, never the recording.
"""

from __future__ import annotations

import json
import queue
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr

from recordings.replay_rerun import (APPLICATION_ID, DROP_COLORS, LINK_COLORS, MAX_PLAN_OVERLAYS, OTHER_REASON_COLOR,
                                     REASON_COLORS, RUN_COLORS, TRIGGER_MARK_COLOR, ExportReport, PhaseLayout, _Logger,
                                     _overlays, _Sender, blueprint, entity_prefix, series_names)
from recordings.run_data import RunData

DEFAULT_CONNECT = "rerun+http://127.0.0.1:9876/proxy"
SEND_EVERY_S = 0.25  # rows are gathered and sent at most this often (4 Hz: each send has a fixed cost)
SWITCH_INTERVAL_S = 0.0002  # the GIL's switch interval while a live view runs (LiveView.__init__)
VIEWER_FLUSH_S = 1.0  # at the end, what a viewer is given to take the rest
TRAJECTORY_EVERY_S = 1.0  # the static trajectory and trigger states are re-sent this often (and at the end)


@dataclass(frozen=True)
class LiveTarget:
    """Where a live view goes: ``kind`` is ``spawn``, ``connect`` or ``save``; ``where`` the
    address (connect) or the file (save)."""

    kind: str
    where: str = ""


def parse_target(text: str) -> LiveTarget:
    """``spawn``, ``connect``, ``connect=ADDR`` or ``save=FILE.rrd`` (``ncs run --rerun``).

    Raises
    ------
    ValueError
        Anything else, or a save file not ending in .rrd.
    """
    kind, _, where = text.partition("=")
    if kind == "spawn" and not where:
        return LiveTarget("spawn")
    if kind == "connect":
        return LiveTarget("connect", where or DEFAULT_CONNECT)
    if kind == "save" and where:
        if not where.endswith(".rrd"):
            raise ValueError(f"--rerun save=FILE: the file should end in .rrd, got {where!r}")
        return LiveTarget("save", where)
    raise ValueError(f"--rerun: spawn, connect[=ADDR] or save=FILE.rrd, got {text!r}")


SPAWN_PORT = 9876  # Rerun's default port: a viewer already there is reused


def spawn_viewer(port: int = SPAWN_PORT, wait_s: float = 10.0) -> str:
    """A viewer for ``--rerun spawn``: the one on 127.0.0.1:``port`` if it answers, else a new
    one started there, bound to loopback, in its own session (the user's window: it outlives
    the run). Returns its address."""
    import socket
    import subprocess

    from recordings.replay_rerun import viewer_binary

    url = f"rerun+http://127.0.0.1:{port}/proxy"
    with socket.socket() as s:
        if s.connect_ex(("127.0.0.1", port)) == 0:
            return url
    proc = subprocess.Popen([viewer_binary(), "--bind", "127.0.0.1", "--port", str(port), "--expect-data-soon"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:  # no display, no GPU driver: the live view stops here
            err = (proc.stderr.read() or b"").decode(errors="replace").strip().splitlines()
            raise RuntimeError(f"the viewer exited with status {proc.returncode}: {err[-1] if err else ''}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return url
        time.sleep(0.1)
    raise RuntimeError(f"no viewer answered on 127.0.0.1:{port} within {wait_s:g} s")


class TeeWriter:
    """A :class:`recordings.mcap_io.RecordingWriter` that also hands what it writes to a live
    view, in the order it writes it (log time, topic, payload)."""

    def __init__(self, writer: Any, live: "LiveView") -> None:
        self.writer, self.live = writer, live
        self._pending: list[tuple[int, str, bytes]] = []

    def add(self, topic: str, msg_type: str, payload: bytes, log_time_ns: int) -> None:
        """The writer's :meth:`~recordings.mcap_io.RecordingWriter.add`, the message kept for the view too."""
        self.writer.add(topic, msg_type, payload, log_time_ns)
        self._pending.append((int(log_time_ns), topic, bytes(payload)))

    def flush_before(self, log_time_ns: int | None = None) -> int:
        """The writer's flush; the view gets the same messages, and the telemetry batch logged
        at ``log_time_ns`` itself (the recorder flushes up to a batch's end exclusive, so the
        file has each batch one batch later; the view shows it at once). Messages at that
        time come after it in the file's order, but ``controller/*`` ones: the view reads
        those (solve times) in any order."""
        if log_time_ns is None:
            ready, self._pending = self._pending, []
        else:
            def now(p: tuple) -> bool:
                return p[0] < log_time_ns or (p[0] == log_time_ns and p[1].endswith("/plant/telemetry"))

            ready = [p for p in self._pending if now(p)]
            self._pending = [p for p in self._pending if not now(p)]
        ready.sort()
        self.live.feed(ready)
        return self.writer.flush_before(log_time_ns)

    def close(self) -> None:
        """Everything still queued to the view and the file; the file finished."""
        self.flush_before(None)
        self.writer.close()

    def __getattr__(self, name: str) -> Any:  # written, closed, path, ... of the writer
        return getattr(self.writer, name)


@dataclass
class _Rows:
    steps: list = field(default_factory=list)
    values: list = field(default_factory=list)
    sim: list = field(default_factory=list)


class LiveView:
    """Streams one run to Rerun as it is recorded (the module docstring).

    Parameters
    ----------
    target : LiveTarget or str
    meta : dict
        The run's meta message (``scenario``, ``steps``, ``run_id``): the blueprint and the
        phase plane's sets are laid out from it before the first message.
    max_plan_overlays : int
        As the replay's default: the first plans' predictions and threshold sets are drawn.
    """

    def __init__(self, target: LiveTarget | str, meta: dict, max_plan_overlays: int = MAX_PLAN_OVERLAYS) -> None:
        self.target = parse_target(target) if isinstance(target, str) else target
        self.scenario = meta["scenario"]
        self.n, self.m = len(self.scenario["A"]), len(self.scenario["B"][0])
        self.dt = float(self.scenario.get("sampling_period_s", 0.01))
        self.run = RunData(label=str(meta.get("run_id", "run")), metadata={"steps": int(meta.get("steps") or 0)},
                           scenario=self.scenario, t=np.zeros(0, np.int64), x=np.zeros((0, self.n)),
                           u=np.zeros((0, self.m)), w=np.zeros((0, self.n)))
        self.max_plan_overlays = max_plan_overlays
        self.error: str | None = None
        self.rec: rr.RecordingStream | None = None
        self._meta = meta
        # the design's sets now, before the run (up to a second), not in the run's time
        self.layout = PhaseLayout.of(self.scenario)
        self._queue: queue.Queue = queue.Queue()
        # The view's thread shares the recorder's GIL with its Zenoh callbacks: held for
        # Python's default 5 ms at a time, it kept the recorder's receive waiting, Zenoh's
        # blocking congestion control pushed back on the shim, and a step with a transmission
        # took 60 % longer (ncs bench run --rerun, docs/replay.md). Switching every 0.2 ms
        # leaves the step as it is; the interval is the process's, restored at close.
        self._switch = sys.getswitchinterval()
        sys.setswitchinterval(min(self._switch, SWITCH_INTERVAL_S))
        self._thread = threading.Thread(target=self._work, name="ncs-live-rerun", daemon=True)
        self._thread.start()

    def tee(self, writer: Any) -> TeeWriter:
        """``writer`` with this view on what it writes."""
        return TeeWriter(writer, self)

    def feed(self, messages: list[tuple[int, str, bytes]]) -> None:
        """Queue ``(log_time_ns, topic, payload)`` in the file's order (returns at once)."""
        if messages and self.error is None:
            self._queue.put(messages)

    def close(self, timeout_s: float = 60.0) -> None:
        """Send what is queued, the run's last state and the static trajectory; end the stream.

        A file (``save=``) is finished whole. A viewer gets ``VIEWER_FLUSH_S`` to take the
        rest: one that went away leaves the stream as it is (Rerun's disconnect would wait
        5 s more for it; a node process ends with ``os._exit``, which does not).
        """
        self._queue.put(None)
        self._thread.join(timeout=timeout_s)
        sys.setswitchinterval(self._switch)
        if self._thread.is_alive():
            self.error = self.error or f"the live view was still sending after {timeout_s:g} s (a viewer gone?): left"
            return
        if self.rec is None:
            return
        if self.target.kind == "save":
            self.rec.flush(timeout_sec=timeout_s)
            self.rec.disconnect()
            return
        try:
            self.rec.flush(timeout_sec=VIEWER_FLUSH_S)
        except Exception:  # noqa: BLE001 -- a viewer gone: nothing more to send it
            self.error = self.error or "the viewer did not take the stream's end (gone?)"
            return
        self.rec.disconnect()

    def _open(self) -> None:
        """The stream and its blueprint, in the view's thread: a viewer that is slow to answer
        (Rerun waits up to 5 s for one that is not there) does not hold the recorder up."""
        meta = self._meta
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=str(meta.get("run_id", "run")))
        bp = blueprint([self.run], [""], None, [self.layout])
        if self.target.kind == "spawn":
            rec.connect_grpc(spawn_viewer(), default_blueprint=bp)
        elif self.target.kind == "connect":
            rec.connect_grpc(self.target.where, default_blueprint=bp)
        else:
            Path(self.target.where).parent.mkdir(parents=True, exist_ok=True)
            rec.save(self.target.where, default_blueprint=bp)
        self.rec = rec
        self.report = ExportReport(path=Path(self.target.where or "live"))
        self.log = _Logger(_Sender(rec, 1 << 62), self.run, "", self.report, self.max_plan_overlays, "",
                           layout=self.layout)
        self._state = _State(self)

    def _work(self) -> None:
        last = time.monotonic()
        try:
            self._open()
            st = self._state
            st.start()
            while True:
                try:
                    item = self._queue.get(timeout=SEND_EVERY_S)
                except queue.Empty:
                    item = ()
                if item is None:
                    st.finish()
                    return
                for log_ns, topic, payload in item:
                    st.take(topic, payload)
                if time.monotonic() - last >= SEND_EVERY_S:
                    st.send()
                    last = time.monotonic()
        except Exception as exc:  # noqa: BLE001 -- the live view stops; the recording goes on
            self.error = f"{type(exc).__name__}: {exc}"


class _State:
    """What the live view has seen of the run and not yet sent; see :class:`LiveView`."""

    def __init__(self, live: LiveView) -> None:
        self.live, self.log = live, live.log
        self.dt, self.n, self.m = live.dt, live.n, live.m
        self.tables = None
        self.x = np.zeros((0, self.n))  # every state so far (the trajectory, the trigger marks)
        self.u_hist = np.zeros((0, self.m))
        self.T = 0  # steps with an input
        self.x_next: np.ndarray | None = None
        self.waiting: dict[int, dict] = {}
        self.rows: dict[str, tuple[_Rows, dict]] = {}
        self.texts: dict[str, list[tuple[int, str, str]]] = {}  # text log rows: (step, text, level)
        self.counts = {(lk, what): 0 for lk in ("uplink", "downlink") for what in ("sent", "delivered", "dropped")}
        self.sent_s: dict[tuple[str, int], float] = {}
        self.up: dict[int, tuple[int, str]] = {}  # uplink seq -> (step, reason) of a send
        self.resolved: dict[int, bool] = {}  # uplink seq -> delivered (True) or dropped
        self.early_drops: set[tuple[str, int]] = set()
        self.next_seq = 0
        self.last_trigger: int | None = None
        self.triggers: list[tuple[int, str]] = []
        self.marks: list[int] = []  # trigger steps whose state or input is not known yet
        self.solve: dict[int, float] = {}
        self.plan_t: dict[int, int] = {}
        self.new_plans: list = []
        self.overlaid = 0
        self.plans = 0
        self.styled: set[str] = set()
        self.phase_sent = 0.0
        xs, us = series_names(live.scenario)
        self.xs, self.us = xs, us

    # -- rows gathered per entity, sent together ------------------------------------------------
    def row(self, rest: str, step: int, value: float, sim: float | None = None, **style) -> None:
        slot = self.rows.get(rest)
        if slot is None:
            slot = self.rows[rest] = (_Rows(), style)
        r = slot[0]
        r.steps.append(step)
        r.values.append(value)
        r.sim.append(step * self.dt if sim is None else sim)

    def send(self) -> None:
        for rest, (r, style) in self.rows.items():
            if r.steps:
                self.log.scalars(rest, np.array(r.steps, np.int64), np.array(r.values, float), style["name"],
                                 color=style.get("color"), points=style.get("points", False),
                                 sim_s=np.array(r.sim, float), marker_size=style.get("marker_size", 3.0),
                                 shared=style.get("shared", False))
                r.steps.clear(), r.values.clear(), r.sim.clear()
        for rest, rows in self.texts.items():
            if rows:
                steps = np.array([r[0] for r in rows], np.int64)
                text, level = [r[1] for r in rows], [r[2] for r in rows]
                self.log.send(self.log.path(rest), steps,
                              lambda sl, text=text, level=level: rr.TextLog.columns(text=text[sl], level=level[sl]))
                rows.clear()
        if self.new_plans and self.live.rec is not None:
            self.log.overlays = _overlays(self.new_plans, len(self.new_plans), self.log.plane)
            self.log.plan_count = len(self.log.overlays.t)
            self.log.plan_overlays()
            self.new_plans = []
        if time.monotonic() - self.phase_sent >= TRAJECTORY_EVERY_S:
            self.phase_static()

    # -- the run ------------------------------------------------------------------------------
    def start(self) -> None:
        """What the replay logs before any data: the bounds, the plane's frame, sets and legend."""
        log, run = self.log, self.live.run
        log.constraints()
        if run.n >= 2:
            lay = self.live.layout
            log.rec.log(log.path("phase"), rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
            for ps in lay.sets.sets:
                entity = log.path("phase/X" if ps.key == "X" else f"phase/sets/{ps.key}")
                log.rec.log(entity, rr.LineStrips2D([np.vstack([V, V[:1]]) for V in ps.polygons], colors=[ps.color],
                                                    radii=[-1.5 if ps.key == "X" else -1.0]), static=True)
            log.axes()
            log.rec.log(log.path("phase/state"), rr.Points2D.from_fields(draw_order=100.0), static=True)

    def take(self, topic: str, payload: bytes) -> None:
        kind = topic.rsplit("/", 1)[-1]
        parts = topic.split("/")
        rest = parts[2:] if len(parts) > 2 else parts
        msg = json.loads(payload)
        if rest == ["controller", "design"]:
            from network.messages import tables_from_design

            self.tables = tables_from_design(msg, self.n)
        elif rest == ["plant", "telemetry"]:
            self.telemetry(msg)
        elif rest[:1] in (["tx"], ["rx"]) and len(rest) == 3:
            link = rest[1]
            if rest[0] == "tx":
                self.sent(link, msg, len(payload))
            else:
                self.delivered(link, msg)
        elif rest[:1] == ["shim"] and kind == "drop":
            self.dropped(msg["link"], int(msg["seq"]))
        elif rest == ["controller", "diag"]:
            data = msg.get("data") or {}
            if "seq" in data and "solve_time_s" in data:
                self.solve_time(int(data["seq"]), float(data["solve_time_s"]))

    def telemetry(self, b: dict) -> None:
        t0 = int(b["t0"])
        if t0 != self.T:
            if t0 > self.T:
                self.waiting[t0] = b
            return
        while b is not None:
            k = int(b["t1"]) - self.T
            x = np.asarray(b["x"], float).reshape(k, self.n)
            u = np.asarray(b["u"], float).reshape(k, self.m)
            w = np.asarray(b["w"], float).reshape(k, self.n)
            for s in range(k):
                t = self.T + s
                for i in range(self.n):
                    self.row(f"plant/state/x{i + 1}", t, x[s, i], name=self.xs[i])
                for j in range(self.m):
                    self.row(f"plant/input/u{j + 1}", t, u[s, j], name=self.us[j])
                for i in range(self.n):
                    if np.isfinite(w[s, i]):
                        self.row(f"plant/disturbance/w{i + 1}", t, w[s, i], name=f"w{i + 1}")
            self.x = np.vstack([self.x, x])
            self.u_hist = np.vstack([self.u_hist, u])
            self.phase_state(self.T, x)
            self.T += k
            self.x_next = None if b.get("x_next") is None else np.asarray(b["x_next"], float).reshape(self.n)
            b = self.waiting.pop(self.T, None)
        self.trigger_marks()

    def phase_state(self, t0: int, x: np.ndarray) -> None:
        if self.n < 2:
            return
        i, j = self.log.plane
        xy = x[:, [i, j]]
        keep = np.all(np.isfinite(xy), axis=1)
        xy = xy[keep]
        k = (t0 + np.arange(x.shape[0]))[keep]
        self.log.send(self.log.path("phase/state"), k,
                      lambda rows: rr.Points2D.columns(positions=xy[rows], radii=np.full(len(k[rows]), -5.0),
                                                       colors=np.tile(RUN_COLORS["state"], (len(k[rows]), 1))))

    def step_of(self, seconds: float) -> int:
        return int(np.floor(seconds / self.dt + 1e-9))

    def sent(self, link: str, msg: dict, nbytes: int) -> None:
        seq = int(msg["seq"])
        s = float(msg["vt"]) * self.dt
        self.sent_s[(link, seq)] = s
        c = self.counts[(link, "sent")] = self.counts[(link, "sent")] + 1
        color = LINK_COLORS[link]
        self.row(f"network/{link}/sent", self.step_of(s), c, s, name=f"{link} sent", color=color)
        self.row(f"network/{link}/bytes", self.step_of(s), nbytes, s, name=f"{link} bytes", color=color, points=True)
        if link == "uplink":
            self.up[seq] = (int(msg["t"]), msg.get("reason", ""))
        else:
            self.plan(seq, msg["plan"])
        if (link, seq) in self.early_drops:  # its drop notice came first (same log time)
            self.early_drops.discard((link, seq))
            self.dropped(link, seq)
        elif link == "uplink":
            self.triggers_in_order()

    def delivered(self, link: str, msg: dict) -> None:
        hop, seq = msg.get("hop"), int(msg["seq"])
        if not hop:
            return
        d = float(hop["vt_delivered"]) * self.dt
        c = self.counts[(link, "delivered")] = self.counts[(link, "delivered")] + 1
        color = LINK_COLORS[link]
        self.row(f"network/{link}/delivered", self.step_of(d), c, d, name=f"{link} delivered", color=color)
        delay = hop.get("delay_ms")
        if delay is None:
            delay = (d - self.sent_s.get((link, seq), d)) * 1e3
        self.row(f"network/{link}/delay_ms", self.step_of(d), float(delay), d, name=f"{link} delay (ms)",
                 color=color, points=True)
        self.sent_s.pop((link, seq), None)
        if link == "uplink":
            self.resolved[seq] = True
            self.triggers_in_order()

    def dropped(self, link: str, seq: int) -> None:
        s = self.sent_s.pop((link, seq), None)
        if s is None:
            self.early_drops.add((link, seq))
            return
        c = self.counts[(link, "dropped")] = self.counts[(link, "dropped")] + 1
        self.row(f"network/{link}/dropped", self.step_of(s), c, s, name=f"{link} dropped", color=DROP_COLORS[link])
        if link == "uplink":
            self.resolved[seq] = False
            self.triggers_in_order()

    def triggers_in_order(self) -> None:
        """Trigger instants in uplink sequence order (as the replay has them): each delivered
        measurement once every earlier one is delivered or dropped."""
        while self.next_seq in self.resolved and self.next_seq in self.up:
            seq = self.next_seq
            delivered = self.resolved.pop(seq)
            step, reason = self.up.pop(seq)
            self.next_seq += 1
            if not delivered or step is None:
                continue
            gap = 0 if self.last_trigger is None else step - self.last_trigger
            self.last_trigger = step
            self.texts.setdefault("trigger/reason", []).append((step, str(reason), "INFO"))
            self.row(f"trigger/{entity_prefix(str(reason))}", step, float(gap), name=str(reason),
                     color=REASON_COLORS.get(reason, OTHER_REASON_COLOR), points=True)
            self.triggers.append((step, reason))
            self.marks.append(step)
        self.trigger_marks()

    def trigger_marks(self, final: bool = False) -> None:
        keep = []
        for k in self.marks:
            known_x = k < self.x.shape[0] or (final and k == self.x.shape[0] and self.x_next is not None)
            if not known_x:
                keep.append(k)
                continue
            xk = self.x[k] if k < self.x.shape[0] else self.x_next
            for i in range(self.n):
                self.row(f"trigger/on_state/x{i + 1}", k, xk[i], name="trigger instants", color=TRIGGER_MARK_COLOR,
                         points=True, marker_size=1.5, shared=True)
            if k < self.T:
                for j in range(self.m):
                    self.row(f"trigger/on_input/u{j + 1}", k, float(self.u_at(k, j)), name="trigger instants",
                             color=TRIGGER_MARK_COLOR, points=True, marker_size=1.5, shared=True)
        self.marks = keep

    def u_at(self, k: int, j: int) -> float:
        return self.u_hist[k, j]

    def plan(self, seq: int, body: dict) -> None:
        from network.messages import plan_from_wire

        p = plan_from_wire(body, self.n, self.m, self.tables)
        t = p.t
        self.plans += 1
        for q, lam in enumerate(np.asarray(p.lam, float).reshape(-1)):
            self.row(f"controller/lambda/lambda{q + 1}", t, lam, name=f"lambda{q + 1}")
        self.row("controller/cost", t, p.cost, name="cost", points=True)
        self.row("controller/H", t, float(p.horizon), name="H", points=True)
        self.plan_t[seq] = t
        if seq in self.solve:
            self.row("controller/solve_time_us", t, self.solve.pop(seq) * 1e6, name="solve time (us)", points=True)
        if p.status != "optimal":
            text = f"{p.status}: {p.note}".rstrip(": ")
            self.texts.setdefault("controller/status", []).append((t, text, "WARN"))
        if self.overlaid < self.live.max_plan_overlays:
            self.new_plans.append(p)
            self.overlaid += 1

    def solve_time(self, seq: int, seconds: float) -> None:
        if seq in self.plan_t:
            self.row("controller/solve_time_us", self.plan_t[seq], seconds * 1e6, name="solve time (us)", points=True)
        else:
            self.solve[seq] = seconds

    def phase_static(self) -> None:
        """The whole trajectory so far and the trigger states (static: the replay's are)."""
        self.phase_sent = time.monotonic()
        if self.n < 2:
            return
        i, j = self.log.plane
        x = self.x if self.x_next is None or not self.final else np.vstack([self.x, self.x_next])
        xy = x[:, [i, j]]
        xy = xy[np.all(np.isfinite(xy), axis=1)]
        rec, path = self.log.rec, self.log.path
        if xy.shape[0]:
            rec.log(path("phase/trajectory"), rr.LineStrips2D([xy], colors=[RUN_COLORS["trajectory"]], radii=[-0.75]),
                    static=True)
        tk = [k for k, _ in self.triggers if k < x.shape[0]]
        if tk:
            colors = [REASON_COLORS.get(r, OTHER_REASON_COLOR) for k, r in self.triggers if k < x.shape[0]]
            rec.log(path("phase/triggers"), rr.Points2D(x[tk][:, [i, j]], colors=colors, radii=-3.0, labels=None),
                    static=True)

    final = False

    def finish(self) -> None:
        """The run's end: the state after its last input, the last marks, everything sent."""
        self.final = True
        if self.x_next is not None:
            t = self.x.shape[0]
            for i in range(self.n):
                self.row(f"plant/state/x{i + 1}", t, self.x_next[i], name=self.xs[i])
            self.phase_state(t, self.x_next.reshape(1, self.n))
        self.trigger_marks(final=True)
        self.send()
        self.phase_static()
