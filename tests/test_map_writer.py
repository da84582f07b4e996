"""PlyMapWriter: the file is a valid PLY, readable by Open3D, at every instant of a flight."""

from __future__ import annotations

import contextlib
import errno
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

from snamd import map_writer
from snamd.map_writer import MapWriteError, PlyMapWriter, read_ply_points

o3d = pytest.importorskip("open3d")

REPO = Path(__file__).resolve().parents[1]
TOL_M = 1e-5
FORMATS = [pytest.param(False, id="ascii"), pytest.param(True, id="binary")]


class FakeClock:
    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def never() -> float:
    """A clock that never advances: only explicit flush() calls write."""
    return 0.0


def o3d_points(path: Path, capfd: pytest.CaptureFixture[str]) -> np.ndarray:
    """Read with Open3D and fail on any reader complaint: a short file reads as zero-filled
    points plus a printed warning, so the returned array alone does not prove validity."""
    capfd.readouterr()
    pts = np.asarray(o3d.io.read_point_cloud(str(path), format="ply").points)
    out = capfd.readouterr()
    log = out.out + out.err
    if len(pts) == 0:
        # The legacy reader warns about every empty cloud; anything else is a real failure.
        log = log.replace("Read PLY failed: number of vertex <= 0.", "")
    assert "RPly" not in log and "failed" not in log, log
    return pts


def random_points(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-50.0, 50.0, size=(n, 3))


# -- Open3D's tolerance: the assumption the whole design rests on ------------------------------


def _hand_made(binary: bool, declared: int, pts: np.ndarray, tail: bytes) -> bytes:
    fmt = "binary_little_endian" if binary else "ascii"
    header = (f"ply\nformat {fmt} 1.0\nelement vertex {declared:010d}\n"
              "property double x\nproperty double y\nproperty double z\nend_header\n").encode()
    body = (pts.astype("<f8").tobytes() if binary
            else b"".join(b"%.5f %.5f %.5f\n" % tuple(r) for r in pts))
    return header + body + tail


@pytest.mark.parametrize(
    ("binary", "tail"),
    [
        pytest.param(False, b"1.23456 -7.8", id="ascii-partial-line"),
        pytest.param(False, b"1.00000 2.00000 3.00000\n4.0", id="ascii-extra-lines"),
        pytest.param(False, b"\0" * 7, id="ascii-nul-bytes"),
        pytest.param(True, b"\x01" * 13, id="binary-partial-record"),
        pytest.param(True, b"\0" * 48, id="binary-extra-records"),
    ],
)
def test_open3d_ignores_bytes_after_declared_count(
    tmp_path: Path, capfd: pytest.CaptureFixture[str], binary: bool, tail: bytes
) -> None:
    pts = random_points(89)  # 89: a zero-padded count must not be read as octal
    path = tmp_path / "m.ply"
    path.write_bytes(_hand_made(binary, 89, pts, tail))
    np.testing.assert_allclose(o3d_points(path, capfd), pts, atol=TOL_M)
    np.testing.assert_allclose(read_ply_points(path), pts, atol=TOL_M)


# -- round trips ----------------------------------------------------------------------------


@pytest.mark.parametrize("binary", FORMATS)
def test_round_trip(tmp_path: Path, capfd: pytest.CaptureFixture[str], binary: bool) -> None:
    pts = random_points(1000)
    pts[0] = [-0.0, 0.0, 1e-5]
    path = tmp_path / "map.ply"
    with PlyMapWriter(path, binary=binary, clock=never) as w:
        w.add_points(pts[:400])
        w.add_points(pts[400:])
        assert w.path == path
    assert w.points_written == 1000 and w.points_pending == 0

    lines = path.read_bytes().split(b"\n", 4)
    assert lines[0] == b"ply"
    assert lines[1] == (b"format binary_little_endian 1.0" if binary else b"format ascii 1.0")
    assert b"element vertex 0000001000\n" in path.read_bytes()[:512]

    mine = read_ply_points(path)
    assert mine.shape == (1000, 3) and mine.dtype == np.float64
    if binary:
        np.testing.assert_array_equal(mine, pts)  # float64 on disk: lossless
    else:
        np.testing.assert_allclose(mine, pts, atol=TOL_M)
    np.testing.assert_allclose(o3d_points(path, capfd), pts, atol=TOL_M)


