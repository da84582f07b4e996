"""FlightRecorder / read_recording: exact round trip, crash safety, size and error limits."""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import math
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from snamd.config import load_config
from snamd.recorder import (
    EventRecord,
    FlightRecorder,
    FlushRecord,
    RecorderError,
    RecordingError,
    StepRecord,
    StopRecord,
    dumps,
    read_recording,
)
from snamd.recorder import writer as recorder_mod
from snamd.types import ArmAngles, EndReason, Odometry, Setpoint, State, StepOutput, WrenchEstimate

REPO = Path(__file__).resolve().parents[1]
CFG = load_config(None)


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def never() -> float:
    """A clock that never advances: only the constructor and close() commit."""
    return 0.0


def make_step(i: int) -> tuple[float, Odometry, ArmAngles | None, StepOutput]:
    """A synthetic tick whose values exercise the encoding: awkward floats, -0.0, None."""
    t = i * 0.02
    odom = Odometry(t - 0.004, (0.1 * i + 1e-17, -0.0, 0.30000000000000004),
                    (1 / 3, 2 / 3, 0.0), (0.9999, 0.001, -0.002, math.sqrt(1 - 0.9999**2)),
                    1e-300 * i)
    arms = None if i % 7 == 3 else ArmAngles(t - 0.01, (0.01 * i, None, -0.02, 5e-324))
    pts = np.array([[1.0 + i / 3, -2.0, 0.5]] * (i % 3)).reshape(-1, 3)
    out = StepOutput(
        Setpoint((0.1 * i, math.pi, 0.0), 2 * math.pi - 1e-12, (0.25, -0.125, 0.0),
                 (0.1, 0.0, 0.0), -0.0),
        State(i % 6), pts,
        WrenchEstimate((0.1, -0.2), (0.3, 0.4), (1.0, 0.5, 0.5, 2.0), (0.11, -0.22), "fused",
                       4),
        [f"event {i}"] if i % 5 == 0 else [],
        EndReason.LOOP_CLOSED if i == 40 else None,
        (1.0, 0.0) if i % 2 else None, (0.0, -1.0) if i % 2 else None, 0.123 * i)
    return t, odom, arms, out


def key(obj: object) -> bytes:
    """Bit-exact comparison of nested values (NaN equals NaN, -0.0 differs from 0.0)."""
    if isinstance(obj, StepOutput):
        return dumps([obj.setpoint.__dict__ if obj.setpoint else None, obj.state.name,
                      obj.new_map_points, obj.wrench.__dict__, obj.events,
                      obj.end_reason.value if obj.end_reason else None,
                      obj.contact_normal_body, obj.move_dir_body, obj.yaw_rate_filtered_rad_s])
    return dumps(obj.__dict__ if obj is not None else None)


def record_n(path: Path, n: int, clock=never, **kw) -> FlightRecorder:
    rec = FlightRecorder(path, CFG, source="sim", meta={"world": "box", "seed": 3},
                         threaded=False, clock=clock, **kw)
    for i in range(n):
        t, odom, arms, out = make_step(i)
        rec.record_step(t, odom, arms, i % 4 != 1, out)
    return rec


# -- round trip -------------------------------------------------------------------------


