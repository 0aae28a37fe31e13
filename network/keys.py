"""Key expressions of a run: everything lives under ``ncs/<run-id>/``.

Both ends of a link publish on ``tx/<link>/...`` and listen on ``rx/<link>/...``; the shim is
the only node that reads ``tx`` and writes ``rx`` (DESIGN.md, "The loop on the wire").
Anything that depends on the wall clock is published on a key containing ``/diag`` so that
recordings of the same scenario, seed and run id can be compared with those keys left out.
"""

from __future__ import annotations

import re

LINKS = ("uplink", "downlink")
NODES = ("plant", "controller", "shim", "recorder", "launcher")

_RUN_ID = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


def check_run_id(run_id: str) -> str:
    """``run_id`` itself if it is usable inside a key expression, else :class:`ValueError`."""
    if not _RUN_ID.match(run_id):
        raise ValueError(
            f"run id {run_id!r}: use 1-64 letters, digits, '-' or '_' (it becomes a Zenoh key chunk)"
        )
    return run_id


class Keys:
    """The key expressions of one run.

    Parameters
    ----------
    run_id : str
        Letters, digits, ``-`` and ``_`` only.
    """

    def __init__(self, run_id: str) -> None:
        self.run_id = check_run_id(run_id)
        root = f"ncs/{run_id}"
        self.root = root
        self.all = f"{root}/**"
        # the two hops of the uplink (plant -> shim -> controller): measurements
        self.tx_uplink = f"{root}/tx/uplink/measurement"
        self.rx_uplink = f"{root}/rx/uplink/measurement"
        # the two hops of the downlink (controller -> shim -> plant): plans
        self.tx_downlink = f"{root}/tx/downlink/plan"
        self.rx_downlink = f"{root}/rx/downlink/plan"
        # drop notices of the shim (in virtual time they stand for the sender's timeout)
        self.drop_uplink = f"{root}/shim/uplink/drop"
        self.drop_downlink = f"{root}/shim/downlink/drop"
        # the controller's trigger tables (the design message), once, just before its first plan:
        # not through the shim (it is not a plan), recorded like everything else
        self.design = f"{root}/controller/design"
        # per-step plant telemetry, in batches (what `ncs analyze` reads)
        self.telemetry = f"{root}/plant/telemetry"
        # run metadata (scenario as resolved, seed, versions, commit), written by the recorder
        self.meta = f"{root}/meta"
        # launcher <-> nodes: readiness, start, stop
        self.control_ready = f"{root}/control/ready"
        self.control_go = f"{root}/control/go"
        self.control_stop = f"{root}/control/stop"
        self.control_exit = f"{root}/control/exit"
        # the nodes' answers to the launcher's ``where`` (their hop counters, on a hang)
        self.control_where = f"{root}/control/where"
        # the shim hands the recorder both sides of each hop here, eight transmissions' in a message,
        # with the controller's diagnostic (never recorded itself)
        self.shim_hops = f"{root}/shim/hops"

    def event(self, node: str) -> str:
        """Events of a node (fallback applied, late plan, rejected message, ...)."""
        return f"{self.root}/{node}/event"

    def report(self, node: str) -> str:
        """A node's final report (counters), its last message before it closes."""
        return f"{self.root}/{node}/report"

    def diag(self, node: str) -> str:
        """Wall-clock diagnostics of a node (solve times, latencies): left out of comparisons."""
        return f"{self.root}/{node}/diag"

    def link_of(self, key: str) -> str | None:
        """``"uplink"`` / ``"downlink"`` for a key of one of the links, else None."""
        for link in LINKS:
            if f"/{link}/" in key:
                return link
        return None


def is_diag(key: str) -> bool:
    """Whether ``key`` holds wall-clock data (excluded from determinism comparisons)."""
    return "/diag" in key


