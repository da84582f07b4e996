"""Flight recorder: every input and output of the core, in an MCAP file, for replay.

The core is deterministic (same inputs -> same outputs, bit for bit), so a recording of its
inputs reproduces a flight exactly (``snamd replay``), and its outputs let Foxglove show one.

File format
-----------
MCAP (https://mcap.dev/spec), header profile ``snamd``, zstd-compressed chunks, JSON
messages (``message_encoding: json``) with a JSON Schema per channel (``schema_encoding:
jsonschema``, schema names ``snamd.<Name>``). Log time = publish time = the core's ``t_s``
in nanoseconds (clamped at 0); wall time appears only in the meta message. Every message
carries a ``seq`` (per topic) so a step can refer to its inputs. Topics:

* ``/snamd/meta`` (``snamd.Meta``), once, first: ``format`` = ``snamd-flight-recording``,
  ``format_version`` (1), ``snamd_version``, ``source`` (sim / demo / daemon), ``profile``,
  ``config`` (:func:`snamd.config.config_to_dict`, including the calibrated
  ``vehicle.arm_neutral_deg`` actually flown), ``world``, ``start_wall_time_unix_s``,
  ``start_wall_time_iso`` and whatever the caller's ``meta`` adds (e.g. ``seed``).
* ``/snamd/odometry`` (``snamd.Odometry``): ``seq, t_s, pos_enu_m, vel_enu_m_s, q_wb,
  yaw_rate_rad_s``; written when the sample differs from the last one written.
* ``/snamd/arms`` (``snamd.ArmAngles``): ``seq, t_s, angle_rad`` (null = missing sensor);
  absent for a tick whose arms were None; written when it differs from the last one.
* ``/snamd/step`` (``snamd.Step``), one per ``Core.step``: ``seq, t_s, armed, odom_seq,
  arms_seq`` (null: no arms) and the outputs ``setpoint`` (or null), ``state``,
  ``state_id``, ``wrench``, ``new_map_points`` ([[x, y, z], ...]), ``events``,
  ``end_reason``, ``contact_normal_body``, ``move_dir_body``, ``yaw_rate_filtered_rad_s``.
* ``/snamd/control`` (``snamd.Control``): ``seq, t_s, op`` = ``stop`` (with ``reason``) or
  ``flush`` (with the ``points`` ``Core.flush_map`` returned): calls into the core that are
  inputs too.
* ``/snamd/events`` (``snamd.Event``): ``seq, t_s, kind, text``: link and mode events of
  the caller, and the recorder's own (kind ``recorder``: dropped records, size limit).

Floats are written with Python's shortest round-trip repr, so every value reads back bit
for bit. JSON has no NaN or infinity: a non-finite number is written as the *string*
``"nan"``, ``"inf"`` or ``"-inf"`` where the schema says number (the reader turns them back).

Crash safety
------------
Records are buffered in memory and, at least every ``flush_interval_s``, the open chunk is
closed, appended to the file and fsynced (like snamd/map_writer.py): a SIGKILL or power cut
loses at most the last interval. The header, schemas, channels and meta are written to a
temporary file, fsynced and renamed, so the path never holds a file without its meta. A
file without its footer (a crash) is read to its last complete chunk by
:func:`read_recording` with mcap's streaming reader. A write error (disk full) stops the
recording, truncates the file back to its last complete chunk and is reported once
(``stats``, :meth:`FlightRecorder.drain_events`, the log); the flight goes on. Near
``max_bytes`` a final event ``recording truncated: size limit N reached`` is written and
recording stops; the closed file stays within ``max_bytes``.
"""

from __future__ import annotations

import collections
import contextlib
import datetime
import enum
import errno as errno_mod
import json
import logging
import math
import os
import queue
import struct
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, DataEnd, Footer, Header, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from .config import ConfigError, SnamConfig, config_from_dict, config_to_dict
from .map_writer import fsync_dir
from .types import (
    ArmAngles,
    EndReason,
    Odometry,
    Setpoint,
    State,
    StepOutput,
    WrenchEstimate,
)

__all__ = [
    "FORMAT", "FORMAT_VERSION", "RECORDING_NAME", "TOPICS", "ControlRecord", "EventRecord",
    "FlightRecorder", "FlushRecord", "RecorderError", "Recording", "RecordingError",
    "StepRecord", "StopRecord", "read_recording", "sim_recorder_factory",
]

log = logging.getLogger(__name__)

FORMAT = "snamd-flight-recording"
FORMAT_VERSION = 1
MCAP_PROFILE = "snamd"
RECORDING_NAME = "recording.mcap"       # beside map.ply in a mission folder (as the daemon)
_MAGIC = b"\x89MCAP0\r\n"
_READ_RECORD_LIMIT = 256 * 2**20
_MIN_MAX_BYTES = 64 * 1024
_QUEUE_SIZE = 4096                      # ~80 s of 50 Hz ticks behind a stalled disk

T_META, T_ODOM, T_ARMS = "/snamd/meta", "/snamd/odometry", "/snamd/arms"
T_STEP, T_CONTROL, T_EVENTS = "/snamd/step", "/snamd/control", "/snamd/events"


# --------------------------------------------------------------------------- errors


class RecordingError(ValueError):
    """A file that is not a readable snamd recording; ``str()`` is one line naming it."""


class RecorderError(OSError):
    """The recording file could not be created; ``str()`` is one line naming it."""


# --------------------------------------------------------------------------- JSON


_NONFINITE = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf}


def _finite_or_tag(x: float) -> float | str:
    if math.isfinite(x):
        return x
    return "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf")


