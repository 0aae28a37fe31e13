"""The plant's telemetry of a recording joined in step order, cut at the first gap.

Part of the one decoder of a run (:mod:`recordings.run_data`, which re-exports these names):
:class:`BatchJoin` keeps batches of steps in order as they arrive, :class:`TelemetryJoin` joins
the plant's telemetry batches into :class:`Telemetry` (states, inputs, disturbances, plan in
force and input source per step), :func:`telemetry_from_batches` does it for batches at hand.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable

import numpy as np


class BatchJoin:
    """The plant's telemetry batches ``[t0, t1)`` taken in step order from step 0.

    A batch that arrives before its predecessor waits (a sound recording has them in order, so
    nothing waits); a batch of steps already taken is ignored. Each batch is parsed and checked
    here (the state and input dimensions are the first batch's) and handed to :meth:`take`.
    """

    def __init__(self) -> None:
        self.T = 0
        self.n = self.m = None
        self.waiting: dict[int, dict] = {}

    def add(self, b: dict) -> None:
        """One telemetry batch (any order; duplicates of a joined batch are ignored)."""
        t0 = int(b["t0"])
        if t0 != self.T:
            if t0 > self.T:
                self.waiting[t0] = b
            return
        self._join(b)
        while self.T in self.waiting:
            self._join(self.waiting.pop(self.T))

    def _join(self, b: dict) -> None:
        t1 = int(b["t1"])
        k = t1 - self.T
        if self.n is None:
            self.n = len(b["x_next"]) if b.get("x_next") is not None else (len(b["x"][0]) if b["x"] else 0)
            self.m = len(b["u"][0]) if b["u"] else 0
        x = np.asarray(b["x"], float).reshape(k, self.n)
        u = np.asarray(b["u"], float).reshape(k, self.m)
        w = np.asarray(b["w"], float).reshape(k, self.n)
        plan_t = np.asarray(b["plan_t"], np.int64).reshape(k)
        trig, src = b["trigger"], b["source"]
        if len(trig) != k or len(src) != k:
            raise ValueError(f"telemetry batch [{self.T}, {t1}) holds {len(trig)} triggers and {len(src)} sources")
        self.take(x, u, w, plan_t, trig, src, np.asarray(b["x_next"], float))
        self.T = t1

    def take(self, x: np.ndarray, u: np.ndarray, w: np.ndarray, plan_t: np.ndarray, trigger: list, source: list,
             x_next: np.ndarray) -> None:
        """The next batch's steps ``T..T+k-1``: shapes (k, n), (k, m), (k, n), (k,), then lists of
        k, and the state after the batch's last input."""
        raise NotImplementedError


class TelemetryJoin(BatchJoin):
    """The plant's telemetry batches joined from step 0 as they arrive (:class:`BatchJoin`).

    Batches are written into preallocated arrays. :meth:`result` is the :class:`Telemetry` of
    the intact prefix.
    """

    def __init__(self) -> None:
        super().__init__()
        self.x = self.u = self.w = None
        self.plan_t = None
        self.trigger: list = []
        self.source: list = []
        self.x_next = None
        self._capacity = 0
        self._reserve = 0
        self._strings: dict[Any, Any] = {}

    def reserve(self, steps: int) -> None:
        """Expect ``steps`` steps (the arrays are sized once)."""
        self._reserve = max(self._reserve, int(steps))

    def _grow(self, need: int) -> None:
        cap = max(need, self._reserve, 2 * self._capacity, 64)
        for name, width, dtype in (("x", self.n, float), ("u", self.m, float), ("w", self.n, float),
                                   ("plan_t", None, np.int64)):
            old = getattr(self, name)
            new = np.empty((cap,) if width is None else (cap, width), dtype)
            if old is not None:
                new[: self.T] = old[: self.T]
            setattr(self, name, new)
        self._capacity = cap

    def take(self, x: np.ndarray, u: np.ndarray, w: np.ndarray, plan_t: np.ndarray, trigger: list, source: list,
             x_next: np.ndarray) -> None:
        """Write the batch into the arrays (:meth:`BatchJoin.take`)."""
        t1 = self.T + len(plan_t)
        if t1 > self._capacity:
            self._grow(t1)
        s = slice(self.T, t1)
        self.x[s], self.u[s], self.w[s], self.plan_t[s] = x, u, w, plan_t
        strings = self._strings
        self.trigger.extend(strings.setdefault(r, r) for r in trigger)
        self.source.extend(strings.setdefault(r, r) for r in source)
        self.x_next = x_next

    def result(self, n: int, m: int, release: bool = False) -> "Telemetry":
        """The intact prefix as a :class:`Telemetry` (``n``, ``m``: the scenario's dimensions).

        With ``release`` the join hands its arrays over instead of copying them (and is then
        empty): one run's telemetry is in memory once, not twice.
        """
        T = self.T
        if T and (self.n, self.m) != (n, m):
            raise ValueError(f"telemetry of dimensions n={self.n}, m={self.m}; the scenario has n={n}, m={m}")
        keep = (lambda a: a) if release else np.copy
        x = self.x[:T].reshape(T, n) if T else np.zeros((0, n))
        if self.x_next is not None:
            x = np.vstack([x, self.x_next.reshape(1, n)])
        else:
            x = keep(x)
        out = Telemetry(x=x, u=keep((self.u[:T] if T else np.zeros((0, m))).reshape(T, m)),
                        w=keep((self.w[:T] if T else np.zeros((0, n))).reshape(T, n)),
                        trigger=self.trigger[:T] if not release else self.trigger,
                        source=self.source[:T] if not release else self.source,
                        plan_t=(self.plan_t[:T].tolist() if T else []) if not release else [],
                        ignored=sum(1 for t0 in self.waiting if t0 > T))
        if release:
            del out.trigger[T:], out.source[T:]
            self.__init__()
        return out


@dataclass
class Telemetry:
    """The plant's record of every step: its telemetry batches from step 0 up to the first gap.

    Parameters
    ----------
    x, u, w : ndarray, shapes (T + 1, n), (T, m), (T, n)
        States (``x[T]`` after the last input; (0, n) when no batch is intact), inputs, disturbances.
    trigger, source, plan_t : list
        Per step: why the sensor sent (None: it did not), where the input came from (``"plan"``
        or ``"fallback"``), the step of that plan (-1 for the fallback).
    ignored : int
        Batches after the first gap, left out.
    """

    x: np.ndarray
    u: np.ndarray
    w: np.ndarray
    trigger: list
    source: list
    plan_t: list
    ignored: int = 0

    @property
    def steps(self) -> int:
        """T, the steps intact."""
        return int(self.u.shape[0])


def telemetry_from_batches(batches: dict[int, dict] | Iterable[dict], n: int, m: int) -> Telemetry:
    """The plant's telemetry batches ``[t0, t1)`` joined from step 0 to the first gap.

    Parameters
    ----------
    batches : dict or iterable
        ``{t0: telemetry message}``, or the messages themselves in any order.
    n, m : int
        State and input dimensions (the shapes of empty arrays).

    Returns
    -------
    Telemetry
    """
    join = TelemetryJoin()
    for b in (batches.values() if isinstance(batches, dict) else batches):
        join.add(b)
    if join.n is None:
        join.n, join.m = n, m
    return join.result(n, m)
