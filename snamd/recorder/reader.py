"""Reading a flight recording back: :func:`read_recording`, tolerant of a missing end.

A file without its MCAP footer (a crash, a kill, a full disk) is read with mcap's streaming
reader to its last complete record; :class:`Recording` says so (``truncated``,
``end_note``), and whether every core input is in it (``exact``).
"""

from __future__ import annotations

import contextlib
import json
import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, DataEnd, Footer, Header, Message, Schema
from mcap.stream_reader import StreamReader

from ..config import ConfigError, SnamConfig, config_from_dict
from ..types import ArmAngles, EndReason, Odometry, StepOutput
from .codec import (
    FORMAT,
    FORMAT_VERSION,
    MCAP_PROFILE,
    SCHEMAS,
    T_ARMS,
    T_CONTROL,
    T_EVENTS,
    T_META,
    T_ODOM,
    T_STEP,
    RecordingError,
    decode_arm_angles,
    decode_number,
    decode_odometry,
    decode_points,
    decode_step_output,
)

_MAGIC = b"\x89MCAP0\r\n"
_READ_RECORD_LIMIT = 256 * 2**20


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
        odoms[seq] = decode_odometry(d)
    elif topic == T_ARMS:
        armss.clear()
        armss[seq] = decode_arm_angles(d)
    elif topic == T_STEP:
        os_, as_ = d["odom_seq"], d["arms_seq"]
        if os_ not in odoms:
            raise ValueError(f"refers to odometry {os_}, which is not the last one recorded")
        if as_ is not None and as_ not in armss:
            raise ValueError(f"refers to arm angles {as_}, which is not the last one recorded")
        armed = d["armed"]
        if not isinstance(armed, bool):
            raise ValueError("armed is not a boolean")
        rec.records.append(StepRecord(seq, decode_number(d["t_s"]), odoms[os_],
                                      None if as_ is None else armss[as_], armed,
                                      decode_step_output(d)))
    elif topic == T_CONTROL:
        if d["op"] == "stop":
            rec.records.append(StopRecord(seq, decode_number(d["t_s"]), EndReason(d["reason"])))
        elif d["op"] == "flush":
            rec.records.append(FlushRecord(seq, decode_number(d["t_s"]),
                                           decode_points(d["points"])))
        else:
            raise ValueError(f"unknown control op {d['op']!r}")
    elif topic == T_EVENTS:
        ev = EventRecord(seq, decode_number(d["t_s"]), str(d["kind"]), str(d["text"]))
        rec.records.append(ev)
        if ev.kind == "recorder":
            if ev.text.startswith("recording truncated: size limit"):
                rec.size_limited = True
            elif "records dropped" in ev.text:
                with contextlib.suppress(ValueError, IndexError):
                    rec.dropped += int(ev.text.split()[0])
