"""The MCAP logger process: drains ``logring`` rings, encodes JSON, writes MCAP.

The real-time loops only copy rows into shared memory (``firmware_py.logring``); this
process does the expensive part on its own core budget, every ``period_s``: measured on
the 2-core development VM, ~15 us of JSON per 12-float message (float repr ~1.2 us each,
kept because it round-trips exactly and reads well in Foxglove) and ~8 us of
``add_message``, plus chunk compression, file I/O and gc.

Crash safety, the design:

* SIGKILL of the producer: the logger polls the producer's pid (from the ring header;
  a zombie counts as dead).  Rows are published index-after-data, so every row the
  producer published is complete: the logger drains them, writes a ``log_stats``
  metadata record, finishes the file (summary, footer) and unlinks the orphaned segments.
* SIGKILL of the logger: the mcap Writer keeps the open chunk in Python memory, so the
  logger closes the chunk and flushes the file to the OS every ``flush_period_s``
  (``Writer.flush`` in mcap >= 1.6, the same steps by hand before).  What a kill can
  lose is bounded by ``flush_period_s + period_s`` (0.35 s by default) of records; the
  file on disk is a valid MCAP prefix (header, metadata, whole chunks, perhaps one cut
  record), which ``read_mcap`` reads, reporting ``truncated=True``.  Data in the OS page
  cache survives a process kill; a power cut is out of scope (no fsync).
* SIGTERM / SIGINT of the logger: drain, finish the file properly, exit 0.

Timestamps: ``log_time`` = ``publish_time`` = the record's own time field (an i8 field in
ns, or an f8 field in s converted to ns) on the session's monotonic clock; ``sequence`` =
the record's index in its ring (mod 2**32), so a reader can see gaps.

JSON: one object per record, arrays as JSON arrays, so Foxglove plots
``/controller.xhat[0]``.  Non-finite floats (NaN, inf), which JSON cannot carry, are
written as ``null``; the schema still says "number" because Foxglove's schema parser
takes a single type.
"""
from __future__ import annotations

import argparse
import atexit
import io
import json
import os
import signal
import struct
import sys
import time
import warnings
import zlib
from typing import Mapping, Sequence

import numpy as np

from firmware_py.logring import ChannelSpec, EventRing, Ring, attach_any

__all__ = ["LoggerProcess", "run_logger", "json_schema", "read_mcap", "McapLog", "bench", "main"]

LIBRARY = "dsmc-hil mcaplog 1"
SCHEMA_PREFIX = "dsmc."


# --------------------------------------------------------------------------- schemas
_JSON_TYPE = {"f8": "number", "i8": "integer", "hex8": "string"}


def json_schema(spec: ChannelSpec) -> dict:
    """The JSON schema of one channel's messages, generated from its field declaration.

    The ``x-dsmc`` key repeats the declaration so that ``read_mcap`` rebuilds the exact
    numpy dtype; schema consumers ignore unknown keywords.
    """
    if spec.kind == "events":
        return {"title": spec.topic, "type": "object",
                "properties": {"t_ns": {"type": "integer", "description": "ns, monotonic clock"},
                               "kind": {"type": "string"}, "text": {"type": "string"}},
                "required": ["t_ns", "kind"], "additionalProperties": True,
                "x-dsmc": json.loads(spec.to_json())}
    props = {}
    for f in spec.fields:
        item = {"type": _JSON_TYPE[f.kind]}
        if f.unit:
            item["description"] = f.unit
        if f.length:
            props[f.name] = {"type": "array", "items": item, "minItems": f.length, "maxItems": f.length}
        else:
            props[f.name] = item
    return {"title": spec.topic, "type": "object", "properties": props,
            "required": [f.name for f in spec.fields], "additionalProperties": False,
            "x-dsmc": json.loads(spec.to_json())}


class _Null:
    """Renders as JSON null through %r (non-finite floats)."""

    def __repr__(self) -> str:
        return "null"