def _clean(obj: Any) -> Any:
    """Non-finite floats -> "nan"/"inf"/"-inf" (the slow path, only when one occurs)."""
    if isinstance(obj, float):
        return _finite_or_tag(obj)
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, np.floating):
        return _finite_or_tag(float(obj))
    return obj


def _default(obj: Any) -> Any:
    """Plain values for what json cannot write (float32 widens to float64 exactly)."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, (np.integer, np.bool_)):
        return obj.item()
    if isinstance(obj, enum.Enum):
        return obj.value
    raise TypeError(f"cannot record a {type(obj).__name__}")


_ENC_STRICT = json.JSONEncoder(allow_nan=False, separators=(",", ":"), default=_default)


def dumps(obj: Any) -> bytes:
    """Compact JSON, floats exact, non-finite numbers as tagged strings."""
    try:
        return _ENC_STRICT.encode(obj).encode()
    except ValueError:  # a NaN/inf somewhere: rare, so the walk is paid only then
        return _ENC_STRICT.encode(_clean(obj)).encode()


def _n(v: Any) -> Any:
    """A recorded number back: the tagged non-finite strings become floats."""
    if isinstance(v, str):
        try:
            return _NONFINITE[v]
        except KeyError:
            raise ValueError(f"{v!r} is not a number") from None
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"{v!r} is not a number")
    return v


def _nt(v: Any) -> tuple:
    if not isinstance(v, list):
        raise ValueError(f"{v!r} is not a list")
    return tuple(_n(x) for x in v)


def _nt_opt(v: Any) -> tuple | None:
    return None if v is None else _nt(v)


def _points(v: Any) -> np.ndarray:
    if not v:
        return np.zeros((0, 3))
    arr = np.array([[_n(c) for c in row] for row in v], dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"points must be [[x, y, z], ...], got shape {arr.shape}")
    return arr


# --------------------------------------------------------------------------- schemas

_NUM = {"type": "number", "description": "non-finite values are the strings nan, inf, -inf"}
_INT = {"type": "integer"}


def _vec(n: int, desc: str = "") -> dict[str, Any]:
    d: dict[str, Any] = {"type": "array", "items": _NUM, "minItems": n, "maxItems": n}
    if desc:
        d["description"] = desc
    return d


def _opt(schema: dict[str, Any]) -> dict[str, Any]:
    return {"anyOf": [schema, {"type": "null"}]}


def _obj(title: str, props: dict[str, Any], desc: str = "") -> dict[str, Any]:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title,
            "description": desc, "type": "object", "properties": props,
            "required": list(props)}


_SETPOINT = {"type": "object", "properties": {
    "pos_enu_m": _vec(3), "yaw_rad": _NUM, "acc_ff_enu_m_s2": _vec(3),
    "vel_ff_enu_m_s": _vec(3), "yaw_rate_ff_rad_s": _NUM}}
_WRENCH = {"type": "object", "properties": {
    "f_body_n": _vec(2), "f_world_n": _vec(2), "cov_body_n2": _vec(4, "row-major 2x2"),
    "f_filtered_body_n": _vec(2), "source": {"type": "string"}, "arms_ok": _INT}}
_POINTS = {"type": "array", "items": _vec(3), "description": "world frame (ENU), metres"}

SCHEMAS: dict[str, tuple[str, dict[str, Any]]] = {
    T_META: ("snamd.Meta", {
        "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "snamd.Meta",
        "description": "once, first: what flew, with which configuration",
        "type": "object", "required": ["format", "format_version", "config"],
        "properties": {"format": {"const": FORMAT}, "format_version": _INT,
                       "snamd_version": {"type": "string"}, "source": {"type": "string"},
                       "profile": {"type": "string"}, "config": {"type": "object"},
                       "world": _opt({"type": "string"}),
                       "start_wall_time_unix_s": _NUM,
                       "start_wall_time_iso": {"type": "string"}}}),
    T_ODOM: ("snamd.Odometry", _obj("snamd.Odometry", {
        "seq": _INT, "t_s": _NUM, "pos_enu_m": _vec(3), "vel_enu_m_s": _vec(3),
        "q_wb": _vec(4, "w, x, y, z: body FLU -> world ENU"), "yaw_rate_rad_s": _NUM},
        "core input: vehicle state in ENU/FLU")),
    T_ARMS: ("snamd.ArmAngles", _obj("snamd.ArmAngles", {
        "seq": _INT, "t_s": _NUM,
        "angle_rad": {"type": "array", "items": _opt(_NUM),
                      "description": "relative to the body, not minus neutral; null = missing"}},
        "core input: arm angles")),
    T_STEP: ("snamd.Step", _obj("snamd.Step", {
        "seq": _INT, "t_s": _NUM, "armed": {"type": "boolean"},
        "odom_seq": _INT, "arms_seq": _opt(_INT),
        "setpoint": _opt(_SETPOINT), "state": {"type": "string"}, "state_id": _INT,
        "wrench": _WRENCH, "new_map_points": _POINTS,
        "events": {"type": "array", "items": {"type": "string"}},
        "end_reason": _opt({"type": "string"}),
        "contact_normal_body": _opt(_vec(2)), "move_dir_body": _opt(_vec(2)),
        "yaw_rate_filtered_rad_s": _NUM},
        "one Core.step: its inputs by seq, its outputs")),
    T_CONTROL: ("snamd.Control", _obj("snamd.Control", {
        "seq": _INT, "t_s": _NUM, "op": {"enum": ["stop", "flush"]},
        "reason": _opt({"type": "string"}), "points": _opt(_POINTS)},
        "Core.stop(t, reason) and Core.flush_map() calls (core inputs too)")),
    T_EVENTS: ("snamd.Event", _obj("snamd.Event", {
        "seq": _INT, "t_s": _NUM, "kind": {"type": "string"}, "text": {"type": "string"}},
        "link, mode and recorder events")),
}
TOPICS = tuple(SCHEMAS)


def _snamd_version() -> str:
    try:
        from importlib.metadata import version
        return version("snamd")
    except Exception:  # pragma: no cover - not installed as a package
        return "unknown"


# --------------------------------------------------------------------------- writer


class _Sink:
    """What mcap's Writer writes into: memory until ``commit`` appends it and fsyncs.

    A commit always ends on a record boundary (the Writer writes whole records), so the
    committed file is a valid, footer-less MCAP prefix at every instant.
    """

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.committed = 0
        self.pending = bytearray()

    def write(self, data: bytes) -> int:
        self.pending += data
        return len(data)

    def tell(self) -> int:
        return self.committed + len(self.pending)

    def flush(self) -> None:
        """The Writer's stream flush: durability is ``commit``'s job."""

    def commit(self) -> int:
        if not self.pending:
            return 0
        view = memoryview(bytes(self.pending))
        off = self.committed
        while view:
            n = os.pwrite(self.fd, view, off)
            if n <= 0:  # pragma: no cover - POSIX raises instead
                raise OSError(errno_mod.EIO, "pwrite wrote nothing")
            view = view[n:]
            off += n
        os.fsync(self.fd)
        n = len(self.pending)
        self.committed += n
        self.pending.clear()
        return n


_CLOSE = ("close",)


class Mailbox:
    """A bounded FIFO the control loop appends to without waking the writer thread.

    ``queue.Queue`` notifies a condition variable on every put: the writer thread woke for
    every record, a thread and GIL hand-off inside each 50 Hz tick. Here the loop only
    appends to a deque (atomic under the GIL) and the writer polls it every 20 ms, which
    costs the recording nothing: it is flushed every ``flush_interval_s`` anyway. The same
    ``put_nowait``/``get``/``get_nowait`` and ``queue.Full``/``queue.Empty`` as a Queue.
    """

    POLL_S = 0.02

    def __init__(self, maxsize: int):
        self.maxsize = maxsize
        self._d: collections.deque = collections.deque()

    def put_nowait(self, item) -> None:
        if len(self._d) >= self.maxsize:
            raise queue.Full
        self._d.append(item)

    def put(self, item, timeout: float | None = None) -> None:
        t_end = None if timeout is None else time.monotonic() + timeout
        while len(self._d) >= self.maxsize:
            if t_end is not None and time.monotonic() >= t_end:
                raise queue.Full
            time.sleep(self.POLL_S)
        self._d.append(item)

    def get_nowait(self):
        try:
            return self._d.popleft()
        except IndexError:
            raise queue.Empty from None

    def get(self, timeout: float | None = None):
        t_end = None if timeout is None else time.monotonic() + timeout
        while True:
            try:
                return self._d.popleft()
            except IndexError:
                pass
            left = self.POLL_S if t_end is None else t_end - time.monotonic()
            if left <= 0:
                raise queue.Empty
            time.sleep(min(self.POLL_S, left))


class FlightRecorder:
    """Records every core call of a mission into ``path`` (MCAP; see the module docstring).

    ``record_*`` never block and never raise: with ``threaded`` they enqueue a tuple for a
    writer thread (a full queue drops the record, counts it and says so once in the file
    and the log); without, they serialise inline (the lock-step simulator: no real-time
    loop to protect, and no record may be dropped). The objects passed are serialised
    later, so they must not be mutated afterwards (the core's outputs never are; flushed
    points are copied). The constructor raises :class:`RecorderError` if the file cannot be
    created (ValueError for bad arguments).
    """

    def __init__(self, path: Path, cfg: SnamConfig, *, source: str, meta: dict | None = None,
                 max_bytes: int = 512 * 2**20, flush_interval_s: float = 0.5,
                 threaded: bool = True, queue_size: int = _QUEUE_SIZE,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not flush_interval_s > 0:
            raise ValueError(f"flush_interval_s must be > 0, got {flush_interval_s!r}")
        if max_bytes < _MIN_MAX_BYTES:
            raise ValueError(f"max_bytes must be at least {_MIN_MAX_BYTES}, got {max_bytes}")
        self.path = Path(path)
        self._max_bytes = int(max_bytes)
        self._interval = float(flush_interval_s)
        self._clock = clock
        self._threaded = threaded
        self._events: collections.deque[str] = collections.deque()
        self._lock = threading.Lock()
        self._closed = False
        self._after_close = 0
        # writer-side state (the writer thread only, after the constructor)
        self._seq = dict.fromkeys(TOPICS, 0)
        self._last_body: dict[str, bytes] = {}
        self._last_t_ns = 0
        self._n_msgs = 0
        self._n_steps = 0
        self._durable_msgs = 0
        self._durable_steps = 0
        self._chunk_est = 0          # bytes (uncompressed) added since the last commit
        self._n_chunks = 0
        self._dropped = 0            # caller side: queue full
        self._dropped_reported = 0
        self._not_recorded = 0       # after the size limit or an error
        self._bad_records = 0
        self._stopped: str | None = None   # "size" or "error"
        self._error: str | None = None
        self._failed = False
        self._finished = False

        self._fd = self._create(cfg, source, meta or {})
        self._last_flush = clock()
        self._q: Mailbox | None = None
        self._thread: threading.Thread | None = None
        if threaded:
            self._q = Mailbox(queue_size)
            self._thread = threading.Thread(target=self._run, name="snamd-recorder",
                                            daemon=True)
            self._thread.start()

    # -- creation -----------------------------------------------------------------------

    def _create(self, cfg: SnamConfig, source: str, extra: dict) -> int:
        directory = self.path.parent
        if not directory.is_dir():
            raise RecorderError(errno_mod.ENOENT, f"cannot create recording {self.path}: "
                                f"directory {directory} does not exist")
        tmp = directory / f".{self.path.name}.{os.getpid()}.tmp"
        fd = -1
        try:
            fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_TRUNC | getattr(os, "O_CLOEXEC", 0),
                         0o644)
            self._sink = _Sink(fd)
            self._writer = Writer(self._sink, compression=CompressionType.ZSTD)
            self._writer.start(profile=MCAP_PROFILE, library=f"snamd/{_snamd_version()}")
            self._chan: dict[str, int] = {}
            schema_bytes = 0
            for topic, (name, schema) in SCHEMAS.items():
                data = json.dumps(schema, separators=(",", ":")).encode()
                schema_bytes += len(data) + len(name) + 64
                sid = self._writer.register_schema(name, "jsonschema", data)
                self._chan[topic] = self._writer.register_channel(topic, "json", sid)
            # footer-side reserve: repeated schemas and channels, statistics, summary
            # offsets, footer, plus the final truncation event; chunk indexes are added per
            # chunk in _reserve()
            self._reserve_base = schema_bytes + 64 * len(SCHEMAS) + 2048
            now = time.time()
            meta = dict(extra)
            meta.update({
                "format": FORMAT, "format_version": FORMAT_VERSION,
                "snamd_version": _snamd_version(), "source": source,
                "profile": cfg.profile, "config": config_to_dict(cfg),
                "world": extra.get("world"),
                "start_wall_time_unix_s": now,
                "start_wall_time_iso": datetime.datetime.fromtimestamp(
                    now, datetime.UTC).isoformat(),
            })
            self._add(T_META, 0, json.dumps(_clean(meta), allow_nan=False, default=str,
                                            separators=(",", ":")).encode())
            self._writer.flush()
            self._n_chunks += 1
            self._sink.commit()
            self._chunk_est = 0
            self._durable_msgs = self._n_msgs
            if self._sink.committed + self._reserve() > self._max_bytes:
                raise ValueError(f"max_bytes {self._max_bytes} is too small for the meta record "
                                 f"({self._sink.committed} bytes)")
            os.replace(tmp, self.path)
            fsync_dir(directory)
        except OSError as e:
            if fd >= 0:
                os.close(fd)
            tmp.unlink(missing_ok=True)
            raise RecorderError(e.errno, f"cannot create recording {self.path}: "
                                f"{e.strerror or e}") from e
        except ValueError:
            if fd >= 0:
                os.close(fd)
            tmp.unlink(missing_ok=True)
            raise
        return fd

    # -- the caller's API ----------------------------------------------------------------

    def record_step(self, t_s: float, odom: Odometry, arms: ArmAngles | None, armed: bool,
                    res: StepOutput) -> None:
        self._submit(("step", t_s, odom, arms, armed, res))

    def record(self, t_s: float, odom: Odometry, arms: ArmAngles | None,
               res: StepOutput) -> None:
        """The run_sim hook: a step of an armed vehicle."""
        self._submit(("step", t_s, odom, arms, True, res))

    def record_stop(self, t_s: float, reason: EndReason) -> None:
        self._submit(("stop", t_s, reason))

    def record_flush(self, t_s: float, points: np.ndarray) -> None:
        try:
            pts = np.array(points, dtype=np.float64, copy=True).reshape(-1, 3)
        except (TypeError, ValueError) as e:
            self._bad(("flush",), e)
            return
        self._submit(("flush", t_s, pts))

    def record_event(self, t_s: float, kind: str, text: str) -> None:
        self._submit(("event", t_s, str(kind), str(text)))

    def drain_events(self) -> list[str]:
        """One-line reports of the recorder (errors, drops, size limit) since the last call."""
        out = []
        while True:
            try:
                out.append(self._events.popleft())
            except IndexError:
                return out

    @property
    def stats(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "messages": self._n_msgs,
            "steps": self._n_steps,
            "messages_durable": self._durable_msgs,
            "steps_durable": self._durable_steps,
            "bytes": self._sink.committed,
            "dropped": self._dropped,
            "not_recorded": self._not_recorded + self._after_close,
            "bad_records": self._bad_records,
            "truncated": self._stopped == "size",
            "error": self._error,
            "closed": self._closed,
        }

    def close(self) -> None:
        """Write the rest and the MCAP footer (summary, indexes); idempotent, never raises."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        if self._thread is not None and self._q is not None:
            while self._thread.is_alive():   # waits only while the writer drains the queue
                try:
                    self._q.put(_CLOSE, timeout=0.5)
                    break
                except queue.Full:
                    continue
            self._thread.join()
        if not self._finished:                # inline, or the writer thread died
            try:
                self._finish()
            except Exception as e:  # pragma: no cover - _finish handles OSError itself
                self._internal_error(e)
                with contextlib.suppress(OSError):
                    os.close(self._sink.fd)

    def __enter__(self) -> FlightRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals: the caller's side ------------------------------------------------------

    def _submit(self, item: tuple) -> None:
        if self._closed:
            self._after_close += 1
            if self._after_close == 1:
                log.warning("recorder %s: %s after close, ignored", self.path, item[0])
            return
        if self._q is None:
            self._write_one(item, 0)
            return
        try:
            # the drop count travels with the item: the writer marks the gap where it is
            self._q.put_nowait((self._dropped, item))
        except queue.Full:
            self._dropped += 1
            if self._dropped == 1 or self._dropped == self._dropped_reported + 1:
                self._report(f"recorder {self.path}: queue full, dropping records "
                             "(replay of this flight will not be exact)", warn=True)

    def _report(self, msg: str, warn: bool = False) -> None:
        self._events.append(msg)
        (log.warning if warn else log.error)(msg)

    # -- internals: the writer's side ------------------------------------------------------

    def _run(self) -> None:
        """The writer thread: queue entries are (drops before this item, item)."""
        assert self._q is not None
        while True:
            timeout = max(0.0, self._last_flush + self._interval - self._clock())
            try:
                item = self._q.get(timeout=timeout if self._stopped is None else None)
            except queue.Empty:
                item = None
            if item is _CLOSE:
                self._finish()
                return
            if item is None:
                self._write_one(None, 0)
            else:
                self._write_one(item[1], item[0])

    def _write_one(self, item: tuple | None, dropped_before: int) -> None:
        """Process one item and flush when due; nothing escapes (a bug must not kill the
        writer thread, whose queue would then fill, nor raise into the caller's loop)."""
        try:
            if item is not None:
                self._process(item, dropped_before)
            self._maybe_flush()
        except Exception as e:
            self._internal_error(e)

    def _internal_error(self, e: Exception) -> None:
        if self._stopped is None:
            self._stopped = "error"
            self._failed = True
            self._error = f"{type(e).__name__}: {e}"
            self._report(f"recorder {self.path}: internal error ({self._error}); "
                         "recording stopped")

    def _maybe_flush(self) -> None:
        if self._stopped is None and self._clock() - self._last_flush >= self._interval:
            self._flush()

    def _flush(self) -> None:
        self._last_flush = self._clock()
        if self._failed:
            return
        try:
            if self._chunk_est:
                self._n_chunks += 1
            self._writer.flush()
            self._sink.commit()
        except OSError as e:
            self._fail(e)
            return
        self._chunk_est = 0
        self._durable_msgs = self._n_msgs
        self._durable_steps = self._n_steps

    def _fail(self, e: OSError) -> None:
        self._failed = True
        self._stopped = "error"
        with contextlib.suppress(OSError):  # drop the partial append: valid to the last chunk
            os.ftruncate(self._sink.fd, self._sink.committed)
        self._sink.pending.clear()
        name = errno_mod.errorcode.get(e.errno or 0, "error")
        self._error = f"{name}: {e.strerror or e}"
        self._report(f"recorder {self.path}: write failed ({self._error}); recording stopped, "
                     f"file valid with {self._durable_msgs} messages")

    def _finish(self) -> None:
        self._finished = True
        if self._q is not None:  # anything still queued behind the close request
            while True:
                try:
                    item = self._q.get_nowait()
                except queue.Empty:
                    break
                if item is not _CLOSE:
                    self._process(item[1], item[0])
        if self._stopped is None:          # drops just before the end are marked too
            self._note_drops(self._dropped, self._last_t_ns / 1e9)
        try:
            if not self._failed:
                self._flush()  # the last chunk first: durable even if the footer fails
            if not self._failed:
                try:
                    self._writer.finish()
                    self._sink.commit()
                    self._durable_msgs = self._n_msgs
                    self._durable_steps = self._n_steps
                except OSError as e:
                    self._fail(e)
        finally:
            with contextlib.suppress(OSError):
                os.close(self._sink.fd)

    def _reserve(self) -> int:
        """Bytes kept free for the footer side and a final event (chunk indexes grow)."""
        return self._reserve_base + (self._n_chunks + 2) * (120 + 12 * len(SCHEMAS))

    def _t_ns(self, t_s: Any) -> int:
        try:
            t = float(t_s)
        except (TypeError, ValueError):
            return self._last_t_ns
        if not math.isfinite(t):
            return self._last_t_ns
        self._last_t_ns = min(max(0, round(t * 1e9)), 2**63 - 1)
        return self._last_t_ns

    def _add(self, topic: str, t_ns: int, data: bytes) -> None:
        self._writer.add_message(self._chan[topic], log_time=t_ns, data=data,
                                 publish_time=t_ns, sequence=self._n_msgs & 0xFFFFFFFF)
        self._n_msgs += 1
        self._chunk_est += len(data) + 31 + 16   # record framing + message index entry

    def _fits(self, n_bytes: int) -> bool:
        size = self._sink.tell() + self._chunk_est + n_bytes
        return size + self._reserve() <= self._max_bytes

    def _body(self, topic: str, fields: dict[str, Any]) -> bytes:
        """The message with its per-topic seq; the seq itself is the next one."""
        self._seq[topic] += 1
        fields["seq"] = self._seq[topic]
        return dumps(fields)

    def _input_seq(self, topic: str, fields: dict[str, Any],
                   out: list[tuple[str, bytes]]) -> int:
        """Seq of this input: the last one's if identical (JSON-equal), else a new message."""
        body = dumps(fields)
        if self._last_body.get(topic) == body:
            return self._seq[topic]
        self._last_body[topic] = body
        self._seq[topic] += 1
        out.append((topic, b'{"seq":%d,' % self._seq[topic] + body[1:]))
        return self._seq[topic]

    def _process(self, item: tuple, dropped_before: int = 0) -> None:
        if self._stopped is not None:
            self._not_recorded += 1
            return
        try:
            self._note_drops(dropped_before, item[1])
            kind = item[0]
            if kind == "step":
                if self._emit(*self._encode_step(*item[1:])):
                    self._n_steps += 1
            elif kind == "stop":
                _, t, reason = item
                rv = reason.value if isinstance(reason, EndReason) else str(reason)
                self._emit([(T_CONTROL, self._body(T_CONTROL, {
                    "t_s": t, "op": "stop", "reason": rv, "points": None}))], self._t_ns(t))
            elif kind == "flush":
                _, t, pts = item
                self._emit([(T_CONTROL, self._body(T_CONTROL, {
                    "t_s": t, "op": "flush", "reason": None, "points": pts}))], self._t_ns(t))
            elif kind == "event":
                _, t, k, text = item
                self._emit([(T_EVENTS, self._body(T_EVENTS, {"t_s": t, "kind": k,
                                                             "text": text}))], self._t_ns(t))
        except (TypeError, ValueError, AttributeError, OverflowError) as e:
            self._bad(item, e)  # a value the encoder cannot write: skip it, say so once

    def _bad(self, item: tuple, e: Exception) -> None:
        self._bad_records += 1
        if self._bad_records == 1:
            self._report(f"recorder {self.path}: cannot record a {item[0]} "
                         f"({type(e).__name__}: {e}); skipped", warn=True)

    def _note_drops(self, dropped_before: int, t_s: Any) -> None:
        """An event where records are missing, so replay can tell it is not exact."""
        if dropped_before <= self._dropped_reported:
            return
        n = dropped_before - self._dropped_reported
        self._dropped_reported = dropped_before
        self._emit([(T_EVENTS, self._body(T_EVENTS, {
            "t_s": t_s, "kind": "recorder",
            "text": f"{n} records dropped (queue full) before t={float(t_s):.3f} s"}))],
            self._t_ns(t_s))

    def _encode_step(self, t_s: float, odom: Odometry, arms: ArmAngles | None, armed: bool,
                     res: StepOutput) -> tuple[list[tuple[str, bytes]], int]:
        t_ns = self._t_ns(t_s)
        msgs: list[tuple[str, bytes]] = []
        odom_seq = self._input_seq(T_ODOM, {
            "t_s": odom.t_s, "pos_enu_m": odom.pos_enu_m, "vel_enu_m_s": odom.vel_enu_m_s,
            "q_wb": odom.q_wb, "yaw_rate_rad_s": odom.yaw_rate_rad_s}, msgs)
        arms_seq = None if arms is None else self._input_seq(
            T_ARMS, {"t_s": arms.t_s, "angle_rad": arms.angle_rad}, msgs)
        sp = res.setpoint
        w = res.wrench
        pts = res.new_map_points
        step = {
            "t_s": t_s, "armed": bool(armed), "odom_seq": odom_seq, "arms_seq": arms_seq,
            "setpoint": None if sp is None else {
                "pos_enu_m": sp.pos_enu_m, "yaw_rad": sp.yaw_rad,
                "acc_ff_enu_m_s2": sp.acc_ff_enu_m_s2, "vel_ff_enu_m_s": sp.vel_ff_enu_m_s,
                "yaw_rate_ff_rad_s": sp.yaw_rate_ff_rad_s},
            "state": res.state.name, "state_id": int(res.state),
            "wrench": {"f_body_n": w.f_body_n, "f_world_n": w.f_world_n,
                       "cov_body_n2": w.cov_body_n2, "f_filtered_body_n": w.f_filtered_body_n,
                       "source": w.source, "arms_ok": w.arms_ok},
            "new_map_points": pts.tolist() if len(pts) else [],
            "events": list(res.events),
            "end_reason": None if res.end_reason is None else res.end_reason.value,
            "contact_normal_body": res.contact_normal_body, "move_dir_body": res.move_dir_body,
            "yaw_rate_filtered_rad_s": res.yaw_rate_filtered_rad_s,
        }
        msgs.append((T_STEP, self._body(T_STEP, step)))
        return msgs, t_ns

    def _emit(self, msgs: list[tuple[str, bytes]], t_ns: int) -> bool:
        if not self._fits(sum(len(d) + 47 for _, d in msgs)):
            self._truncate(t_ns)
            return False
        for topic, data in msgs:
            self._add(topic, t_ns, data)
        return True

    def _truncate(self, t_ns: int) -> None:
        """Size limit: one last event, a flush, then nothing more (the flight goes on)."""
        self._not_recorded += 1
        text = f"recording truncated: size limit {self._max_bytes} reached"
        self._add(T_EVENTS, t_ns, self._body(T_EVENTS, {
            "t_s": t_ns / 1e9, "kind": "recorder", "text": text}))
        self._flush()
        if self._stopped is None:
            self._stopped = "size"
            self._report(f"recorder {self.path}: {text}; not recording the rest of the flight",
                         warn=True)


