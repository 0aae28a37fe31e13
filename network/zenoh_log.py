"""What Zenoh itself says about refused TLS handshakes, read back so that a node can say it.

Zenoh reports a refused handshake only in its own log, which its Rust logger writes to file
descriptor 1 (stdout, tracing's default); a node started with ``--tls`` and a certificate of another CA otherwise waited in
silence, and the nodes waiting for it said only ``not up after 30 s`` (issue 28, item 6). With
:func:`watch_handshakes`, called before the session opens, the log goes through a pipe that
this module reads; Python's own ``sys.stdout`` keeps the real stdout. Of Zenoh's lines only
the refusals are kept and shown on stderr, once per endpoint, as one line each:

* the connecting side knows the peer: ``TLS handshake with tls/10.0.0.2:7451 refused: invalid
  peer certificate: BadSignature`` (Zenoh's own words, without its source location);
* the accepting side learns no address from Zenoh: ``a peer's TLS handshake on
  tls/10.0.0.2:7451 was refused: received fatal alert: DecryptError``.

:func:`refusals_note` is what a node's wait (for its peers, for their liveliness tokens) adds to
its error when it gives up. Everything else Zenoh logs is dropped, as it was before.
"""

from __future__ import annotations

import os
import re
import sys
import threading

import zenoh

# Zenoh's orchestrator logs each failed connection attempt at debug level with the endpoint and
# the link's error; its TLS link logs an alert it received at warn level.
ZENOH_LOG_LEVEL = "error,zenoh::net::runtime::orchestrator=debug,zenoh_link_tls=warn"
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_CONNECT = re.compile(r"Unable to connect to configured peer (\S+?)! (.*?)(?:\s*Retry in \S+)?$")
_ALERT = re.compile(r"zenoh_link_tls::\S+: (received fatal alert: \w+)")
_TLS_WORDS = ("TLS", "certificate", "alert", "handshake")
# Zenoh's source locations, at the end of a reason and inside it ("... at /root/.cargo/.../tcp.rs:105.]"), and the
# socket errors a connection attempt meets before any TLS is spoken: the peer not listening yet
# is not a refused handshake (CI once saw "TLS handshake ... refused: Connection refused").
_SOURCE = re.compile(r" at /\S+?\.rs:\d+\.?")
_SOCKET = re.compile(r"os error \d+|Connection refused|Connection reset|timed out|unreachable", re.I)


class HandshakeWatch:
    """The refusals seen so far: endpoint (or ``on <listen endpoint>``) -> Zenoh's reason."""

    def __init__(self) -> None:
        self.node: str | None = None
        self.listen: list[str] = []
        self.seen: dict[str, str] = {}
        self._lock = threading.Lock()
        self._out = None

    def take(self, raw: str) -> str | None:
        """One line of Zenoh's log: the line to show for a refusal seen for the first time, else None."""
        line = _ANSI.sub("", raw).strip()
        m = _CONNECT.search(line)
        if m:
            where, why = m.group(1), _SOURCE.sub("", m.group(2)).rstrip(". ")
            why = why.split(": ", 1)[1] if why.startswith("Can not create a new TLS link") and ": " in why else why
            if not any(w in why for w in _TLS_WORDS) or _SOCKET.search(why):
                return None  # no listener yet, or unreachable: not a refusal, and Zenoh retries
            key, shown = where, f"TLS handshake with {where} refused: {why}"
        else:
            a = _ALERT.search(line)
            if not a:
                return None
            on = ", ".join(self.listen) or "its listening endpoint"
            key, shown = f"on {on}", (f"a peer's TLS handshake on {on} was refused: {a.group(1)} "
                                      "(Zenoh does not say from which address)")
        with self._lock:
            if key in self.seen:
                return None
            self.seen[key] = shown
        return shown

    def note(self) -> str:
        """``; <refusals>`` for an error message, or "" when none was seen."""
        with self._lock:
            shown = list(self.seen.values())
        return "; " + "; ".join(shown) if shown else ""

    def _read(self, fd: int) -> None:
        with os.fdopen(fd, "r", errors="replace") as pipe:
            for raw in pipe:
                shown = self.take(raw)
                if shown is not None:
                    print(f"ncs node {self.node}: {shown}" if self.node else f"ncs: {shown}", file=sys.stderr, flush=True)

    def start(self, node: str | None, listen: list[str]) -> None:
        """Route Zenoh's log through this watch (once per process, before the first session opens)."""
        if self._out is not None:
            return
        self.node, self.listen = node, list(listen)
        sys.stdout.flush()
        sys.stdout = os.fdopen(os.dup(1), "w", buffering=1)  # Python's own output keeps the real stdout
        self._out = sys.stderr
        r, w = os.pipe()
        os.dup2(w, 1)  # Zenoh's logger writes here
        os.close(w)
        threading.Thread(target=self._read, args=(r,), daemon=True, name="zenoh-log").start()
        zenoh.init_log_from_env_or(ZENOH_LOG_LEVEL)


HANDSHAKES = HandshakeWatch()


def watch_handshakes(node: str | None, listen: list[str]) -> None:
    """Show Zenoh's refused TLS handshakes as one line each, and keep them for :func:`refusals_note`."""
    HANDSHAKES.start(node, listen)


def refusals_note() -> str:
    """What a node that gives up waiting adds to its error: the handshakes refused (or "")."""
    return HANDSHAKES.note()