_NULL = _Null()


class _Encoder:
    """Batch encoder: structured rows -> (log_time ns list, JSON bytes list)."""

    def __init__(self, spec: ChannelSpec):
        self.spec = spec
        offs = spec.offsets()
        parts, self.fcols, self.icols, self.hcols = [], [], [], []
        for f in spec.fields:
            k, n = offs[f.name]
            cols = list(range(k, k + n))
            {"f8": self.fcols, "i8": self.icols, "hex8": self.hcols}[f.kind].extend(cols)
            fmt = "%s" if f.kind == "hex8" else "%r"
            val = ("[" + ",".join([fmt] * n) + "]") if f.length else fmt
            parts.append(f'"{f.name}":{val}')
        self.template = "{" + ",".join(parts) + "}"
        k, _ = offs[spec.time_field]
        tf = {f.name: f for f in spec.fields}[spec.time_field]
        self.tcol, self.t_is_ns = k, tf.kind == "i8"
        # CAN frames: show only the dlc bytes of the data word
        self.dlc_col = offs["dlc"][0] if ("dlc" in offs and self.hcols) else None

    def encode(self, rows: np.ndarray) -> tuple[list[int], list[bytes]]:
        n = len(rows)
        raw_f = rows.view(np.float64).reshape(n, self.spec.width)
        raw_i = raw_f.view(np.int64)
        if self.t_is_ns:
            t = raw_i[:, self.tcol].copy()
        else:
            ts = raw_f[:, self.tcol]
            t = np.rint(np.where(np.isfinite(ts), ts, 0.0) * 1e9).astype(np.int64)
        np.maximum(t, 0, out=t)
        obj = np.empty((n, self.spec.width), dtype=object)
        if self.fcols:
            fc = raw_f[:, self.fcols]
            obj[:, self.fcols] = fc
            bad = ~np.isfinite(fc)
            if bad.any():
                sub = obj[:, self.fcols]
                sub[bad] = _NULL
                obj[:, self.fcols] = sub
        if self.icols:
            obj[:, self.icols] = raw_i[:, self.icols]
        for c in self.hcols:
            words = raw_i[:, c]
            dlc = raw_i[:, self.dlc_col] if self.dlc_col is not None else None
            obj[:, c] = [f'"{int(w).to_bytes(8, "little", signed=True)[: (8 if dlc is None else max(0, min(8, int(dlc[j]))))].hex()}"'
                         for j, w in enumerate(words)]
        tmpl = self.template
        return t.tolist(), [(tmpl % tuple(r)).encode() for r in obj.tolist()]


def _metadata_strings(d: Mapping | None) -> dict[str, str]:
    out = {}
    for k, v in (d or {}).items():
        out[str(k)] = v if isinstance(v, str) else json.dumps(v, default=str)
    return out


# --------------------------------------------------------------------------- process
def _pid_alive(pid: int) -> bool:
    """True if ``pid`` runs (a zombie, killed but not yet reaped, counts as dead)."""
    if pid <= 0:
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            state = f.read().rsplit(b")", 1)[1].split()[0]
        return state not in (b"Z", b"X")
    except (OSError, IndexError):
        return os.path.exists(f"/proc/{pid}") or not os.path.isdir("/proc")


def _flush_writer(writer) -> None:
    if hasattr(writer, "flush"):  # mcap >= 1.6: closes the chunk, flushes the stream
        writer.flush()
    else:  # older mcap: the same steps through the name-mangled internals
        writer._Writer__finalize_chunk()
        writer._Writer__flush()
        writer._Writer__stream.flush()


_MSG_HEADER = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log, publish time


