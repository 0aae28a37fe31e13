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

import gc
import io
import json
import os
import struct
import zlib
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator, Optional

import orjson
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.decoder import DecoderFactory
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Metadata, Schema
from mcap.writer import CompressionType, Writer

from controller.errors import EXIT_USAGE, NcsError
from network.keys import is_diag
from network.messages import SCHEMAS, MessageError, range_violation, validate
from recordings.run_data import RunData, RunMessages, run_data_from_messages, telemetry_from_batches

if TYPE_CHECKING:  # recordings.run_counts (and the metrics it sums with) is imported by the reader that needs it
    from recordings.run_counts import RunStats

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
            return decode_json
        return None


def decode_json(data: bytes) -> Any:
    """One message's JSON: orjson, falling back to :mod:`json` for what orjson refuses.

    The fallback keeps the stdlib's reading of the odd payload orjson does not take (``NaN``,
    integers beyond 64 bits); anything neither reads raises ``ValueError``.
    """
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError:
        return json.loads(data)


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
        if not any(isinstance(m.data, dict) and m.data.get("type") == "meta" for m in self.messages):
            meta = stand_in_meta(self.metadata, self.path, self.complete)
            if meta is not None:
                out.insert(0, (f"ncs/{meta['run_id']}/meta", 0, meta, 0))
        return out

    def content(self, include_diag: bool = False) -> list[tuple[str, int, bytes]]:
        """(topic, log time, payload) of every message: what two identical runs share."""
        return [(m.topic, m.log_time_ns, m.raw) for m in self.messages
                if include_diag or not is_diag(m.topic)]


def schema_violation(schema_name: str, msg: Any) -> str | None:
    """Why a recorded message cannot be read: a value beyond its schema's range (None: it is
    within, or the channel's schema is not one of ours).

    The readers check what they read against the schemas, as the nodes check what they receive
    (issue 28): a seq of 2^64 - 1 or a vt of 1e300 is damage, never a crash further down. A
    message in another shape (a field of another type, one missing) is judged by the readers
    themselves, message by message, as before (:func:`network.messages.range_violation`).
    """
    if schema_name not in SCHEMAS or not isinstance(msg, dict):
        return None
    return range_violation(schema_name, msg)


def stand_in_meta(metadata: dict, path: Path | str, complete: bool = True) -> dict | None:
    """The meta message a file's ``ncs`` metadata record stands in for, when the file has none.

    None for a file whose record is empty, or for a file cut short whose record lacks the run
    (its meta message may be what was cut: the readers say the recording has no run metadata).
    A whole file whose record is there but is not an ncs run's -- another program's ``ncs``
    record -- is refused, naming what it lacks or which field is wrong.

    Raises
    ------
    RecordingRefused
    """
    if not metadata:
        return None
    required = [k for k in SCHEMAS["meta"]["required"] if k != "type"]
    missing = [k for k in required if k not in metadata]
    if missing and not complete:
        return None
    if missing:
        raise RecordingRefused(f"{path}: its ncs metadata record is not an ncs run's: it lacks "
                               f"{', '.join(missing)} (and the file has no meta message either)")
    known = set(SCHEMAS["meta"]["properties"])
    meta = {"type": "meta", **{k: v for k, v in metadata.items() if k in known}}
    try:
        validate("meta", meta)
    except MessageError as exc:
        raise RecordingRefused(f"{path}: its ncs metadata record is not an ncs run's: {exc}") from None
    return {"type": "meta", **metadata}


@contextmanager
def paused_gc() -> Iterator[None]:
    """The garbage collector off for the block (restored after, as it was).

    Decoding a chunk makes thousands of containers that all survive; each generation-0 pass
    would walk them again (ECOSYSTEM.md: up to 5.5x the decode time on large batches).
    """
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, length
_RECORD_AND_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # the two, for a message record


_MAGIC = b"\x89MCAP0\r\n"
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, uncompressed crc, compression length
# A chunk's records, decompressed, are at most this long: the recorder's chunks are 64 KiB and
# a message at most NCS_MAX_MESSAGE_BYTES (1 MB); a larger size field is damage, refused before
# anything is allocated.
MAX_CHUNK_BYTES = 1 << 30


class RecordingRefused(NcsError):
    """A file that is MCAP but not an ncs recording (another encoding, foreign metadata): exit status 2.

    Not a ``ValueError`` (which the readers take for damage, and read the prefix before it): the
    file is refused whole, in one line that names it and what makes it foreign.
    """

    exit_status = EXIT_USAGE


