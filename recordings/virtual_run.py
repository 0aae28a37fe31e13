"""``ncs run``'s summary from the in-process engine, and its recording if asked.

:func:`in_process_summary` runs one configuration with :func:`network.virtual.run_in_process`
and summarises its messages exactly as ``ncs run --json`` summarises its recording
(:func:`recordings.analysis.recorded_summary` of :func:`recordings.run_counts.run_counts`),
less the wall-clock keys (``wall_s``, ``pids``). With ``record`` it writes the messages to an
MCAP file in the recorder's format (:class:`recordings.mcap_io.RecordingWriter`: the same
schemas, channels, metadata record and message order), which ``ncs verify`` accepts.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

from controller.scenario import Scenario
from network import messages as wire
from network.virtual import VirtualRun, run_in_process
from recordings.analysis import recorded_summary
from recordings.mcap_io import RecordingWriter
from recordings.run_counts import run_counts

def write_recording(run: VirtualRun, path: str | Path) -> Path:
    """Write an in-process run's messages as the recorder writes a run: one MCAP file.

    Parameters
    ----------
    run : VirtualRun
    path : str or Path
        The ``.mcap`` file (parent folders are created).

    Returns
    -------
    Path
    """
    path = Path(path)
    writer = RecordingWriter(path, {**run.metadata, "format_version": wire.FORMAT_VERSION})
    # the messages are in the recorder's order already: write each run of them that the
    # writer's sort (log time, topic, payload) keeps as it is, then the next
    batch_key = None
    for (topic, t_ns, msg, _nbytes), payload in zip(run.messages, run.payloads):
        key = (t_ns, topic, payload)
        if batch_key is not None and key < batch_key:
            writer.flush_before(None)
        # the channel's schema is the message's type, as the recorder checks it is
        writer.add(topic, str(msg["type"]), payload, t_ns)
        batch_key = key
    writer.close()
    return path


def in_process_summary(scn: Scenario, seed: int, steps: int, *, run_id: str | None = None,
                       record: Path | None = None,
                       controller_factory: Callable[[Scenario], Any] | None = None) -> dict:
    """What ``ncs run --json`` prints for this configuration, less its wall-clock keys, in process.

    Parameters
    ----------
    scn : Scenario
        With the network table to run (``scn.net``).
    seed : int
    steps : int
    run_id : str, optional
        Default ``<scenario name>-s<seed>``, as ``ncs run``.
    record : Path, optional
        Write the run's MCAP recording here (``summary["recording"]`` then names it).
    controller_factory : callable, optional
        ``Scenario -> Controller``; default the controller ``ncs run`` builds, on the cached
        chapter-2 design (:func:`network.design_cache.cached_controller`).

    Returns
    -------
    dict
        :func:`recordings.analysis.recorded_summary` of the run, plus ``run_id`` (and
        ``recording``); no ``wall_s`` or ``pids``.
    """
    if controller_factory is None:
        from network.design_cache import cached_controller

        controller_factory = cached_controller
    run = run_in_process(scn, seed, steps, run_id=run_id, controller_factory=controller_factory)
    summary = recorded_summary(run_counts(run.messages))
    if record is not None:
        summary["recording"] = str(write_recording(run, record))
    summary["run_id"] = run.metadata["run_id"]
    return summary