def sim_recorder_factory(world: Any = None, seed: int | None = None, *, source: str = "sim",
                         name: str = RECORDING_NAME, **kwargs: Any
                         ) -> Callable[[Path, SnamConfig], FlightRecorder]:
    """run_sim's ``recorder_factory``: ``out/recording.mcap``, inline (lock-step: no drops)."""
    meta = {"world": getattr(world, "name", None),
            "world_source": getattr(world, "source", None) or None, "seed": seed}
    kwargs.setdefault("threaded", False)

    def factory(out_dir: Path, cfg: SnamConfig) -> FlightRecorder:
        return FlightRecorder(Path(out_dir) / name, cfg, source=source, meta=meta, **kwargs)

    return factory


# --------------------------------------------------------------------------- reader


@dataclass(frozen=True)
class StepRecord:
    """One ``Core.step``: its inputs and the outputs the flight got."""

    seq: int
    t_s: float
    odom: Odometry
    arms: ArmAngles | None
    armed: bool
    output: StepOutput


@dataclass(frozen=True)
class StopRecord:
    seq: int
    t_s: float
    reason: EndReason


@dataclass(frozen=True)
class FlushRecord:
    seq: int
    t_s: float
    points: np.ndarray


@dataclass(frozen=True)
class EventRecord:
    seq: int
    t_s: float
    kind: str
    text: str