def _top_records(fh) -> Iterator[tuple[int, bytes]]:
    """The records of an MCAP file outside its chunks, ``(opcode, body)``, up to the footer.

    The data section's CRC (in the ``DataEnd`` record) is checked; the message indexes and the
    summary section are read past without being parsed (nothing here needs them). Each record's
    length is checked against what is left of the file before its body is read: one flipped
    byte in a length field is damage, not a request for exabytes of memory.

    Raises
    ------
    McapError, EOFError
        Bad magic, a CRC mismatch, a length beyond the file's end, or a file that ends inside
        a record.
    """
    size = os.fstat(fh.fileno()).st_size
    magic = fh.read(8)
    if magic != _MAGIC:
        raise McapError(f"not an MCAP file (magic {magic[:8]!r})")
    crc = zlib.crc32(magic)
    in_data = True
    pos = 8
    while True:
        head = fh.read(9)
        if len(head) < 9:
            raise EOFError("the file ends inside a record header")
        opcode, length = _RECORD_HEAD.unpack(head)
        pos += 9
        if length > size - pos:
            raise EOFError(f"a record at byte {pos - 9} (opcode {opcode:#x}) claims {length} bytes, but the file "
                           f"has {size - pos} left (a damaged length, or a file cut short)")
        pos += length
        body = fh.read(length)
        if len(body) < length:
            raise EOFError(f"the file ends inside a record (opcode {opcode:#x}, {length} bytes)")
        if opcode == Opcode.DATA_END and in_data:
            in_data = False
            (expected,) = struct.unpack_from("<I", body, 0)
            if expected != 0 and expected != crc:
                raise McapError(f"data section CRC mismatch (recorded {expected:#010x}, read {crc:#010x})")
        elif in_data:
            crc = zlib.crc32(body, zlib.crc32(head, crc))
        if opcode in (Opcode.CHUNK, Opcode.MESSAGE, Opcode.SCHEMA, Opcode.CHANNEL, Opcode.METADATA,
                      Opcode.DATA_END, Opcode.FOOTER):
            yield opcode, body
        if opcode == Opcode.FOOTER:
            if fh.read(8) != _MAGIC:
                raise EOFError("the file ends before its closing magic")
            return


def _chunk_record(body: bytes) -> Chunk:
    """A chunk record's fields from its body (the compressed records are not copied)."""
    start, end, size, crc, clen = _CHUNK_HEAD.unpack_from(body, 0)
    if size > MAX_CHUNK_BYTES:
        raise McapError(f"a chunk claims {size} bytes uncompressed, above the {MAX_CHUNK_BYTES} a recording's "
                        "chunk holds (a damaged size field)")
    if clen > len(body) - 32:
        raise McapError(f"a chunk's compression name claims {clen} bytes, beyond the chunk")
    compression = bytes(body[32:32 + clen]).decode()
    (n,) = struct.unpack_from("<Q", body, 32 + clen)
    data = memoryview(body)[40 + clen:40 + clen + n]
    if len(data) < n:
        raise EOFError("a chunk ends before its records")
    return Chunk(compression=compression, data=data, message_end_time=end, message_start_time=start,
                 uncompressed_crc=crc, uncompressed_size=size)