def add_messages(writer, channel_id: int, times: Sequence[int], datas: Sequence[bytes], seq0: int = 0) -> None:
    """`writer.add_message` for a batch of one channel's messages, with the same bytes.

    Why: the Python mcap writer spends ~8 us of Python per message (a Message object, nine
    small writes, a length patch), about a third of the logger's CPU; at 5 kHz the two
    loggers took half a core. This writes each record with one header pack into the current
    chunk and keeps the writer's bookkeeping (statistics, message index, chunk times, chunk
    size) per batch. It relies on mcap 1.x's Writer internals; if they are not there it
    falls back to `add_message` (tests/test_mcaplog.py checks the files are byte-identical).
    """
    n = len(times)
    if not n:
        return
    cb = getattr(writer, "_Writer__chunk_builder", None)
    stats = getattr(writer, "_Writer__statistics", None)
    finish = getattr(writer, "_Writer__maybe_finalize_chunk", None)
    limit = getattr(writer, "_Writer__chunk_size", None)
    buf = getattr(getattr(cb, "record_writer", None), "_buffer", None)
    if cb is None or stats is None or finish is None or limit is None or buf is None:
        for j in range(n):
            writer.add_message(channel_id, log_time=times[j], data=datas[j], publish_time=times[j],
                               sequence=(seq0 + j) & 0xFFFFFFFF)
        return
    from mcap.records import MessageIndex
    pack = _MSG_HEADER.pack
    i = 0
    while i < n:
        cb = writer._Writer__chunk_builder
        buf = cb.record_writer._buffer
        write, tell = buf.write, buf.tell
        index = cb.message_indices.get(channel_id)
        if not index:
            index = cb.message_indices[channel_id] = MessageIndex(channel_id=channel_id, records=[])
        records = index.records
        j = i
        while j < n:
            t, d = times[j], datas[j]
            records.append((t, tell()))
            write(pack(5, 22 + len(d), channel_id, (seq0 + j) & 0xFFFFFFFF, t, t))
            write(d)
            j += 1
            if tell() > limit:
                break
        seg = times[i:j]
        lo, hi = min(seg), max(seg)
        cb.message_start_time = lo if cb.num_messages == 0 else min(cb.message_start_time, lo)
        cb.message_end_time = max(cb.message_end_time, hi)
        cb.num_messages += j - i
        stats.message_start_time = lo if stats.message_count == 0 else min(stats.message_start_time, lo)
        stats.message_end_time = max(stats.message_end_time, hi)
        stats.channel_message_counts[channel_id] += j - i
        stats.message_count += j - i
        finish()
        i = j