def test_round_trip_is_bit_exact_including_non_finite_values(tmp_path: Path) -> None:
    path = tmp_path / "flight.mcap"
    rec = record_n(path, 50)
    nan_odom = Odometry(1.01, (math.nan, math.inf, -math.inf), (0.0, 0.0, 0.0),
                        (1.0, 0.0, 0.0, 0.0), math.nan,
                        specific_force_body_m_s2=(0.1, math.nan, 9.81))
    _, _, _, out = make_step(2)
    rec.record_step(1.01, nan_odom, None, True, out)
    rec.record_stop(1.02, EndReason.STOPPED)
    flushed = np.array([[0.1, 0.2, 0.3], [math.nan, 1.0, 2.0]])
    rec.record_flush(1.03, flushed)
    flushed[0, 0] = 99.0                 # the recorder copied: later edits do not leak in
    rec.record_event(1.04, "link", "heartbeat lost")
    rec.close()
    rec.close()                          # idempotent

    r = read_recording(path)
    assert not r.truncated and r.exact and not r.size_limited
    assert r.meta["format"] == "snamd-flight-recording" and r.meta["source"] == "sim"
    assert r.meta["world"] == "box" and r.meta["seed"] == 3
    assert r.meta["config"]["vehicle"]["arm_neutral_deg"] == [0.0, 0.0, 0.0, 0.0]
    assert r.config() == CFG
    steps = r.steps
    assert len(steps) == 51
    for i, s in enumerate(steps[:50]):
        t, odom, arms, out = make_step(i)
        assert s.t_s == t and s.armed == (i % 4 != 1)
        assert key(s.odom) == key(odom) and key(s.arms) == key(arms)
        assert key(s.output) == key(out)
        assert s.output.state == out.state and s.output.end_reason == out.end_reason
    o = steps[50].odom
    assert math.isnan(o.pos_enu_m[0]) and o.pos_enu_m[1:] == (math.inf, -math.inf)
    assert math.isnan(o.yaw_rate_rad_s)
    sf = o.specific_force_body_m_s2            # the accelerometer survives, NaN and all
    assert sf is not None and sf[0] == 0.1 and math.isnan(sf[1]) and sf[2] == 9.81
    assert steps[0].odom.specific_force_body_m_s2 is None
    assert math.copysign(1.0, steps[0].odom.pos_enu_m[1]) == -1.0   # -0.0 survives
    assert steps[3].odom.pos_enu_m[0] == 0.1 * 3 + 1e-17
    assert steps[1].arms is not None and steps[1].arms.angle_rad[3] == 5e-324
    assert isinstance(r.records[51], StopRecord) and r.records[51].reason == EndReason.STOPPED
    fl = r.records[52]
    assert isinstance(fl, FlushRecord) and fl.points[0].tolist() == [0.1, 0.2, 0.3]
    assert math.isnan(fl.points[1, 0])
    assert [(e.kind, e.text) for e in r.events] == [("link", "heartbeat lost")]
    # the map the flight produced, in order
    want = np.vstack([make_step(i)[3].new_map_points for i in range(50)]
                     + [make_step(2)[3].new_map_points, fl.points])
    np.testing.assert_array_equal(r.map_points(), want)


def test_file_is_standard_mcap_with_json_schemas_and_strict_json(tmp_path: Path) -> None:
    path = tmp_path / "flight.mcap"
    rec = record_n(path, 20)
    rec.record_step(1.0, Odometry(1.0, (math.nan,) * 3, (0.0,) * 3, (1.0, 0, 0, 0), 0.0),
                    None, True, make_step(1)[3])
    rec.close()

    def no_constants(name: str) -> None:
        raise AssertionError(f"non-standard JSON constant {name}")

    with path.open("rb") as f:                  # mcap's own indexed reader (Foxglove's way)
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.chunk_count >= 1
        assert reader.get_header().profile == "snamd"
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) >= {"/snamd/meta", "/snamd/odometry", "/snamd/arms", "/snamd/step"}
        for c in summary.channels.values():
            s = summary.schemas[c.schema_id]
            if c.topic.startswith("/snamd/") and s.name.startswith("snamd."):   # replay
                assert c.message_encoding == "json" and s.encoding == "jsonschema"
                assert json.loads(s.data)["type"] == "object"
            else:                                   # the 3D view: Foxglove's own schemas
                assert c.message_encoding == "protobuf" and s.name.startswith("foxglove.")
        assert {topics[t].id for t in ("/tf", "/snamd/pose", "/snamd/scene", "/snamd/map/new")
                } <= set(summary.statistics.channel_message_counts)
        assert "/snamd/map" not in topics           # the whole map is the live view's only
        counts = {topics[t].id: n for t, n in [("/snamd/step", 21), ("/snamd/meta", 1)]}
        for cid, n in counts.items():
            assert summary.statistics.channel_message_counts[cid] == n
        times = []
        for _schema, channel, msg in reader.iter_messages(log_time_order=False):
            if channel.message_encoding != "json":
                continue
            d = json.loads(msg.data, parse_constant=no_constants)
            if channel.topic == "/snamd/step":
                assert msg.log_time == msg.publish_time == round(d["t_s"] * 1e9)
                times.append(msg.log_time)
        assert times == sorted(times) and len(times) == 21