@dataclass
class RecordingStream:
    """A recording read in one pass, chunk by chunk, never the whole file in memory.

    Iterating yields ``(topic, log_time_ns, message, payload bytes)`` in file order, the
    items :class:`recordings.run_data.RunReducer` and :func:`recordings.verify.verify_messages`
    read; each iteration reads the file again from its start. The MCAP stream is walked with
    mcap's record reader, but each chunk is decompressed in one call, its records are cut out
    with :mod:`struct`, and its messages are decoded with orjson with the garbage collector
    paused (:func:`paused_gc`). A truncated file yields its complete chunks; after an
    iteration, ``complete``, ``error``, ``count``, ``metadata`` and ``schemas`` say what was
    read. When the file has no meta message, its ``ncs`` metadata record (the same run
    metadata) stands in for it, yielded last.

    Parameters
    ----------
    path : Path
        The ``.mcap`` file.
    topics : callable, optional
        ``topics(topic) -> bool``: only messages on the topics it accepts are decoded and
        yielded (the others are skipped undecoded; ``count`` counts every message read).
    metadata : dict
        Set by reading: the ``ncs`` metadata record (JSON-decoded values).
    schemas : dict
        Set by reading: the embedded JSON schemas by message type.
    complete : bool
        Set by reading: the file ends with its footer and nothing was damaged.
    error : str or None
        Set by reading: why it is not complete.
    count : int
        Set by reading: messages read.
    """

    path: Path
    topics: Optional[Callable[[str], bool]] = None
    metadata: dict = field(default_factory=dict)
    schemas: dict[str, dict] = field(default_factory=dict)
    complete: bool = False
    error: str | None = None
    count: int = 0

    def __post_init__(self) -> None:
        self.path = Path(self.path)

    def __iter__(self) -> Iterator[tuple[str, int, Any, int]]:
        saw_meta = False
        for batch in self.batches():
            with paused_gc():
                items = [(topic, log_ns, decode_json(payload), len(payload)) for topic, _s, log_ns, payload in batch]
            for (topic, name, log_ns, _p), item in zip(batch, items):
                if (why := schema_violation(name, item[2])) is not None:
                    self.invalid(topic, log_ns, why)
                    return
                if not saw_meta and isinstance(item[2], dict) and item[2].get("type") == "meta":
                    saw_meta = True
                yield item
        stand_in = None if saw_meta else self.metadata_message()
        if stand_in is not None:
            yield stand_in

    def invalid(self, topic: str, log_ns: int, why: str) -> None:
        """Stop at a message that fails its schema: the file is damaged from there on."""
        self.complete = False
        self.error = f"a message on {topic} at log time {log_ns} ns fails its schema ({why}); read up to it"

    def metadata_message(self) -> tuple[str, int, dict, int] | None:
        """The file's ``ncs`` metadata record as the meta message it stands in for (read
        after a pass; None when the file has none or its topic is not accepted).

        Returns
        -------
        tuple or None
            ``(topic, 0, message, 0)``.
        """
        meta = stand_in_meta(self.metadata, self.path, self.complete)
        if meta is None:
            return None
        topic = f"ncs/{meta['run_id']}/meta"
        if self.topics is not None and not self.topics(topic):
            return None
        return topic, 0, meta, 0

    def batches(self) -> Iterator[list[tuple[str, str, int, bytes]]]:
        """The messages undecoded, one list per chunk: ``(topic, schema name, log_time_ns, payload)``."""
        for singles, _groups in self.grouped_batches(None):
            yield singles

    def grouped_batches(self, group: Optional[Callable[[str], object]]) -> Iterator[tuple[list, dict]]:
        """The messages undecoded, per chunk: those of the topics ``group`` takes gathered by topic.

        Parameters
        ----------
        group : callable or None
            ``group(topic)``, asked once per channel: a true value gathers its messages.

        Yields
        ------
        singles : list of (str, str, int, bytes)
            ``(topic, schema name, log_time_ns, payload)`` of the other topics, in file order.
        groups : dict
            ``topic -> (log times, payloads)``, each list in file order; a payload is a
            memoryview into the chunk (no copy: a reader that decodes them in one call joins them).
        """
        self.metadata, self.schemas, self.complete, self.error, self.count = {}, {}, False, None, 0
        schema_names: dict[int, str] = {}
        channels: dict[int, tuple[str, str, bool, bool]] = {}  # id -> (topic, schema name, wanted, gathered)
        saw_footer = saw_data_end = False
        accept = self.topics

        def channel(record: Channel) -> None:
            if record.message_encoding != "json":
                raise RecordingRefused(
                    f"{self.path}: channel {record.topic!r} is encoded {record.message_encoding!r}: an ncs recording's "
                    "messages are JSON (message encoding 'json'); this is another program's MCAP file")
            wanted = accept is None or bool(accept(record.topic))
            channels[record.id] = (record.topic, schema_names.get(record.schema_id, ""), wanted,
                                   wanted and group is not None and bool(group(record.topic)))

        def schema(record: Schema) -> None:
            if record.encoding not in ("jsonschema", ""):
                raise RecordingRefused(
                    f"{self.path}: schema {record.name!r} is encoded {record.encoding!r}: an ncs recording's schemas "
                    "are JSON Schema (encoding 'jsonschema'); this is another program's MCAP file")
            schema_names[record.id] = record.name
            self.schemas[record.name] = json.loads(record.data) if record.data else {}

        with open(self.path, "rb") as fh:
            try:
                for opcode, body in _top_records(fh):
                    if opcode == Opcode.CHUNK:
                        batch, groups = self._chunk(_chunk_record(body), channels, channel, schema)
                        if batch or groups:
                            yield batch, {channels[cid][0]: g for cid, g in groups.items()}
                    elif opcode == Opcode.MESSAGE:
                        cid, _seq, log_time, _pub = _MESSAGE_HEAD.unpack_from(body, 0)
                        self.count += 1
                        topic, name, wanted, _gathered = channels[cid]
                        if wanted:
                            yield [(topic, name, log_time, bytes(body[22:]))], {}
                    elif opcode == Opcode.SCHEMA:
                        schema(Schema.read(ReadDataStream(io.BytesIO(body))))
                    elif opcode == Opcode.CHANNEL:
                        channel(Channel.read(ReadDataStream(io.BytesIO(body))))
                    elif opcode == Opcode.METADATA:
                        record = Metadata.read(ReadDataStream(io.BytesIO(body)))
                        if record.name == "ncs":
                            self.metadata = {k: json.loads(v) for k, v in record.metadata.items()}
                    elif opcode == Opcode.DATA_END:
                        saw_data_end = True
                    elif opcode == Opcode.FOOTER:
                        saw_footer = True
            except RecordingRefused:
                raise
            # a cut file ends inside a record (EOFError, a short struct), or a cut chunk fails
            # to decompress or its CRC check
            except (McapError, EOFError, struct.error, ValueError, KeyError, zstandard.ZstdError) as exc:
                self.error = f"{type(exc).__name__}: {exc}"
        self.complete = saw_footer and saw_data_end and self.error is None
        if not self.complete and self.error is None:
            self.error = "file ends before the MCAP footer (the run did not finish the recording)"

    def _chunk(self, chunk: Chunk, channels: dict, channel: Callable, schema: Callable) -> tuple[list, dict]:
        """The messages of one chunk, undecoded (its schema and channel records registered):
        ``(singles, {channel id: (log times, payload views)})`` (:meth:`grouped_batches`)."""
        if chunk.compression == "zstd":
            data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
        elif chunk.compression == "":
            data = chunk.data
        else:
            raise McapError(f"unsupported chunk compression {chunk.compression!r}")
        if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
            raise McapError("chunk CRC mismatch")
        view = memoryview(data)
        out: list[tuple[str, str, int, bytes]] = []
        groups: dict[int, tuple[list, list]] = {}
        pos, end, n = 0, len(data), 0
        unpack_record, unpack_both = _RECORD_HEAD.unpack_from, _RECORD_AND_MESSAGE_HEAD.unpack_from
        MESSAGE, both = int(Opcode.MESSAGE), _RECORD_AND_MESSAGE_HEAD.size
        append = out.append
        while pos < end:
            if pos + both <= end:  # most records are messages: both heads in one unpack
                opcode, length, cid, _seq, log_time, _pub = unpack_both(data, pos)
            else:
                opcode, length = unpack_record(data, pos)
            body = pos + 9
            pos = body + length
            if pos > end:
                raise McapError("a record runs past the end of its chunk")
            if opcode == MESSAGE:
                n += 1
                topic, name, wanted, gathered = channels[cid]
                if gathered:
                    g = groups.get(cid)
                    if g is None:
                        g = groups[cid] = ([], [])
                    g[0].append(log_time)
                    g[1].append(view[body + 22:pos])
                elif wanted:
                    append((topic, name, log_time, bytes(view[body + 22:pos])))
            elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                # rare (once per type and topic): mcap parses them
                stream = ReadDataStream(io.BytesIO(bytes(view[body:pos])))
                if opcode == Opcode.SCHEMA:
                    schema(Schema.read(stream))
                else:
                    channel(Channel.read(stream))
        self.count += n
        return out, groups