def run_logger(path: str, ring_names: Sequence[str], metadata: Mapping | None = None, *,
               period_s: float = 0.1, flush_period_s: float = 0.25,
               compression: str = "zstd", chunk_size: int = 8 << 20,
               producer_pid: int | None = None) -> dict:
    """Run the logger in this process until every ring is closed and drained, the
    producer dies, or SIGTERM/SIGINT arrives.  Returns the per-topic stats.

    :param path: output .mcap file (overwritten).
    :param ring_names: shared-memory names of the rings (``Ring.name``).
    :param period_s: drain period, s.
    :param flush_period_s: close the chunk and flush the file at least this often, s
        (the bound on what a SIGKILL of this process loses).
    :param compression: "zstd", "lz4" or "none" (per chunk).
    :raises FileNotFoundError: if a ring does not exist.
    """
    from mcap.writer import CompressionType, Writer

    # A spawn child shares its parent's resource tracker (fd passed at spawn): then an
    # unlink on behalf of a dead producer must also unregister, or the tracker warns.
    from multiprocessing import resource_tracker
    shares_tracker = getattr(resource_tracker._resource_tracker, "_fd", None) is not None

    rings = [attach_any(n) for n in ring_names]
    pid = producer_pid or (rings[0].producer_pid if rings else 0)
    stop = {"sig": None}

    def _on_signal(signum, _frame):
        stop["sig"] = signum

    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
            "none": CompressionType.NONE}[compression]
    f = open(path, "wb")
    writer = Writer(f, chunk_size=chunk_size, compression=comp)
    writer.start(profile="", library=LIBRARY)
    chans, encoders = [], []
    for r in rings:
        schema = json.dumps(json_schema(r.spec)).encode()
        sid = writer.register_schema(SCHEMA_PREFIX + r.spec.topic.strip("/").replace("/", "."),
                                     "jsonschema", schema)
        chans.append(writer.register_channel(r.spec.topic, "json", sid, {"ring": r.name}))
        encoders.append(None if r.spec.kind == "events" else _Encoder(r.spec))
    writer.add_metadata("session", _metadata_strings(metadata))
    _flush_writer(writer)  # header, schemas and session metadata on disk at once
    for r in rings:
        r.mark_attached()

    logged = [0] * len(rings)
    reason = "closed"
    last_flush = time.monotonic()
    try:
        while True:
            t0 = time.monotonic()
            # read the end conditions before draining: all rows before them get drained
            all_closed = all(r.closed for r in rings)
            dead = not _pid_alive(pid)
            sig = stop["sig"]
            for i, r in enumerate(rings):
                rows = r.read()
                if not len(rows):
                    continue
                seq0 = r.read_count - len(rows)
                if encoders[i] is None:
                    times, datas = [], []
                    for ev in EventRing.decode(rows):
                        times.append(max(0, ev["t_ns"]))
                        datas.append(json.dumps(ev, separators=(",", ":"), default=str).encode())
                else:
                    times, datas = encoders[i].encode(rows)
                add_messages(writer, chans[i], times, datas, seq0)
                logged[i] += len(rows)
            now = time.monotonic()
            if now - last_flush >= flush_period_s:
                _flush_writer(writer)
                last_flush = now
            if dead:
                reason = "producer died"
                break
            if sig is not None:
                reason = f"signal {sig}"
                break
            if all_closed and all(r.pending == 0 for r in rings):
                break
            time.sleep(max(0.0, period_s - (time.monotonic() - t0)))
        stats = {r.spec.topic: {**r.stats(), "logged": logged[i]} for i, r in enumerate(rings)}
        writer.add_metadata("log_stats", {"end": reason, **{k: json.dumps(v) for k, v in stats.items()}})
        writer.finish()
    finally:
        f.close()
        for s, h in old.items():
            signal.signal(s, h)
        for r in rings:
            if reason == "producer died":
                r.unlink()  # the owner cannot any more
                if shares_tracker:
                    try:
                        resource_tracker.unregister("/" + r.name, "shared_memory")
                    except Exception:  # tracker already gone: nothing to tell it
                        pass
            else:
                r.close()
    return stats


def _logger_entry(path, ring_names, metadata, kw) -> None:
    run_logger(path, ring_names, metadata, **kw)