@pytest.mark.parametrize("binary", FORMATS)
def test_empty_file_is_readable(
    tmp_path: Path, capfd: pytest.CaptureFixture[str], binary: bool
) -> None:
    path = tmp_path / "empty.ply"
    w = PlyMapWriter(path, binary=binary, clock=never)
    # Readable from the moment the constructor returns, not only after close.
    assert o3d_points(path, capfd).shape == (0, 3)
    w.close()
    assert read_ply_points(path).shape == (0, 3)
    assert o3d_points(path, capfd).shape == (0, 3)
    tensor = o3d.t.io.read_point_cloud(str(path))
    assert "failed" not in capfd.readouterr().out
    assert len(tensor.point.positions) == 0
    assert [p.name for p in tmp_path.iterdir()] == ["empty.ply"]  # no stray temp file


# -- the count patch --------------------------------------------------------------------------


@pytest.mark.parametrize("binary", FORMATS)
def test_each_flush_commits_exactly_the_flushed_points(
    tmp_path: Path, capfd: pytest.CaptureFixture[str], binary: bool
) -> None:
    pts = random_points(300, seed=1)
    path = tmp_path / "map.ply"
    w = PlyMapWriter(path, binary=binary, clock=never)
    done = 0
    for size in (1, 7, 50, 2, 240):
        w.add_points(pts[done:done + size])
        # Accepted but not flushed: the file still holds only the previous flushes.
        assert w.points_pending == size
        assert len(read_ply_points(path)) == done
        assert w.flush() == size
        done += size
        assert w.points_written == done and w.points_pending == 0
        np.testing.assert_allclose(read_ply_points(path), pts[:done], atol=TOL_M)
        np.testing.assert_allclose(o3d_points(path, capfd), pts[:done], atol=TOL_M)
    assert w.flush() == 0  # nothing pending: no write
    w.close()


def test_flush_interval_with_fake_clock(tmp_path: Path) -> None:
    clock = FakeClock(100.0)
    path = tmp_path / "map.ply"
    w = PlyMapWriter(path, flush_interval_s=1.0, clock=clock)
    pts = random_points(30, seed=2)

    clock.t = 100.5
    w.add_points(pts[:10])
    clock.t = 100.999
    assert w.maybe_flush() == 0
    w.add_points(pts[10:20])
    assert (w.points_written, w.points_pending, len(read_ply_points(path))) == (0, 20, 0)

    clock.t = 101.0  # one interval after construction: add_points flushes by itself
    w.add_points(pts[20:25])
    assert (w.points_written, w.points_pending, len(read_ply_points(path))) == (25, 0, 25)

    clock.t = 101.9
    w.add_points(pts[25:])
    assert w.maybe_flush() == 0 and w.points_pending == 5
    clock.t = 102.0
    assert w.maybe_flush() == 5
    np.testing.assert_allclose(read_ply_points(path), pts, atol=TOL_M)
    w.close()


def test_flush_interval_must_be_positive(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="flush_interval_s"):
        PlyMapWriter(tmp_path / "m.ply", flush_interval_s=0.0)


# -- crashes --------------------------------------------------------------------------------


class _OsProxy:
    """Stands in for ``os`` inside map_writer only; tests override single calls."""

    def __getattr__(self, name: str) -> object:
        return getattr(os, name)


