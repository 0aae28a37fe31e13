"""The MCAP recording of a run: writer (deterministic order) and reader (tolerates truncation).

Layout of a recording (all channels JSON, schemas from :data:`network.messages.SCHEMAS`):

* one channel per Zenoh key expression, topic = the key (``ncs/<run>/tx/uplink/measurement``,
  ``ncs/<run>/rx/downlink/plan``, ...), schema = the message type's JSON schema;
* log time = publish time = *virtual* time in ns (``vt * sampling_period_s * 1e9``), so the
  content of a recording depends on the scenario, seed and run id only; wall-clock data lives
  on topics containing ``/diag``;
* run metadata in an MCAP ``Metadata`` record named ``ncs`` (values are JSON strings) and in
  a message on ``ncs/<run>/meta``.

Messages are written in the order (log time, topic, payload): a deterministic tie-break, so the
same messages give the same file whatever order they arrived in.
"""

from __future__ import annotations

import io
import json
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

import zstandard
from mcap.decoder import DecoderFactory
from mcap.exceptions import McapError
from mcap.records import Channel, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from network.keys import is_diag
from network.messages import SCHEMAS
from recordings.run_data import RunData, run_data_from_messages, telemetry_from_batches

PROFILE = "ncs-cosim"


def vt_to_ns(vt_steps: float, sampling_period_s: float) -> int:
    """Virtual time in steps -> MCAP log time in ns (rounded: deterministic)."""
    return int(round(float(vt_steps) * float(sampling_period_s) * 1e9))