ControlRecord = StopRecord | FlushRecord
Record = StepRecord | StopRecord | FlushRecord | EventRecord


@dataclass
class Recording:
    """A flight as recorded, records in the order the core saw them.

    ``truncated``: the file ends without its MCAP footer (crash, kill, full disk, a copy cut
    short) and was read to its last complete record; ``end_note`` says where and why.
    ``size_limited``: the recorder stopped at its size limit. ``dropped``: records the
    recorder could not take (queue full), from its own events.
    """

    path: Path
    meta: dict[str, Any]
    records: list[Record] = field(default_factory=list)
    truncated: bool = False
    end_note: str = ""
    size_limited: bool = False
    dropped: int = 0

    @property
    def steps(self) -> list[StepRecord]:
        return [r for r in self.records if isinstance(r, StepRecord)]

    @property
    def events(self) -> list[EventRecord]:
        return [r for r in self.records if isinstance(r, EventRecord)]

    @property
    def exact(self) -> bool:
        """Every core input of the flight (up to where it ends) is in the file."""
        return self.dropped == 0

    def map_points(self) -> np.ndarray:
        """The map the flight produced: every step's new points and every flush's."""
        ordered = []
        for r in self.records:
            if isinstance(r, StepRecord) and len(r.output.new_map_points):
                ordered.append(r.output.new_map_points)
            elif isinstance(r, FlushRecord) and len(r.points):
                ordered.append(r.points)
        return np.vstack(ordered) if ordered else np.zeros((0, 3))

    def config(self) -> SnamConfig:
        """The flight's own configuration (with its calibrated arm neutral angles)."""
        try:
            return config_from_dict(self.meta["config"])
        except (ConfigError, KeyError, TypeError) as e:
            raise RecordingError(f"{self.path}: recorded config is not valid ({e})") from None