class LoggerProcess:
    """The logger as a ``spawn`` child of the producer.

    >>> log = LoggerProcess("run.mcap", [timing, ctrl, events], {"bus": "udp_multicast"})
    >>> log.start()          # returns once the logger has mapped the rings
    >>> ...                  # loop: ring.write(rec.row) per tick
    >>> log.stop()           # marks the rings closed, waits for the finished file
    """

    def __init__(self, path: str, rings: Sequence[Ring], metadata: Mapping | None = None, *,
                 period_s: float = 0.1, flush_period_s: float = 0.25,
                 compression: str = "zstd", chunk_size: int = 8 << 20):
        self.path = os.fspath(path)
        self.rings = list(rings)
        self.metadata = dict(metadata or {})
        self.kw = dict(period_s=period_s, flush_period_s=flush_period_s,
                       compression=compression, chunk_size=chunk_size, producer_pid=os.getpid())
        self._proc = None

    def start(self, timeout_s: float = 30.0) -> "LoggerProcess":
        """Spawn the logger and wait until it has mapped every ring and written the header.

        :raises RuntimeError: if the logger exits or is not ready within ``timeout_s``.
        """
        import multiprocessing as mp
        ctx = mp.get_context("spawn")
        self._proc = ctx.Process(target=_logger_entry, name="mcaplog", daemon=False,
                                 args=(self.path, [r.name for r in self.rings], self.metadata, self.kw))
        self._proc.start()
        # A producer that ends without stop() (an exception past its cleanup, a test) must
        # not hang at exit: multiprocessing joins non-daemon children there, and the logger
        # waits for the rings to close or the producer to die. Registered after
        # multiprocessing's own exit hook, so it runs first (atexit is LIFO).
        atexit.register(self._stop_at_exit)
        deadline = time.monotonic() + timeout_s
        while not all(r.consumer_pid == self._proc.pid for r in self.rings):
            if not self._proc.is_alive():
                raise RuntimeError(f"mcap logger exited with code {self._proc.exitcode} before it was ready")
            if time.monotonic() > deadline:
                self._proc.terminate()
                raise RuntimeError(f"mcap logger not ready after {timeout_s} s")
            time.sleep(0.01)
        return self

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc else None

    def is_alive(self) -> bool:
        return bool(self._proc and self._proc.is_alive())

    def stop(self, timeout_s: float = 30.0) -> int | None:
        """Mark the rings closed, wait for the logger to drain and finish the file;
        SIGTERM it (it still finishes the file) after ``timeout_s``.  Returns its exit code."""
        atexit.unregister(self._stop_at_exit)
        unmarked = sum(not r.mark_closed() for r in self.rings)  # False: its owner unmapped it
        if self._proc is None:
            return None
        # a ring it cannot be told about keeps the logger waiting: SIGTERM it soon instead
        self._proc.join(min(timeout_s, 1.0) if unmarked else timeout_s)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(10.0)
        return self._proc.exitcode

    def _stop_at_exit(self) -> None:
        try:
            self.stop(timeout_s=10.0)
        except Exception:  # at exit: never raise, the file is what matters
            if self._proc is not None and self._proc.is_alive():
                self._proc.terminate()

    def __enter__(self) -> "LoggerProcess":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


# --------------------------------------------------------------------------- reader
class McapLog(dict):
    """``read_mcap`` result: a dict topic -> numpy structured array of rows, plus
    ``events`` (list of dicts), ``metadata`` (name -> dict of str), ``truncated`` (no
    footer: the writer died), ``error`` (what stopped the read, "" if nothing),
    ``other`` (topic -> list of dicts for JSON channels not declared by a ring)."""

    events: list
    metadata: dict
    truncated: bool
    error: str
    other: dict

    @property
    def stats(self) -> dict:
        """Per-topic ring counters the logger stored at the end (empty if truncated)."""
        d = dict(self.metadata.get("log_stats", {}))
        d.pop("end", None)
        return {k: json.loads(v) for k, v in d.items()}


def _reader_dtype(decl: dict) -> np.dtype:
    kinds = {"f8": np.float64, "i8": np.int64, "hex8": "U16"}
    return np.dtype([(n, kinds[k], (ln,)) if ln else (n, kinds[k]) for n, k, ln, *_ in decl["fields"]])


_MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 1, 2, 3, 4, 5, 6
_OP_METADATA = 0x0C
_REC = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")
_CHUNK = struct.Struct("<QQQI")


class _Damaged(Exception):
    pass