class RecordingWriter:
    """Buffers messages and writes them sorted by (log time, topic, payload).

    Parameters
    ----------
    path : str or Path
        The ``.mcap`` file (created, parent directories too).
    metadata : dict
        Run metadata; each value is stored JSON-encoded in the ``ncs`` metadata record.
    chunk_size : int
        Small chunks (64 KiB) so that a run that dies leaves a file readable up to its last
        complete chunk.
    """

    def __init__(self, path: str | Path, metadata: dict, chunk_size: int = 64 * 1024) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "wb")
        self._w = Writer(self._fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile=PROFILE, library="ncs-cosim")
        self._w.add_metadata("ncs", {k: json.dumps(v, sort_keys=True) for k, v in metadata.items()})
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._pending: list[tuple[int, str, bytes, str]] = []
        self.written = 0
        self.closed = False

    def _channel(self, topic: str, msg_type: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._schemas.get(msg_type)
            if sid is None:
                schema = SCHEMAS.get(msg_type, {"type": "object", "title": msg_type})
                sid = self._w.register_schema(
                    name=msg_type, encoding="jsonschema",
                    data=json.dumps(schema, sort_keys=True).encode())
                self._schemas[msg_type] = sid
            cid = self._w.register_channel(topic=topic, message_encoding="json", schema_id=sid,
                                           metadata={"diag": "true" if is_diag(topic) else "false"})
            self._channels[topic] = cid
            self._seq[cid] = 0
        return cid

    def add(self, topic: str, msg_type: str, payload: bytes, log_time_ns: int) -> None:
        """Queue one message (written at the next :meth:`flush_before` past its time)."""
        self._pending.append((int(log_time_ns), topic, bytes(payload), msg_type))

    def flush_before(self, log_time_ns: int | None = None) -> int:
        """Write queued messages with log time < ``log_time_ns`` (all if None), in order."""
        if log_time_ns is None:
            ready, self._pending = self._pending, []
        else:
            ready = [p for p in self._pending if p[0] < log_time_ns]
            self._pending = [p for p in self._pending if p[0] >= log_time_ns]
        ready.sort(key=lambda p: (p[0], p[1], p[2]))
        for t, topic, payload, msg_type in ready:
            cid = self._channel(topic, msg_type)
            self._w.add_message(channel_id=cid, log_time=t, data=payload, publish_time=t,
                                sequence=self._seq[cid])
            self._seq[cid] += 1
        self.written += len(ready)
        self._fh.flush()
        return len(ready)

    def close(self) -> None:
        """Write everything still queued and finish the file (summary, footer)."""
        if self.closed:
            return
        self.flush_before(None)
        self._w.finish()
        self._fh.close()
        self.closed = True


# -- reading ---------------------------------------------------------------------------------
class JsonDecoderFactory(DecoderFactory):
    """For ``mcap.reader.make_reader(..., decoder_factories=[JsonDecoderFactory()])``."""

    def decoder_for(self, message_encoding: str, schema: Optional[Schema]) -> Optional[Callable[[bytes], Any]]:
        """A JSON decoder for ``message_encoding == "json"``, else None (the schema is not needed)."""
        if message_encoding == "json":
            return lambda data: json.loads(data)
        return None


@dataclass
class RecordedMessage:
    """One message of a recording: its topic, log time, schema name, decoded body and bytes."""

    topic: str
    log_time_ns: int
    schema: str
    data: dict
    raw: bytes


@dataclass
class Recording:
    """A recording read back. ``complete`` is False for a truncated file (``error`` says why)."""

    path: Path
    messages: list[RecordedMessage] = field(default_factory=list)
    metadata: dict = field(default_factory=dict)
    schemas: dict[str, dict] = field(default_factory=dict)
    complete: bool = False
    error: str | None = None

    def topics(self) -> list[str]:
        """The topics recorded, sorted, each once."""
        return sorted({m.topic for m in self.messages})

    def on(self, suffix: str) -> list[RecordedMessage]:
        """Messages whose topic ends with ``suffix`` (e.g. ``"tx/uplink/measurement"``)."""
        return [m for m in self.messages if m.topic.endswith(suffix)]

    def stream(self) -> list[tuple[str, int, dict, int]]:
        """Every message as :class:`recordings.run_data.RunMessages` reads them, in file order.

        When the file has no meta message, its ``ncs`` metadata record (the same run metadata)
        stands in for it, first.

        Returns
        -------
        list of (str, int, dict, int)
            ``(topic, log_time_ns, message, payload bytes)``.
        """
        out = [(m.topic, m.log_time_ns, m.data, len(m.raw)) for m in self.messages]
        if "scenario" in self.metadata and not any(
                isinstance(m.data, dict) and m.data.get("type") == "meta" for m in self.messages):
            out.insert(0, (f"ncs/{self.metadata.get('run_id', 'run')}/meta", 0, {"type": "meta", **self.metadata}, 0))
        return out

    def content(self, include_diag: bool = False) -> list[tuple[str, int, bytes]]:
        """(topic, log time, payload) of every message: what two identical runs share."""
        return [(m.topic, m.log_time_ns, m.raw) for m in self.messages
                if include_diag or not is_diag(m.topic)]


def read_recording(path: str | Path) -> Recording:
    """Read a recording; a truncated file yields its complete chunks and ``complete=False``."""
    path = Path(path)
    rec = Recording(path=path)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    data = path.read_bytes()
    reader = StreamReader(io.BytesIO(data), validate_crcs=True)
    saw_footer = saw_data_end = False
    try:
        for record in reader.records:
            if isinstance(record, Schema):
                schemas[record.id] = record
                rec.schemas[record.name] = json.loads(record.data) if record.data else {}
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                ch = channels[record.channel_id]
                sc = schemas.get(ch.schema_id)
                rec.messages.append(RecordedMessage(
                    topic=ch.topic, log_time_ns=record.log_time,
                    schema=sc.name if sc else "", data=json.loads(record.data), raw=record.data))
            elif isinstance(record, Metadata) and record.name == "ncs":
                rec.metadata = {k: json.loads(v) for k, v in record.metadata.items()}
            elif isinstance(record, DataEnd):
                saw_data_end = True
            elif isinstance(record, Footer):
                saw_footer = True
    # a cut file ends inside a record: the stream reader runs out of bytes (EndOfFile, a short
    # struct), or a cut chunk fails to decompress or its CRC check
    except (McapError, EOFError, struct.error, ValueError, KeyError, zstandard.ZstdError) as exc:
        rec.error = f"{type(exc).__name__}: {exc}"
    rec.complete = saw_footer and saw_data_end and rec.error is None
    if not rec.complete and rec.error is None:
        rec.error = "file ends before the MCAP footer (the run did not finish the recording)"
    return rec


def plant_trajectory(rec: Recording) -> dict:
    """Per-step plant telemetry from a recording, as arrays (:func:`recordings.run_data.telemetry_from_batches`).

    Parameters
    ----------
    rec : Recording

    Returns
    -------
    dict
        ``x`` (T+1, n), ``u`` (T, m), ``w`` (T, n), ``trigger`` (T,) reason or None,
        ``source`` (T,) ``"plan"``/``"fallback"``, ``plan_t`` (T,), ``trigger_times`` (the
        steps at which the sensor sent). T is the number of steps intact (fewer than planned
        if the run failed).
    """
    batches = {int(m.data["t0"]): m.data for m in rec.on("plant/telemetry")}
    first = batches.get(0, {})
    n, m = len(first.get("x_next", ())), len(first["u"][0]) if first.get("u") else 0
    tel = telemetry_from_batches(batches, n, m)
    return {"x": tel.x, "u": tel.u, "w": tel.w, "trigger": tel.trigger, "source": tel.source,
            "plan_t": tel.plan_t, "trigger_times": [t for t, r in enumerate(tel.trigger) if r is not None]}


def run_data_from_recording(rec: Recording, *, label: str | None = None) -> RunData:
    """A recording read back (:func:`read_recording`) as :class:`RunData`.

    Parameters
    ----------
    rec : Recording
    label : str, optional
        Defaults to the run id in the topics.

    Returns
    -------
    RunData
        With ``complete`` as the file reader found it, ``metadata["recording"]`` the file's
        path, and a truncated file's damage as its first problem.

    Raises
    ------
    ValueError, KeyError, TypeError
        When the messages hold no run metadata, mix runs, or are malformed.
    """
    run = run_data_from_messages(rec.stream(), label=label)
    run.complete = rec.complete
    run.metadata["recording"] = str(rec.path)
    if not rec.complete:
        run.problems.insert(0, f"the file is truncated or damaged ({rec.error}); "
                               f"{len(rec.messages)} messages read up to the damage")
    return run