def _iter_mcap(f: Any, note: list[str]) -> Iterator[Any]:
    """mcap's streaming reader; a damaged or missing end stops it and is noted."""
    it = StreamReader(f, validate_crcs=True, record_size_limit=_READ_RECORD_LIMIT).records
    while True:
        try:
            rec = next(it)
        except StopIteration:
            return
        except (EndOfFile, struct.error, EOFError):
            note.append("the file ends inside a record")
            return
        except (McapError, UnicodeDecodeError, ValueError, MemoryError) as e:
            note.append(f"damaged record ({type(e).__name__}: {e})")
            return
        except Exception as e:  # zstandard.ZstdError etc.: a damaged chunk
            note.append(f"damaged record ({type(e).__name__}: {e})")
            return
        yield rec


def _decode_odom(d: dict) -> Odometry:
    return Odometry(t_s=_n(d["t_s"]), pos_enu_m=_nt(d["pos_enu_m"]),  # type: ignore[arg-type]
                    vel_enu_m_s=_nt(d["vel_enu_m_s"]), q_wb=_nt(d["q_wb"]),  # type: ignore
                    yaw_rate_rad_s=_n(d["yaw_rate_rad_s"]))


def _decode_arms(d: dict) -> ArmAngles:
    a = d["angle_rad"]
    if not isinstance(a, list):
        raise ValueError("angle_rad is not a list")
    return ArmAngles(t_s=_n(d["t_s"]), angle_rad=tuple(None if v is None else _n(v) for v in a))