def read_recording(path: str | Path) -> Recording:
    """Read a recording; a truncated file yields its complete chunks and ``complete=False``.

    Every message is kept (decoded and as bytes): for tools that need the whole file (``ncs
    play``, tests). The analysis, the replay, the launcher's summary and ``ncs verify`` read
    the file in one pass instead (:class:`RecordingStream`).
    """
    path = Path(path)
    rec = Recording(path=path)
    stream = RecordingStream(path)
    for batch in stream.batches():
        with paused_gc():
            got = [RecordedMessage(topic=topic, log_time_ns=log_ns, schema=name, data=decode_json(payload), raw=payload)
                   for topic, name, log_ns, payload in batch]
        bad = next(((m, why) for m in got if (why := schema_violation(m.schema, m.data)) is not None), None)
        if bad is not None:
            rec.messages.extend(got[:got.index(bad[0])])
            stream.invalid(bad[0].topic, bad[0].log_time_ns, bad[1])
            break
        rec.messages.extend(got)
    rec.metadata, rec.schemas, rec.complete, rec.error = stream.metadata, stream.schemas, stream.complete, stream.error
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
    return _mark_damage(run, rec.path, rec.complete, rec.error, len(rec.messages))


def run_data_from_file(path: str | Path, *, label: str | None = None, plans: str | int = "full") -> RunData:
    """A recording file as :class:`RunData`, read in one streaming pass (:class:`RecordingStream`).

    Nothing but the reduced columns of :class:`recordings.run_data.RunMessages` is kept while
    reading: memory grows by tens of bytes per message (``plans="headers"``: what the run's
    summary reads, without the plans' inputs and predictions), not by the decoded messages.

    Parameters
    ----------
    path : str or Path
    label : str, optional
        Defaults to the run id in the topics.
    plans : str or int
        ``"full"``, ``"headers"`` or the number of plans kept whole
        (:func:`recordings.run_data.run_data_from_messages`).

    Returns
    -------
    RunData
        As :func:`run_data_from_recording` gives for the same file.

    Raises
    ------
    OSError
        The file cannot be opened.
    ValueError, KeyError, TypeError
        When the messages hold no run metadata, mix runs, or are malformed.
    """
    stream = RecordingStream(Path(path))
    rm = RunMessages(plans=plans, bookkeeping=False)
    feed_by_topic(stream, rm)
    if stream.count == 0 and stream.error:
        raise ValueError(f"not a readable MCAP recording ({stream.error})")
    run = run_data_from_messages(rm, label=label)
    return _mark_damage(run, stream.path, stream.complete, stream.error, stream.count)