def test_unchanged_inputs_are_written_once_and_steps_refer_to_them(tmp_path: Path) -> None:
    path = tmp_path / "flight.mcap"
    rec = FlightRecorder(path, CFG, source="daemon", threaded=False, clock=never)
    _, odom, arms, out = make_step(1)
    for i in range(5):                         # a 50 Hz loop fed by a slower sensor
        rec.record_step(0.02 * i, odom, arms, True, out)
    rec.close()
    with path.open("rb") as f:
        n = {}
        for _s, c, _m in make_reader(f).iter_messages():
            n[c.topic] = n.get(c.topic, 0) + 1
    assert n["/snamd/odometry"] == 1 and n["/snamd/arms"] == 1 and n["/snamd/step"] == 5
    steps = read_recording(path).steps
    assert len(steps) == 5 and all(key(s.odom) == key(odom) for s in steps)


# -- crash safety ----------------------------------------------------------------------


def test_truncated_at_any_offset_reads_a_prefix(tmp_path: Path) -> None:
    clock = FakeClock()
    path = tmp_path / "flight.mcap"
    rec = FlightRecorder(path, CFG, source="sim", threaded=False, clock=clock,
                         flush_interval_s=0.5)
    sizes = [path.stat().st_size]              # committed ends: every chunk boundary
    for i in range(60):
        t, odom, arms, out = make_step(i)
        rec.record_step(t, odom, arms, True, out)
        clock.t += 0.1                         # a chunk every 5 steps
        if path.stat().st_size != sizes[-1]:
            sizes.append(path.stat().st_size)
    rec.record_event(2.0, "mode", "OFFBOARD")
    rec.close()
    assert len(sizes) > 10
    full = path.read_bytes()
    whole = read_recording(path)
    assert not whole.truncated and len(whole.steps) == 60

    cut = tmp_path / "cut.mcap"
    offsets = set(range(sizes[0], len(full), 97)) | {len(full) - 1, len(full) - 9}
    for s in sizes:
        offsets |= {s - 1, s, s + 1, s + 20}
    n_seen = set()
    for off in sorted(o for o in offsets if sizes[0] <= o < len(full)):
        cut.write_bytes(full[:off])
        r = read_recording(cut)
        assert r.truncated, off
        n = len(r.steps)
        n_seen.add(n)
        for a, b in zip(r.steps, whole.steps, strict=False):
            assert a.seq == b.seq and key(a.output) == key(b.output) and key(a.odom) == key(
                b.odom)
        # everything before the last complete chunk boundary is there
        complete = max(s for s in sizes if s <= off)
        assert n >= 5 * (sizes.index(complete)) - 5, (off, n)
    assert len(n_seen) > 8                     # the cuts really fell all over the file
    for off in (0, 3, 8, 100, sizes[0] // 2, sizes[0] - 80):  # meta incomplete: no recording
        cut.write_bytes(full[:off])
        with pytest.raises(RecordingError) as e:
            read_recording(cut)
        assert str(cut) in str(e.value) and "\n" not in str(e.value)


_CHILD = r"""
import sys, time
from pathlib import Path
from snamd.config import load_config
from snamd.core import Core
from snamd.recorder import FlightRecorder
from snamd.types import ArmAngles, Odometry

def inputs(i):
    t = 0.02 * i
    return t, Odometry(t, (0.001 * i, 0.0, 1.0), (0.05, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), 0.0), \
        ArmAngles(t, (0.0, 0.001 * (i % 10), 0.0, 0.0))

cfg = load_config(None)
core = Core(cfg)
rec = FlightRecorder(Path(sys.argv[1]), cfg, source="sim", flush_interval_s=0.1, threaded=True)
print("READY", flush=True)
i = 0
last = 0.0
while True:
    t, o, a = inputs(i)
    rec.record_step(t, o, a, True, core.step(t, o, a))
    i += 1
    time.sleep(0.002)
    now = time.monotonic()
    if now - last > 0.05:
        last = now
        print("DURABLE", rec.stats["steps_durable"], now, flush=True)
"""


def test_sigkill_keeps_every_durable_step_and_they_replay_exactly(tmp_path: Path) -> None:
    from snamd.core import Core

    path = tmp_path / "flight.mcap"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH",
                                                                                  "")]))
    with open(tmp_path / "child.err", "w+") as err:
        child = subprocess.Popen([sys.executable, "-c", _CHILD, str(path)], stdout=subprocess.PIPE,
                                 stderr=err, text=True, cwd=REPO, env=env)
        lines: queue.Queue[str | None] = queue.Queue()

        def pump() -> None:
            assert child.stdout is not None
            for line in child.stdout:
                lines.put(line)
            lines.put(None)

        threading.Thread(target=pump, daemon=True).start()
        durable: list[tuple[int, float]] = []

        def take(line: str | None) -> None:
            assert line is not None, "child exited early: " + err.read()
            word, *rest = line.split()
            if word == "DURABLE":
                durable.append((int(rest[0]), float(rest[1])))

        try:
            first = lines.get(timeout=60)
            assert first is not None and first.startswith("READY"), err.read()
            ready = time.monotonic()
            give_up = ready + 60.0
            while True:
                now = time.monotonic()
                if now >= ready + 1.5 and any(n > 0 and t < now - 1.1 for n, t in durable):
                    break
                assert now < give_up, "child never made a step durable"
                with contextlib.suppress(queue.Empty):
                    take(lines.get(timeout=0.01))
            os.kill(child.pid, signal.SIGKILL)
            killed_at = time.monotonic()
        finally:
            if child.poll() is None:
                child.kill()
            child.wait(timeout=30)
        while True:
            try:
                line = lines.get(timeout=10)
            except queue.Empty:
                break
            if line is None:
                break
            take(line)
    assert child.returncode == -signal.SIGKILL
    old = max(n for n, t in durable if t < killed_at - 1.0)
    r = read_recording(path)
    assert r.truncated and old > 0
    assert len(r.steps) >= max(n for n, _ in durable) >= old
    assert [s.seq for s in r.steps] == list(range(1, len(r.steps) + 1))
    core = Core(r.config())                    # and they are the flight's steps, exactly
    for s in r.steps:
        assert key(core.step(s.t_s, s.odom, s.arms, s.armed)) == key(s.output)