def _decode_output(d: dict) -> StepOutput:
    sp = d["setpoint"]
    setpoint = None if sp is None else Setpoint(
        _nt(sp["pos_enu_m"]), _n(sp["yaw_rad"]), _nt(sp["acc_ff_enu_m_s2"]),  # type: ignore
        _nt(sp["vel_ff_enu_m_s"]), _n(sp["yaw_rate_ff_rad_s"]))  # type: ignore[arg-type]
    w = d["wrench"]
    wrench = WrenchEstimate(_nt(w["f_body_n"]), _nt(w["f_world_n"]),  # type: ignore[arg-type]
                            _nt(w["cov_body_n2"]), _nt(w["f_filtered_body_n"]),  # type: ignore
                            str(w["source"]), int(w["arms_ok"]))
    er = d["end_reason"]
    return StepOutput(setpoint, State[d["state"]], _points(d["new_map_points"]), wrench,
                      [str(e) for e in d["events"]], None if er is None else EndReason(er),
                      _nt_opt(d["contact_normal_body"]),  # type: ignore[arg-type]
                      _nt_opt(d["move_dir_body"]),  # type: ignore[arg-type]
                      _n(d["yaw_rate_filtered_rad_s"]))


def read_recording(path: str | os.PathLike[str]) -> Recording:
    """Read a recording written by :class:`FlightRecorder`, tolerating a missing end.

    Raises :class:`RecordingError` (one line naming the file and why) for a missing file,
    a file that is not MCAP, not a snamd recording, a newer format, or a malformed message.
    """
    p = Path(path)
    try:
        f = p.open("rb")
    except OSError as e:
        raise RecordingError(f"{p}: cannot read recording ({e.strerror or e})") from None
    with f:
        if f.read(len(_MAGIC)) != _MAGIC:
            raise RecordingError(f"{p}: not an MCAP file (no MCAP magic)")
        f.seek(0)
        return _read(p, f)