def run_counts_from_file(path: str | Path, *, label: str | None = None) -> RunStats:
    """A recording file reduced to its summary's counts in one streaming pass.

    What :func:`recordings.analysis.recorded_summary` and :func:`recordings.analysis.analyze`
    read (:class:`recordings.run_counts.RunCounts`): nothing per step is kept, and per
    transmission only the few numbers the summary prints or takes order statistics of.

    Parameters
    ----------
    path : str or Path
    label : str, optional
        Defaults to the run id in the topics.

    Returns
    -------
    RunStats
        With ``complete`` as the file reader found it, ``metadata["recording"]`` the file's
        path, and a truncated file's damage as its first problem.

    Raises
    ------
    OSError
        The file cannot be opened.
    ValueError, KeyError, TypeError
        When the messages hold no run metadata, mix runs, or are malformed.
    """
    from recordings.run_counts import RunCounts

    stream = RecordingStream(Path(path))
    counts = RunCounts(label=label)
    feed_by_topic(stream, counts)
    if stream.count == 0 and stream.error:
        raise ValueError(f"not a readable MCAP recording ({stream.error})")
    return _mark_damage(counts.finish(), stream.path, stream.complete, stream.error, stream.count)


def feed_by_topic(stream: RecordingStream, reader: RunMessages) -> None:
    """Feed a recording to a reader chunk by chunk, a chunk's link messages by topic.

    The messages of each link topic (and the controller's diagnostics) of a chunk go in with
    one decoding call (:meth:`recordings.run_data.RunMessages.add_link_payloads`); the others,
    and a group the reader refuses, one at a time, decoded whole. The readers that take this
    (the columns without verify's bookkeeping, the counts) do not depend on the order of
    messages of different topics; within a topic it is the file's.

    Parameters
    ----------
    stream : RecordingStream
    reader : RunMessages
    """
    add, add_links = reader.add, reader.add_link_payloads
    batches = stream.grouped_batches(lambda topic: reader.link_of(topic) is not None)
    for batch, links in batches:
        with paused_gc():
            for topic, name, log_ns, payload in batch:
                msg = decode_json(payload)
                if (why := schema_violation(name, msg)) is not None:
                    stream.invalid(topic, log_ns, why)
                    batches.close()
                    return
                add(topic, log_ns, msg, len(payload))
            for topic, (times, payloads) in links.items():
                # a group goes in in one call, its types checked by the reader's own decoder; one
                # it refuses (another shape, a number beyond 64 bits) is read one message at a
                # time, each checked against its schema
                if add_links(topic, payloads):
                    continue
                for log_ns, payload in zip(times, payloads):
                    msg = decode_json(payload)
                    name = msg.get("type") if isinstance(msg, dict) else None
                    if (why := schema_violation(str(name), msg)) is not None:
                        stream.invalid(topic, log_ns, why)
                        batches.close()
                        return
                    add(topic, log_ns, msg, len(payload))
    stand_in = None if reader.meta is not None else stream.metadata_message()  # as the iteration does
    if stand_in is not None:
        add(*stand_in)


def _mark_damage(run: RunData, path: Path, complete: bool, error: str | None, count: int) -> RunData:
    run.complete = complete
    run.metadata["recording"] = str(path)
    if not complete:
        run.problems.insert(0, f"the file is truncated or damaged ({error}); "
                               f"{count} messages read up to the damage")
    return run