@pytest.mark.parametrize("binary", FORMATS)
def test_a_kill_at_any_syscall_or_mid_write_leaves_a_readable_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str],
    binary: bool,
) -> None:
    """Reconstruct the file as a kill would leave it before every pwrite/fsync and part-way
    through every data write, and read each state with both readers."""
    path = tmp_path / "map.ply"
    w = PlyMapWriter(path, binary=binary, clock=never)
    states: list[bytes] = []
    proxy = _OsProxy()

    def pwrite(fd: int, data: bytes, offset: int) -> int:
        before = path.read_bytes()
        states.append(before)
        data = bytes(data)
        for cut in (1, len(data) // 2, len(data) - 1):  # torn appends, not the 10-digit patch
            if len(data) > 10 and 0 < cut < len(data):
                states.append(before[:offset] + data[:cut] + before[offset + cut:])
        return os.pwrite(fd, data, offset)

    def fsync(fd: int) -> None:
        states.append(path.read_bytes())
        os.fsync(fd)

    proxy.pwrite = pwrite  # type: ignore[attr-defined]
    proxy.fsync = fsync  # type: ignore[attr-defined]
    monkeypatch.setattr(map_writer, "os", proxy)

    pts = random_points(60, seed=3)
    committed = [0]
    for lo, hi in ((0, 1), (1, 25), (25, 60)):
        w.add_points(pts[lo:hi])
        w.flush()
        committed.append(hi)
    states.append(path.read_bytes())
    monkeypatch.undo()
    w.close()

    snap = tmp_path / "snapshot.ply"
    seen = set()
    for state in states:
        snap.write_bytes(state)
        got = read_ply_points(snap)
        assert len(got) in committed
        np.testing.assert_allclose(got, pts[:len(got)], atol=TOL_M)
        np.testing.assert_allclose(o3d_points(snap, capfd), pts[:len(got)], atol=TOL_M)
        seen.add(len(got))
    assert seen == set(committed)
    assert len(states) > 20


_POINTS_FN = """
def stream_points(idx):
    i = np.asarray(idx, dtype=np.float64)
    return np.stack([i * 0.001, 0.5 - i * 0.0007, (i % 1000) * 0.003], axis=1)
"""

_CHILD = """
import sys, time
import numpy as np
from snamd.map_writer import PlyMapWriter
""" + _POINTS_FN + """
RATE = 5000.0  # points per second, paced against the real clock
w = PlyMapWriter(sys.argv[1], binary=sys.argv[2] == "1", flush_interval_s=1.0)
t0 = time.monotonic()
print("READY", t0, flush=True)
sent = 0
while True:
    due = int((time.monotonic() - t0) * RATE)
    if due > sent:
        before = w.points_written
        w.add_points(stream_points(np.arange(sent, due)))
        sent = due
        if w.points_written != before:
            print("DURABLE", w.points_written, time.monotonic(), flush=True)
    time.sleep(0.001)
"""


@pytest.mark.parametrize("binary", FORMATS)
def test_sigkill_mid_stream_keeps_every_flushed_point(
    tmp_path: Path, capfd: pytest.CaptureFixture[str], binary: bool
) -> None:
    namespace: dict[str, object] = {"np": np}
    exec(_POINTS_FN, namespace)
    stream_points = namespace["stream_points"]

    path = tmp_path / "map.ply"
    pythonpath = os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])
    env = dict(os.environ, PYTHONPATH=pythonpath)
    with open(tmp_path / "child.err", "w+") as err:
        child = subprocess.Popen(
            [sys.executable, "-c", _CHILD, str(path), "1" if binary else "0"],
            stdout=subprocess.PIPE, stderr=err, text=True, cwd=REPO, env=env,
        )
        lines: queue.Queue[str | None] = queue.Queue()

        def pump() -> None:
            assert child.stdout is not None
            for line in child.stdout:
                lines.put(line)
            lines.put(None)

        reader = threading.Thread(target=pump, daemon=True)
        reader.start()
        durable: list[tuple[int, float]] = []  # (points durable, child's monotonic time)

        def take(line: str | None) -> None:
            assert line is not None, "child exited early: " + err.read()
            word, *rest = line.split()
            if word == "DURABLE":
                durable.append((int(rest[0]), float(rest[1])))

        try:
            first = lines.get(timeout=60)
            assert first is not None and first.startswith("READY"), err.read()
            ready = time.monotonic()
            # ~2.5 s, but never before a flush is more than a second old (slow CI machines).
            give_up = ready + 30.0
            while True:
                now = time.monotonic()
                if now >= ready + 2.5 and any(t < now - 1.1 for _, t in durable):
                    break
                assert now < give_up, "child never flushed"
                with contextlib.suppress(queue.Empty):
                    take(lines.get(timeout=0.01))
            os.kill(child.pid, signal.SIGKILL)
            killed_at = time.monotonic()
        finally:
            if child.poll() is None:
                child.kill()
            child.wait(timeout=30)
        reader.join(timeout=30)
        while (line := lines.get_nowait()) is not None:  # lines printed before the kill
            take(line)

    assert child.returncode == -signal.SIGKILL
    old = max(n for n, t in durable if t < killed_at - 1.0)  # CLOCK_MONOTONIC is system-wide
    reported = max(n for n, _ in durable)
    got = o3d_points(path, capfd)
    n = len(got)
    assert old > 0 and n >= reported >= old
    expected = stream_points(np.arange(n))  # exactly the first n points sent, in order
    np.testing.assert_allclose(got, expected, atol=TOL_M)
    np.testing.assert_allclose(read_ply_points(path), expected, atol=TOL_M)