def _read(p: Path, f: Any) -> Recording:
    note: list[str] = []
    schemas: dict[int, Schema] = {}
    channels: dict[int, str] = {}          # channel id -> known topic
    odoms: dict[int, Odometry] = {}
    armss: dict[int, ArmAngles] = {}
    rec: Recording | None = None
    footer = False
    in_summary = False
    first = True
    for r in _iter_mcap(f, note):
        if first:
            first = False
            if not isinstance(r, Header):  # pragma: no cover - mcap requires it
                raise RecordingError(f"{p}: MCAP file without a header")
            if r.profile != MCAP_PROFILE:
                raise RecordingError(f"{p}: not a snamd recording (MCAP profile "
                                     f"{r.profile!r}, expected {MCAP_PROFILE!r})")
            continue
        if isinstance(r, Footer):
            footer = True
        elif isinstance(r, DataEnd):
            in_summary = True
        elif in_summary:
            continue
        elif isinstance(r, Schema):
            schemas[r.id] = r
        elif isinstance(r, Channel):
            if r.topic in SCHEMAS:
                want = SCHEMAS[r.topic][0]
                got = schemas.get(r.schema_id)
                got_name = got.name if got else f"#{r.schema_id}"
                if got is None or got.name != want or got.encoding != "jsonschema" \
                        or r.message_encoding != "json":
                    raise RecordingError(f"{p}: channel {r.topic} has schema {got_name!r} "
                                         f"({r.message_encoding}), expected {want!r} (json)")
                channels[r.id] = r.topic
        elif isinstance(r, Message):
            topic = channels.get(r.channel_id)
            if topic is None:
                continue                   # a topic this version does not know: skip
            try:
                d = json.loads(r.data)
                if not isinstance(d, dict):
                    raise ValueError("not a JSON object")
                if topic == T_META:
                    if rec is not None:
                        continue
                    rec = _meta(p, d)
                    continue
                if rec is None:
                    raise RecordingError(f"{p}: {topic} message before the meta record")
                _decode_into(rec, topic, d, odoms, armss)
            except RecordingError:
                raise
            except (ValueError, KeyError, TypeError, IndexError) as e:
                raise RecordingError(f"{p}: message {r.sequence} on {topic} is malformed "
                                     f"({type(e).__name__}: {e})") from None
    if rec is None:
        why = f"; reading stopped: {note[0]}" if note else ""
        raise RecordingError(f"{p}: no {T_META} record (truncated before it, or not written "
                             f"by snamd){why}")
    rec.truncated = not footer or bool(note)    # a footer without its closing magic too
    if rec.truncated:
        rec.end_note = (f"{note[0] if note else 'no MCAP footer'}: read up to the last "
                        "complete record")
    return rec