# -- limits and failures ---------------------------------------------------------------


def test_size_limit_ends_the_recording_with_an_event_and_keeps_it_valid(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = tmp_path / "flight.mcap"
    limit = 96 * 1024
    clock = FakeClock()
    rec = FlightRecorder(path, CFG, source="sim", threaded=False, clock=clock, max_bytes=limit)
    with caplog.at_level(logging.WARNING, logger="snamd.recorder"):
        for i in range(3000):
            t, odom, arms, out = make_step(i)
            out.new_map_points = np.random.default_rng(i).uniform(-5, 5, (5, 3))  # incompressible
            rec.record_step(t, odom, arms, True, out)
            clock.t += 0.05
    st = rec.stats
    assert st["truncated"] and st["not_recorded"] > 0 and st["error"] is None
    assert st["steps"] + st["not_recorded"] == 3000
    rec.close()
    assert path.stat().st_size <= limit
    assert path.stat().st_size > limit * 0.6          # it used most of what it was given
    msgs = [r.getMessage() for r in caplog.records if "size limit" in r.getMessage()]
    assert len(msgs) == 1 and "\n" not in msgs[0]
    assert [e for e in rec.drain_events() if "size limit" in e]
    r = read_recording(path)
    assert not r.truncated and r.size_limited and len(r.steps) == st["steps"]
    assert r.events[-1].text == f"recording truncated: size limit {limit} reached"
    assert r.events[-1].kind == "recorder"


def _enospc() -> OSError:
    return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


class _OsProxy:
    """The real os module, with chosen functions replaced."""

    def __getattr__(self, name: str) -> object:
        return getattr(os, name)


@pytest.mark.parametrize("fault", ["short-write", "write", "fsync", "footer"])
def test_disk_full_stops_recording_keeps_the_file_valid_and_reports_once(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture,
        fault: str) -> None:
    path = tmp_path / "flight.mcap"
    clock = FakeClock()
    rec = FlightRecorder(path, CFG, source="daemon", threaded=False, clock=clock)
    for i in range(10):
        rec.record_step(*make_step(i)[:3], True, make_step(i)[3])
    clock.t += 1.0
    rec.record_event(0.3, "mode", "flush me")    # commits the first 10 steps
    assert rec.stats["steps_durable"] == 10
    good_size = path.stat().st_size
    armed = [True]
    proxy = _OsProxy()

    def pwrite(fd: int, data: bytes, offset: int) -> int:
        if fault == "footer" and not bytes(data).endswith(b"\x89MCAP0\r\n"):
            return os.pwrite(fd, data, offset)      # only the summary and footer fail
        if armed[0] and fault in ("short-write", "write", "footer"):
            if fault == "short-write" and len(data) > 10:   # part lands, then the disk is full
                return os.pwrite(fd, bytes(data)[: len(data) // 2], offset)
            armed[0] = False
            raise _enospc()
        return os.pwrite(fd, data, offset)

    def fsync(fd: int) -> None:
        if armed[0] and fault == "fsync":
            armed[0] = False
            raise _enospc()
        os.fsync(fd)

    proxy.pwrite = pwrite  # type: ignore[attr-defined]
    proxy.fsync = fsync  # type: ignore[attr-defined]
    with caplog.at_level(logging.WARNING, logger="snamd.recorder"):
        if fault != "footer":
            monkeypatch.setattr(recorder_mod, "os", proxy)
        for i in range(10, 40):                     # never raises into the caller
            rec.record_step(*make_step(i)[:3], True, make_step(i)[3])
            clock.t += 0.2
        if fault == "footer":
            monkeypatch.setattr(recorder_mod, "os", proxy)
        rec.close()
    monkeypatch.undo()
    st = rec.stats
    assert st["error"] is not None and "ENOSPC" in st["error"]
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and "ENOSPC" in errors[0] and str(path) in errors[0]
    assert "\n" not in errors[0]
    assert len(rec.drain_events()) == 1 and rec.drain_events() == []
    assert path.stat().st_size >= good_size
    r = read_recording(path)
    assert r.truncated                               # no footer: valid up to the last chunk
    assert len(r.steps) == st["steps_durable"] >= 10
    if fault != "footer":
        assert st["not_recorded"] > 0 and len(r.steps) < 40
    else:                                            # the last chunk went in before the footer
        assert len(r.steps) == 40
    for s in r.steps:
        i = s.seq - 1
        assert key(s.output) == key(make_step(i)[3])


def test_queue_overflow_drops_and_counts_without_blocking(tmp_path: Path) -> None:
    path = tmp_path / "flight.mcap"
    rec = FlightRecorder(path, CFG, source="daemon", threaded=True, queue_size=3)
    gate = threading.Event()
    busy = threading.Event()
    real = rec._process

    def slow(item: tuple, dropped_before: int = 0) -> None:   # a stalled disk behind it
        busy.set()
        assert gate.wait(60)
        real(item, dropped_before)

    rec._process = slow  # type: ignore[method-assign]
    rec.record_step(*make_step(0)[:3], True, make_step(0)[3])
    assert busy.wait(60)                          # the writer holds step 0
    for i in range(1, 11):
        rec.record_step(*make_step(i)[:3], True, make_step(i)[3])
    assert rec.stats["dropped"] == 7              # 3 queued, 7 dropped, none blocked
    assert any("queue full" in e for e in rec.drain_events())
    gate.set()
    rec._process = real  # type: ignore[method-assign]
    give_up = time.monotonic() + 60
    while rec.stats["steps"] < 4:                 # the writer catches up
        assert time.monotonic() < give_up
        time.sleep(0.01)
    for i in range(11, 13):
        rec.record_step(*make_step(i)[:3], True, make_step(i)[3])
    rec.close()
    r = read_recording(path)
    assert not r.exact and r.dropped == 7
    assert [s.output.yaw_rate_filtered_rad_s for s in r.steps] == \
        [make_step(i)[3].yaw_rate_filtered_rad_s for i in (0, 1, 2, 3, 11, 12)]
    drop_ev = [e for e in r.events if e.kind == "recorder"]
    assert len(drop_ev) == 1 and drop_ev[0].text.startswith("7 records dropped")
    gap = r.records.index(drop_ev[0])           # marked where the gap is: before step 11
    assert isinstance(r.records[gap - 1], StepRecord) and r.records[gap - 1].seq == 4
    assert r.records[gap + 1].output.yaw_rate_filtered_rad_s == \
        make_step(11)[3].yaw_rate_filtered_rad_s


def test_drops_just_before_close_are_marked_at_the_end(tmp_path: Path) -> None:
    path = tmp_path / "flight.mcap"
    rec = FlightRecorder(path, CFG, source="daemon", threaded=True, queue_size=1)
    gate, busy = threading.Event(), threading.Event()
    real = rec._process

    def slow(item: tuple, dropped_before: int = 0) -> None:
        busy.set()
        assert gate.wait(60)
        real(item, dropped_before)

    rec._process = slow  # type: ignore[method-assign]
    rec.record_step(*make_step(0)[:3], True, make_step(0)[3])
    assert busy.wait(60)
    for i in range(1, 4):
        rec.record_step(*make_step(i)[:3], True, make_step(i)[3])
    gate.set()
    rec.close()
    r = read_recording(path)
    assert len(r.steps) == 2 and r.dropped == 2 == rec.stats["dropped"]
    assert isinstance(r.records[-1], EventRecord) and "2 records dropped" in r.records[-1].text


def test_threaded_recorder_writes_everything_in_order(tmp_path: Path) -> None:
    path = tmp_path / "flight.mcap"
    rec = FlightRecorder(path, CFG, source="daemon", threaded=True, flush_interval_s=0.05)
    for i in range(200):
        rec.record_step(*make_step(i)[:3], True, make_step(i)[3])
        if i == 100:
            rec.record_stop(make_step(i)[0], EndReason.STOPPED)
    rec.close()
    rec.record_step(*make_step(0)[:3], True, make_step(0)[3])    # after close: ignored
    assert rec.stats["not_recorded"] == 1 and rec.stats["dropped"] == 0
    r = read_recording(path)
    assert len(r.steps) == 200 and isinstance(r.records[101], StopRecord)
    assert all(key(s.output) == key(make_step(i)[3]) for i, s in enumerate(r.steps))


def test_unencodable_value_is_skipped_and_reported(tmp_path: Path) -> None:
    path = tmp_path / "flight.mcap"
    rec = FlightRecorder(path, CFG, source="daemon", threaded=False)
    t, odom, arms, out = make_step(1)
    bad = Odometry(t, (object(), 0.0, 0.0), (0.0,) * 3, (1.0, 0, 0, 0), 0.0)  # type: ignore
    rec.record_step(t, bad, arms, True, out)
    rec.record_flush(t, np.zeros((2, 2)))         # not (N, 3): refused in the caller's thread
    rec.record_step(t, odom, arms, True, out)
    rec.close()
    assert rec.stats["bad_records"] == 2 and rec.stats["error"] is None
    assert len(rec.drain_events()) == 1            # reported once
    r = read_recording(path)
    assert len(r.steps) == 1 and len(r.records) == 1


def test_meta_values_json_cannot_hold_are_written_as_text(tmp_path: Path) -> None:
    path = tmp_path / "flight.mcap"
    FlightRecorder(path, CFG, source="daemon", threaded=False,
                   meta={"folder": tmp_path, "scale": math.inf}).close()
    meta = read_recording(path).meta
    assert meta["folder"] == str(tmp_path) and meta["scale"] == "inf"


def test_constructor_errors_are_one_line(tmp_path: Path) -> None:
    with pytest.raises(RecorderError) as e:
        FlightRecorder(tmp_path / "nope" / "f.mcap", CFG, source="sim")
    assert "does not exist" in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(ValueError, match="max_bytes"):
        FlightRecorder(tmp_path / "f.mcap", CFG, source="sim", max_bytes=1000)
    with pytest.raises(ValueError, match="flush_interval_s"):
        FlightRecorder(tmp_path / "f.mcap", CFG, source="sim", flush_interval_s=0)
    assert list(tmp_path.iterdir()) == []          # no temporary file left behind


# -- malformed files --------------------------------------------------------------------


def _raw_mcap(path: Path, profile: str, channels: list[tuple[str, str, bytes]]) -> None:
    with path.open("wb") as f:
        w = Writer(f)
        w.start(profile=profile)
        for topic, schema_name, data in channels:
            sid = w.register_schema(schema_name, "jsonschema", b"{}")
            cid = w.register_channel(topic, "json", sid)
            w.add_message(cid, log_time=0, data=data, publish_time=0)
        w.finish()


META_OK = json.dumps({"format": "snamd-flight-recording", "format_version": 1,
                      "config": {}, "source": "sim"}).encode()


@pytest.mark.parametrize(("case", "why"), [
    ("missing", "cannot read"),
    ("empty", "not an MCAP file"),
    ("text", "not an MCAP file"),
    ("ros2", "MCAP profile 'ros2'"),
    ("schema", "expected 'snamd.Step'"),
    ("format", "meta format"),
    ("version", "format version 99"),
    ("json", "/snamd/step is malformed"),
    ("step-before-meta", "before the meta record"),
    ("no-meta", "no /snamd/meta"),
])
def test_malformed_recordings_are_one_line_errors(tmp_path: Path, case: str, why: str) -> None:
    p = tmp_path / f"{case}.mcap"
    step = ("/snamd/step", "snamd.Step", b'{"seq": 1}')
    meta = ("/snamd/meta", "snamd.Meta", META_OK)
    if case == "empty":
        p.write_bytes(b"")
    elif case == "text":
        p.write_text("ply\nformat ascii 1.0\n")
    elif case == "ros2":
        _raw_mcap(p, "ros2", [meta])
    elif case == "schema":
        _raw_mcap(p, "snamd", [meta, ("/snamd/step", "geometry_msgs/Pose", b"{}")])
    elif case == "format":
        _raw_mcap(p, "snamd", [("/snamd/meta", "snamd.Meta", b'{"format": "other"}')])
    elif case == "version":
        _raw_mcap(p, "snamd", [("/snamd/meta", "snamd.Meta", META_OK.replace(
            b'"format_version": 1', b'"format_version": 99'))])
    elif case == "json":
        _raw_mcap(p, "snamd", [meta, step])
    elif case == "step-before-meta":
        _raw_mcap(p, "snamd", [step, meta])
    elif case == "no-meta":
        _raw_mcap(p, "snamd", [])
    with pytest.raises(RecordingError) as e:
        read_recording(p)
    msg = str(e.value)
    assert str(p) in msg and why in msg and "\n" not in msg


def test_step_record_type_is_what_replay_needs(tmp_path: Path) -> None:
    path = tmp_path / "flight.mcap"
    record_n(path, 3).close()
    s = read_recording(path).steps[0]
    assert isinstance(s, StepRecord) and isinstance(s.odom, Odometry)
    assert isinstance(s.odom.pos_enu_m, tuple) and isinstance(s.output.new_map_points, np.ndarray)