# -- write errors ---------------------------------------------------------------------------


def _enospc() -> OSError:
    return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


@pytest.mark.parametrize("binary", FORMATS)
@pytest.mark.parametrize("fault", ["data-write", "data-fsync", "count-write", "count-fsync"])
def test_disk_full_keeps_points_and_the_file_valid(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str],
    binary: bool, fault: str,
) -> None:
    path = tmp_path / "map.ply"
    w = PlyMapWriter(path, binary=binary, clock=never)
    pts = random_points(100, seed=4)
    w.add_points(pts[:40])
    w.flush()
    size_before = path.stat().st_size

    proxy = _OsProxy()
    calls = {"pwrite": 0, "fsync": 0}
    armed = [True]

    def pwrite(fd: int, data: bytes, offset: int) -> int:
        calls["pwrite"] += 1
        if armed[0] and fault == "data-write" and offset >= size_before:
            if calls["pwrite"] == 1:  # the disk fills part-way: a short write, then ENOSPC
                return os.pwrite(fd, bytes(data)[: len(data) // 2], offset)
            armed[0] = False
            raise _enospc()
        if armed[0] and fault == "count-write" and offset < size_before:
            armed[0] = False
            raise _enospc()
        return os.pwrite(fd, data, offset)

    def fsync(fd: int) -> None:
        calls["fsync"] += 1
        wanted = {"data-fsync": 1, "count-fsync": 2}.get(fault)
        if armed[0] and calls["fsync"] == wanted:
            armed[0] = False
            raise _enospc() if fault == "data-fsync" else OSError(errno.EIO, "I/O error")
        os.fsync(fd)

    proxy.pwrite = pwrite  # type: ignore[attr-defined]
    proxy.fsync = fsync  # type: ignore[attr-defined]
    monkeypatch.setattr(map_writer, "os", proxy)

    w.add_points(pts[40:70])
    with pytest.raises(MapWriteError) as info:
        w.flush()
    e = info.value
    assert isinstance(e, OSError)
    assert e.errno == (errno.EIO if fault == "count-fsync" else errno.ENOSPC)
    msg = str(e)
    assert "\n" not in msg and str(path) in msg and "30 points kept pending" in msg
    assert w.last_error is e
    assert (w.points_written, w.points_pending) == (40, 30)

    # Valid up to the last patched count. A failed fsync after the patch (count-fsync) may
    # already show the new count, whose data was fsynced before: also valid.
    on_disk = read_ply_points(path)
    allowed = (40, 70) if fault == "count-fsync" else (40,)
    assert len(on_disk) in allowed
    np.testing.assert_allclose(on_disk, pts[:len(on_disk)], atol=TOL_M)
    np.testing.assert_allclose(o3d_points(path, capfd), pts[:len(on_disk)], atol=TOL_M)

    # The disk has room again: the next flush writes the kept and the new points.
    w.add_points(pts[70:])
    assert w.flush() == 60
    assert (w.points_written, w.points_pending, w.last_error) == (100, 0, None)
    np.testing.assert_allclose(read_ply_points(path), pts, atol=TOL_M)
    np.testing.assert_allclose(o3d_points(path, capfd), pts, atol=TOL_M)
    if binary:  # nothing left behind by the failed attempt
        assert path.stat().st_size == size_before + 60 * 24
    monkeypatch.undo()
    w.close()


def test_failed_retry_after_a_possibly_landed_count_patch_keeps_the_file_valid(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str]
) -> None:
    """fsync fails after the count patch (file may already show the new count), then the
    retry's data write fails too: tidying the tail must not cut points that count covers."""
    path = tmp_path / "map.ply"
    w = PlyMapWriter(path, binary=True, clock=never)
    pts = random_points(30, seed=5)
    w.add_points(pts[:10])
    w.flush()
    faults = iter([("fsync", 2), ("pwrite", 1)])  # (call, nth call of that kind) per flush
    fault = next(faults)
    counts = {"pwrite": 0, "fsync": 0}
    proxy = _OsProxy()

    def hit(kind: str) -> bool:
        nonlocal fault
        counts[kind] += 1
        if fault is not None and fault == (kind, counts[kind]):
            fault = next(faults, None)
            counts.update(pwrite=0, fsync=0)
            return True
        return False

    def pwrite(fd: int, data: bytes, offset: int) -> int:
        if hit("pwrite"):
            raise _enospc()
        return os.pwrite(fd, data, offset)

    def fsync(fd: int) -> None:
        if hit("fsync"):
            raise OSError(errno.EIO, "I/O error")
        os.fsync(fd)

    proxy.pwrite = pwrite  # type: ignore[attr-defined]
    proxy.fsync = fsync  # type: ignore[attr-defined]
    monkeypatch.setattr(map_writer, "os", proxy)

    w.add_points(pts[10:20])
    with pytest.raises(MapWriteError):
        w.flush()
    assert len(read_ply_points(path)) == 20  # the patch landed in the page cache
    w.add_points(pts[20:])
    assert w.flush() == 0  # same episode: not raised again
    np.testing.assert_allclose(read_ply_points(path), pts[:20], atol=TOL_M)
    np.testing.assert_allclose(o3d_points(path, capfd), pts[:20], atol=TOL_M)
    assert w.flush() == 20
    np.testing.assert_allclose(read_ply_points(path), pts, atol=TOL_M)
    assert path.stat().st_size == len(map_writer._header(True)) + 30 * 24
    monkeypatch.undo()
    w.close()


def test_error_is_raised_once_per_failure_episode(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    clock = FakeClock()
    path = tmp_path / "map.ply"
    w = PlyMapWriter(path, clock=clock)
    disk_full = [True]
    proxy = _OsProxy()

    def fsync(fd: int) -> None:
        if disk_full[0]:
            raise _enospc()
        os.fsync(fd)

    proxy.fsync = fsync  # type: ignore[attr-defined]
    monkeypatch.setattr(map_writer, "os", proxy)

    w.add_points(random_points(5))
    clock.t = 1.0
    with pytest.raises(MapWriteError):
        w.maybe_flush()
    for k in range(2, 6):  # still full: retried every interval, silently, nothing lost
        w.add_points(random_points(5, seed=k))
        clock.t = float(k)
        assert w.maybe_flush() == 0
        assert w.last_error is not None and w.points_pending == 5 * k
    assert w.flush() == 0

    disk_full[0] = False
    assert w.flush() == 25 and w.last_error is None
    disk_full[0] = True  # a new episode is reported again
    w.add_points(random_points(1))
    with pytest.raises(MapWriteError):
        w.flush()
    disk_full[0] = False
    w.close()
    assert len(read_ply_points(path)) == 26


def test_close_reports_points_it_could_not_write(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "map.ply"
    w = PlyMapWriter(path, clock=never)
    w.add_points(random_points(3))
    w.flush()
    proxy = _OsProxy()

    def fsync(fd: int) -> None:
        raise _enospc()

    proxy.fsync = fsync  # type: ignore[attr-defined]
    monkeypatch.setattr(map_writer, "os", proxy)
    w.add_points(random_points(4, seed=1))
    with pytest.raises(MapWriteError):
        w.flush()
    with pytest.raises(MapWriteError, match="closed with 4 points unwritten"):
        w.close()
    monkeypatch.undo()
    assert w.closed
    w.close()  # idempotent
    assert len(read_ply_points(path)) == 3


def test_missing_directory_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "no" / "such" / "map.ply"
    with pytest.raises(MapWriteError, match="does not exist") as info:
        PlyMapWriter(path)
    assert info.value.errno == errno.ENOENT
    assert str(path.parent) in str(info.value)


def test_existing_file_is_replaced_by_a_fresh_map(tmp_path: Path) -> None:
    path = tmp_path / "map.ply"
    path.write_bytes(b"old flight")
    with PlyMapWriter(path, clock=never) as w:
        w.add_points(random_points(2))
    assert len(read_ply_points(path)) == 2


# -- input validation -----------------------------------------------------------------------


def test_non_finite_rows_are_dropped_and_counted(tmp_path: Path) -> None:
    path = tmp_path / "map.ply"
    pts = random_points(6)
    pts[1, 0] = np.nan
    pts[3, 2] = np.inf
    pts[4, 1] = -np.inf
    with PlyMapWriter(path, clock=never) as w:
        assert w.add_points(pts) == 3
        assert (w.points_dropped, w.points_pending) == (3, 3)
    np.testing.assert_allclose(read_ply_points(path), pts[[0, 2, 5]], atol=TOL_M)


@pytest.mark.parametrize(
    "bad",
    [np.zeros(3), np.zeros((4, 2)), np.zeros((2, 4)), np.zeros((2, 3, 1)),
     np.array([["a", "b", "c"]]), np.zeros((1, 3), dtype=complex)],
    ids=["1d", "n-by-2", "n-by-4", "3d", "strings", "complex"],
)
def test_wrong_shapes_and_types_are_rejected(tmp_path: Path, bad: np.ndarray) -> None:
    with PlyMapWriter(tmp_path / "map.ply", clock=never) as w:
        with pytest.raises(ValueError):
            w.add_points(bad)
        assert w.add_points(np.zeros((0, 3))) == 0  # empty batches are fine
        assert w.add_points([[1, 2, 3]]) == 1       # so are integer lists
        assert w.points_pending == 1


def test_writer_refuses_points_after_close(tmp_path: Path) -> None:
    w = PlyMapWriter(tmp_path / "map.ply", clock=never)
    w.close()
    with pytest.raises(ValueError, match="closed"):
        w.add_points(np.zeros((1, 3)))


def test_reader_rejects_a_file_shorter_than_its_count(tmp_path: Path) -> None:
    path = tmp_path / "short.ply"
    for binary in (False, True):
        path.write_bytes(_hand_made(binary, 5, random_points(4), b""))
        with pytest.raises(ValueError, match="holds fewer"):
            read_ply_points(path)