def _meta(p: Path, d: dict) -> Recording:
    if d.get("format") != FORMAT:
        raise RecordingError(f"{p}: not a snamd recording (meta format {d.get('format')!r})")
    v = d.get("format_version")
    if not isinstance(v, int) or v > FORMAT_VERSION or v < 1:
        raise RecordingError(f"{p}: recording format version {v!r} is not supported "
                             f"(this snamd reads 1..{FORMAT_VERSION})")
    if not isinstance(d.get("config"), dict):
        raise RecordingError(f"{p}: meta record has no config")
    return Recording(p, d)


def _decode_into(rec: Recording, topic: str, d: dict, odoms: dict[int, Odometry],
                 armss: dict[int, ArmAngles]) -> None:
    seq = int(d["seq"])
    if topic == T_ODOM:
        odoms.clear()                      # steps refer to the newest input only
        odoms[seq] = _decode_odom(d)
    elif topic == T_ARMS:
        armss.clear()
        armss[seq] = _decode_arms(d)
    elif topic == T_STEP:
        os_, as_ = d["odom_seq"], d["arms_seq"]
        if os_ not in odoms:
            raise ValueError(f"refers to odometry {os_}, which is not the last one recorded")
        if as_ is not None and as_ not in armss:
            raise ValueError(f"refers to arm angles {as_}, which is not the last one recorded")
        armed = d["armed"]
        if not isinstance(armed, bool):
            raise ValueError("armed is not a boolean")
        rec.records.append(StepRecord(seq, _n(d["t_s"]), odoms[os_],
                                      None if as_ is None else armss[as_], armed,
                                      _decode_output(d)))
    elif topic == T_CONTROL:
        if d["op"] == "stop":
            rec.records.append(StopRecord(seq, _n(d["t_s"]), EndReason(d["reason"])))
        elif d["op"] == "flush":
            rec.records.append(FlushRecord(seq, _n(d["t_s"]), _points(d["points"])))
        else:
            raise ValueError(f"unknown control op {d['op']!r}")
    elif topic == T_EVENTS:
        ev = EventRecord(seq, _n(d["t_s"]), str(d["kind"]), str(d["text"]))
        rec.records.append(ev)
        if ev.kind == "recorder":
            if ev.text.startswith("recording truncated: size limit"):
                rec.size_limited = True
            elif "records dropped" in ev.text:
                with contextlib.suppress(ValueError, IndexError):
                    rec.dropped += int(ev.text.split()[0])