def _records(buf: memoryview, pos: int, end: int, out: dict) -> None:
    """Parse MCAP records in buf[pos:end] into ``out``; chunks recursively.  Raises
    _Damaged at a cut or corrupt record (everything before it is already in ``out``)."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Metadata, Schema

    msgs = out["msgs"]
    while pos < end:
        if end - pos < 9:
            raise _Damaged(f"cut record header at byte {pos}")
        op, n = _REC.unpack_from(buf, pos)
        body = pos + 9
        if n > end - body:
            raise _Damaged(f"record opcode {op:#x} at byte {pos} needs {n} bytes, {end - body} left")
        if op == _OP_MESSAGE:
            cid, seq, t_log, _t_pub = _MSG.unpack_from(buf, body)
            msgs.setdefault(cid, []).append(bytes(buf[body + 22: body + n]))
        elif op == _OP_CHUNK:
            _t0, _t1, usize, crc = _CHUNK.unpack_from(buf, body)
            k = body + 28
            (clen,) = struct.unpack_from("<I", buf, k)
            comp = bytes(buf[k + 4: k + 4 + clen]).decode()
            k += 4 + clen
            (rlen,) = struct.unpack_from("<Q", buf, k)
            data = buf[k + 8: k + 8 + rlen]
            if comp == "zstd":
                import zstandard
                data = zstandard.ZstdDecompressor().decompress(bytes(data), max_output_size=usize)
            elif comp == "lz4":
                import lz4.frame
                data = lz4.frame.decompress(bytes(data))
            elif comp:
                raise _Damaged(f"unsupported chunk compression {comp!r}")
            if crc and zlib.crc32(data) != crc:
                raise _Damaged(f"chunk at byte {pos}: CRC mismatch")
            _records(memoryview(data), 0, len(data), out)
        elif op in (_OP_SCHEMA, _OP_CHANNEL, _OP_METADATA):
            rec = {_OP_SCHEMA: Schema, _OP_CHANNEL: Channel, _OP_METADATA: Metadata}[op].read(
                ReadDataStream(io.BytesIO(bytes(buf[body: body + n]))))
            if op == _OP_SCHEMA:
                out["schemas"][rec.id] = rec
            elif op == _OP_CHANNEL:
                out["channels"][rec.id] = rec
            else:
                out["meta"][rec.name] = dict(rec.metadata)
        elif op == _OP_FOOTER:
            out["footer"] = True
        pos = body + n


def _json_many(datas: list) -> list:
    try:  # one C-level parse for the whole channel
        return json.loads(b"[" + b",".join(datas) + b"]")
    except ValueError:
        out = []
        for d in datas:
            try:
                out.append(json.loads(d))
            except ValueError:
                pass
        return out


def _fast_rows(datas: list, decl: dict, dt: np.dtype):
    """All-f8 or all-i8 channels written by this module: strip keys and brackets and let
    numpy parse the numbers (~20x faster than json.loads per message).  None if the text
    does not parse to exactly one row per message (the caller then uses json)."""
    kinds = {f[1] for f in decl["fields"]}
    if kinds not in ({"f8"}, {"i8"}) or not datas:
        return None
    text = b",".join(datas)
    for f in decl["fields"]:
        text = text.replace(b'"%s":' % f[0].encode(), b"")
    text = text.translate(None, b"[]{}")
    if b'"' in text:  # a key this declaration does not know
        return None
    if kinds == {"f8"}:
        text = text.replace(b"null", b"nan")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            vals = np.fromstring(text, dtype=np.float64 if kinds == {"f8"} else np.int64, sep=",")
    except (ValueError, DeprecationWarning):
        return None
    if vals.size != len(datas) * (dt.itemsize // 8):
        return None
    return vals.view(dt).reshape(len(datas))


def read_mcap(path: str) -> McapLog:
    """Read a log written by this module, complete or truncated (no summary, cut in the
    middle of a record): everything before the damage is returned, nothing raises for a
    damaged file.  A parser of its own (struct records, numpy number parsing) because the
    mcap package's pure-Python record reader costs ~25 us per message.

    :raises FileNotFoundError: if ``path`` does not exist.
    """
    with open(path, "rb") as f:
        data = f.read()
    out_raw = {"msgs": {}, "schemas": {}, "channels": {}, "meta": {}, "footer": False}
    error = ""
    if data[:8] != _MAGIC:
        error = "not an MCAP file (bad magic)" if len(data) >= 8 else "file shorter than the MCAP magic"
    else:
        end = len(data) - 8 if data.endswith(_MAGIC) and len(data) >= 16 else len(data)
        try:
            _records(memoryview(data), 8, end, out_raw)
        except _Damaged as e:
            error = str(e)
        except Exception as e:  # anything else a corrupt tail can provoke
            error = f"{type(e).__name__}: {e}"
    schemas, channels = out_raw["schemas"], out_raw["channels"]
    out = McapLog()
    out.events, out.metadata, out.other = [], out_raw["meta"], {}
    out.truncated, out.error = not out_raw["footer"], error
    for cid, datas in out_raw["msgs"].items():
        ch = channels.get(cid)
        if ch is None:
            continue
        decl = None
        sch = schemas.get(ch.schema_id)
        if sch is not None and sch.encoding == "jsonschema":
            try:
                decl = json.loads(sch.data).get("x-dsmc")
            except ValueError:
                decl = None
        if decl is None:
            out.other[ch.topic] = _json_many(datas)
        elif decl.get("kind") == "events":
            out.events.extend(_json_many(datas))
        else:
            dt = _reader_dtype(decl)
            arr = _fast_rows(datas, decl, dt)
            if arr is not None:
                out[ch.topic] = arr
                continue
            dicts = _json_many(datas)
            arr = np.zeros(len(dicts), dt)
            for name in dt.names:
                col = [d.get(name) for d in dicts]
                if dt[name].base.kind == "f":
                    arr[name] = np.array(col, dtype=np.float64)  # null -> NaN
                else:
                    arr[name] = col
            out[ch.topic] = arr
    out.events.sort(key=lambda e: e.get("t_ns", 0))
    return out


# --------------------------------------------------------------------------- bench
def bench(n_writes: int = 200_000, n_log: int = 100_000, out_dir: str | None = None,
          compression: str = "zstd", verbose: bool = True) -> dict:
    """Measure ring.write cost (median and p99, ns), logger throughput (messages/s) and
    bytes per message on disk.  Prints a table; returns the numbers."""
    import tempfile
    from firmware_py.logring import CONTROLLER_FIELDS, TIMING_FIELDS

    res = {}
    with Ring.create("/bench", CONTROLLER_FIELDS, 1 << 14) as ring:
        rec = ring.record()
        row = rec.row
        rec.set(t_s=0.001, y=[0.1, 0.2], xhat=[1, 2, 3, 4, 5], u=0.5, u_dot=-1.0, sigma=0.01)
        write, clock = ring.write, time.perf_counter_ns
        costs = np.empty(n_writes, np.int64)
        tail = ring._hdr  # bench only: free the slots without a consumer
        for k in range(n_writes):
            t0 = clock()
            write(row)
            costs[k] = clock() - t0
            if k & 8191 == 8191:
                tail[16] = ring._head
        res["write_median_ns"] = float(np.median(costs))
        res["write_p99_ns"] = float(np.percentile(costs, 99))
        res["write_clock_overhead_ns"] = float(np.median([-(clock() - clock()) for _ in range(10000)]))

    # the logger's own CPU per message: encode + add_message (+ chunk flushes), in-process
    from mcap.writer import CompressionType, Writer
    spec = ChannelSpec.make("/controller", CONTROLLER_FIELDS)
    rows = np.random.default_rng(0).standard_normal((20_000, spec.width)).view(spec.dtype).reshape(-1)
    buf = io.BytesIO()
    w = Writer(buf, compression={"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                                 "none": CompressionType.NONE}[compression])
    w.start()
    cid = w.register_channel("/controller", "json", w.register_schema("c", "jsonschema", b"{}"))
    enc = _Encoder(spec)
    t0 = time.perf_counter()
    for b in range(0, len(rows), 500):  # 500-row drains, a flush every 5 drains
        times, datas = enc.encode(rows[b:b + 500])
        add_messages(w, cid, times, datas, b)
        if b % 2500 == 0:
            _flush_writer(w)
    w.finish()
    res["logger_cpu_us_per_msg"] = (time.perf_counter() - t0) / len(rows) * 1e6

    tmp = out_dir or tempfile.mkdtemp(prefix="mcapbench")
    path = os.path.join(tmp, "bench.mcap")
    timing = Ring.create("/timing", TIMING_FIELDS, 1 << 15)
    ctrl = Ring.create("/controller", CONTROLLER_FIELDS, 1 << 15)
    try:
        rt, rc = timing.record(), ctrl.record()
        rng = np.random.default_rng(0)
        log = LoggerProcess(path, [timing, ctrl], {"bench": "1"}, period_s=0.02,
                            compression=compression).start()
        half = n_log // 2
        t_start = time.perf_counter()
        for k in range(half):
            while timing.pending > timing.capacity - 2 or ctrl.pending > ctrl.capacity - 2:
                time.sleep(0.001)
            rt.words[:] = (k * 1000, k * 1000, 5_000 + k % 97, 40_000 + k % 13, 9_000, 0, 120_000, 0)
            rc.row[0] = k * 1e-3
            rc.row[1:] = rng.standard_normal(ctrl.width - 1)
            timing.write(rt.row)
            ctrl.write(rc.row)
        log.stop()
        dt = time.perf_counter() - t_start
        res["session_msgs_per_s"] = 2 * half / dt  # producer + logger sharing the CPUs
        res["bytes_per_msg"] = os.path.getsize(path) / (2 * half)
        res["compression"] = compression
        res["dropped"] = timing.dropped + ctrl.dropped
    finally:
        timing.unlink()
        ctrl.unlink()
    if verbose:
        print(f"{'quantity':<28}{'value':>14}")
        for k, v in res.items():
            print(f"{k:<28}{v:>14.1f}" if isinstance(v, float) else f"{k:<28}{v!s:>14}")
    return res


# --------------------------------------------------------------------------- CLI
def main(argv: Sequence[str] | None = None) -> int:
    """``python -m firmware_py.mcaplog --out run.mcap --ring NAME [--ring NAME ...]
    [--meta key=value ...]``; ``python -m firmware_py.mcaplog --bench``."""
    ap = argparse.ArgumentParser(prog="python -m firmware_py.mcaplog", description=main.__doc__)
    ap.add_argument("--out", help="output .mcap path")
    ap.add_argument("--ring", action="append", default=[], help="shared-memory ring name (repeat)")
    ap.add_argument("--meta", action="append", default=[], help="session metadata key=value (repeat)")
    ap.add_argument("--period", type=float, default=0.1, help="drain period, s")
    ap.add_argument("--flush-period", type=float, default=0.25, help="chunk close + file flush period, s")
    ap.add_argument("--compression", choices=["zstd", "lz4", "none"], default="zstd")
    ap.add_argument("--producer-pid", type=int, default=0, help="pid to watch (default: the rings' creator)")
    ap.add_argument("--bench", action="store_true", help="run the benchmark and print its table")
    a = ap.parse_args(argv)
    if a.bench:
        res = bench(compression=a.compression)
        if a.out:
            with open(a.out, "w") as f:
                json.dump(res, f, indent=2)
        return 0
    if not a.out or not a.ring:
        ap.error("--out and at least one --ring are required")
    meta = {}
    for kv in a.meta:
        if "=" not in kv:
            ap.error(f"--meta {kv!r}: expected key=value")
        k, v = kv.split("=", 1)
        meta[k] = v
    run_logger(a.out, a.ring, meta, period_s=a.period, flush_period_s=a.flush_period,
               compression=a.compression, producer_pid=a.producer_pid or None)
    return 0


if __name__ == "__main__":
    sys.exit(main())
