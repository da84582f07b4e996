"""Crash-safe streaming of map points to a PLY file that is readable at every instant.

The map is the product of a flight, and flights end in crashes, brown-outs and SIGKILLs, so
the file on disk must always be a valid PLY holding every point that was reported durable.

Layout: a header with a fixed-width, zero-padded vertex count (``element vertex 0000000042``),
then the points, appended. A flush (1) writes the new points after the last committed point,
(2) fsyncs, (3) overwrites the 10 count digits in place, (4) fsyncs again. A kill at any
instant therefore leaves either the old count with some unfinished bytes after its points, or
the new count with all of its points already on disk. The header itself is written to a
temporary file, fsynced and renamed over ``path``, so the path never shows a partial header.

Measured with Open3D 0.20 (RPly, the same parser CloudCompare uses), see the tests:

* Data after the declared count is ignored, for ASCII and binary: extra complete lines, a
  partial last line or number, NUL bytes, a partial binary record. Exactly the declared points
  come back, so trailing bytes from an interrupted append are harmless; no other scheme needed.
* A count larger than the data makes ``o3d.io.read_point_cloud`` print "Read PLY failed" yet
  return a cloud of the declared size with the missing points zero-filled: silent garbage to a
  caller that does not watch stdout. Hence data is fsynced *before* the count is patched.
* Zero-padded counts parse as decimal (``0000000089`` is 89, not octal).
* A count of 0 is read as an empty cloud; the legacy reader warns "number of vertex <= 0"
  (it treats every empty cloud so), ``o3d.t.io.read_point_cloud`` reads it silently.
* A truncated header ("unable to parse header") is the one unreadable state, hence the rename.

Formats: ASCII by default (``%.5f``, 0.01 mm steps; what the thesis tools and CloudCompare
expect). Binary is ``binary_little_endian`` float64: float32 steps are already 0.12 mm beyond
1 km and the map's point rate makes the 2x size irrelevant; Open3D and CloudCompare read
``double``. Both formats declare ``double`` so no reader narrows the ASCII values to float32.

Power loss: the count patch is a 10-byte overwrite inside the first 512-byte sector, which
disks write atomically in practice; cheap SD cards may not promise even that.
"""

from __future__ import annotations

import contextlib
import errno as errno_mod
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import TracebackType

import numpy as np

__all__ = ["MapWriteError", "PlyMapWriter", "read_ply_points"]

_COUNT_DIGITS = 10
_MAX_COUNT = 10**_COUNT_DIGITS - 1
_ASCII_ROW = b"%.5f %.5f %.5f\n"
_BINARY_DTYPE = np.dtype("<f8")
_MAX_HEADER_BYTES = 65536
_PLY_TYPES = {
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


class MapWriteError(OSError):
    """Writing the map file failed; the file is still valid up to ``points_written``.

    ``errno`` is the underlying error's (e.g. ``ENOSPC``) so callers can tell disk-full apart.
    """


def _header(binary: bool) -> bytes:
    fmt = "binary_little_endian" if binary else "ascii"
    return (
        "ply\n"
        f"format {fmt} 1.0\n"
        "comment snamd map: world frame (ENU, z up), metres\n"
        "comment vertex count is patched after each fsync; bytes after it are unfinished\n"
        f"element vertex {0:0{_COUNT_DIGITS}d}\n"
        "property double x\n"
        "property double y\n"
        "property double z\n"
        "end_header\n"
    ).encode("ascii")


def fsync_dir(directory: str | os.PathLike[str]) -> None:
    """fsync a directory, so a file just created or renamed in it survives a power cut."""
    dir_fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def _pwrite_all(fd: int, data: bytes | memoryview, offset: int) -> None:
    """``os.pwrite`` until everything is written: a short write is not an error by itself."""
    view = memoryview(data)
    while view:
        n = os.pwrite(fd, view, offset)
        if n <= 0:  # pragma: no cover - POSIX raises instead of returning 0 for regular files
            raise OSError(errno_mod.EIO, "pwrite wrote nothing")
        view = view[n:]
        offset += n


class PlyMapWriter:
    """Append map points to a PLY file, making them durable at least every ``flush_interval_s``.

    ``add_points`` only buffers (and calls ``maybe_flush``), so a crash loses at most the last
    interval of points. A failed write (disk full, I/O error) keeps the points pending, leaves
    the file valid, raises ``MapWriteError`` once per failure episode and is retried at the next
    flush. Thread-safe: points may be added while another thread is inside a flush.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        binary: bool = False,
        flush_interval_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not flush_interval_s > 0:
            raise ValueError(f"flush_interval_s must be > 0, got {flush_interval_s!r}")
        self._path = Path(path)
        self._binary = binary
        self._interval = float(flush_interval_s)
        self._clock = clock
        self._lock = threading.Lock()      # guards the pending buffer and counters
        self._io_lock = threading.Lock()   # serialises flushes and close
        self._pending: list[np.ndarray] = []
        self._n_pending = 0
        self._n_dropped = 0
        self._n_written = 0
        self._error: MapWriteError | None = None
        self._error_reported = False
        self._tail_dirty = False           # a failed write may have left bytes past _data_end
        header = _header(binary)
        self._count_offset = header.index(b"element vertex ") + len(b"element vertex ")
        # One sector, so the count patch cannot be torn across sectors on power loss.
        assert self._count_offset + _COUNT_DIGITS <= 512
        self._data_end = len(header)       # end of the committed points
        self._keep_end = self._data_end    # end of the points the on-disk count may cover
        self._fd = self._create(header)
        self._closed = False
        self._last_flush = clock()

    def _create(self, header: bytes) -> int:
        """Write the header to a temp file, fsync, rename over ``path``: never a partial header."""
        directory = self._path.parent
        if not directory.is_dir():
            raise MapWriteError(
                errno_mod.ENOENT,
                f"cannot create map file {self._path}: directory {directory} does not exist",
            )
        tmp = directory / f".{self._path.name}.{os.getpid()}.tmp"
        fd = -1
        try:
            fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_TRUNC | getattr(os, "O_CLOEXEC", 0),
                         0o644)
            _pwrite_all(fd, header, 0)
            os.fsync(fd)
            os.replace(tmp, self._path)
            fsync_dir(directory)           # make the new directory entry itself durable
        except OSError as e:
            if fd >= 0:
                os.close(fd)
            tmp.unlink(missing_ok=True)
            raise MapWriteError(e.errno, f"cannot create map file {self._path}: {e.strerror or e}"
                                ) from e
        return fd

    # -- properties -------------------------------------------------------------------------

    @property
    def path(self) -> Path:
        return self._path

    @property
    def binary(self) -> bool:
        return self._binary

    @property
    def points_written(self) -> int:
        """Points durable in the file (fsynced and covered by the on-disk count)."""
        return self._n_written

    @property
    def points_pending(self) -> int:
        """Points accepted but not yet durable; lost if the process dies now."""
        return self._n_pending

    @property
    def points_dropped(self) -> int:
        """Rows rejected by ``add_points`` because they held NaN or infinity."""
        return self._n_dropped

    @property
    def last_error(self) -> MapWriteError | None:
        """The error of the current failure episode, ``None`` once a flush succeeds."""
        return self._error

    @property
    def closed(self) -> bool:
        return self._closed

    # -- API --------------------------------------------------------------------------------

    def add_points(self, points: np.ndarray) -> int:
        """Buffer an (N, 3) array of world-frame points; returns how many were kept.

        Non-finite rows are dropped (counted in ``points_dropped``): a NaN in the map breaks
        every consumer. May flush, so it can raise ``MapWriteError``; the points are pending
        by then and nothing is lost.
        """
        arr = np.asarray(points)
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {arr.shape}")
        if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
            raise ValueError(f"points must be real numbers, got dtype {arr.dtype}")
        arr = arr.astype(np.float64)       # a copy: the caller may reuse its buffer
        finite = np.isfinite(arr).all(axis=1)
        kept = arr if finite.all() else arr[finite]
        with self._lock:
            if self._closed:
                raise ValueError(f"map writer for {self._path} is closed")
            self._n_dropped += len(arr) - len(kept)
            if len(kept):
                self._pending.append(kept)
                self._n_pending += len(kept)
        self.maybe_flush()
        return len(kept)

    def maybe_flush(self) -> int:
        """Flush if ``flush_interval_s`` elapsed since the last flush; cheap otherwise.

        Skips (returns 0) if another thread is flushing right now.
        """
        if self._clock() - self._last_flush < self._interval:
            return 0
        if not self._io_lock.acquire(blocking=False):
            return 0
        try:
            if self._clock() - self._last_flush < self._interval:
                return 0
            return self._flush_locked()
        finally:
            self._io_lock.release()

    def flush(self) -> int:
        """Write, fsync and commit every pending point now; returns how many became durable.

        On an OSError raises ``MapWriteError`` the first time; while the failure persists later
        calls return 0 silently (check ``last_error``/``points_pending``), so a caller that
        logs exceptions logs a full disk once rather than once a second.
        """
        with self._io_lock:
            return self._flush_locked()

    def close(self) -> None:
        """Final flush, then release the file. Idempotent.

        Raises ``MapWriteError`` (even if already reported) if points could not be written:
        after close they are gone. Call ``flush`` until it succeeds first to avoid that.
        """
        with self._io_lock:
            if self._closed:
                return
            with contextlib.suppress(MapWriteError):  # reported below with the final count
                self._flush_locked()
            with self._lock:
                self._closed = True
                lost = self._n_pending
                self._pending.clear()
                self._n_pending = 0
            os.close(self._fd)
            if lost:
                err = self._error
                raise MapWriteError(
                    err.errno if err else errno_mod.EIO,
                    f"map file {self._path} closed with {lost} points unwritten "
                    f"({err.strerror if err else 'unknown error'}); "
                    f"file valid with {self._n_written} points",
                ) from err

    def __enter__(self) -> PlyMapWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- internals --------------------------------------------------------------------------

    def _encode(self, chunks: list[np.ndarray]) -> bytes:
        arr = chunks[0] if len(chunks) == 1 else np.concatenate(chunks)
        if self._binary:
            return arr.astype(_BINARY_DTYPE, copy=False).tobytes()
        return (_ASCII_ROW * len(arr)) % tuple(arr.ravel().tolist())

    def _flush_locked(self) -> int:
        """The flush proper; caller holds ``_io_lock``."""
        if self._closed:
            raise ValueError(f"map writer for {self._path} is closed")
        self._last_flush = self._clock()
        with self._lock:
            chunks = list(self._pending)    # points added meanwhile wait for the next flush
            n = sum(len(c) for c in chunks)
        if n == 0:
            return 0
        new_count = self._n_written + n
        if new_count > _MAX_COUNT:
            raise MapWriteError(errno_mod.EFBIG,
                                f"map file {self._path} is full ({_MAX_COUNT} points)")
        data = self._encode(chunks)
        new_end = self._data_end + len(data)
        try:
            # Always rewrite from the last committed end: retried bytes are identical, and
            # rewriting dirties the pages again, so an fsync that "succeeds" after a failed one
            # (Linux may drop failed pages) cannot fake durability.
            _pwrite_all(self._fd, data, self._data_end)
            if self._tail_dirty:
                os.ftruncate(self._fd, new_end)
            os.fsync(self._fd)
            # From here the file may show new_count even if a call below fails, so a failure
            # must not truncate below new_end. A retry's data is a superset: new_end only grows.
            self._keep_end = new_end
            _pwrite_all(self._fd, b"%0*d" % (_COUNT_DIGITS, new_count), self._count_offset)
            os.fsync(self._fd)
        except OSError as e:
            return self._fail(e, n)
        self._data_end = new_end
        self._n_written = new_count
        self._tail_dirty = False
        self._error = None
        self._error_reported = False
        with self._lock:
            del self._pending[: len(chunks)]
            self._n_pending -= n
        return n

    def _fail(self, e: OSError, n: int) -> int:
        """Keep the points, tidy the tail, raise once per failure episode."""
        self._tail_dirty = True
        with contextlib.suppress(OSError):  # best effort: free what a partial write took
            os.ftruncate(self._fd, self._keep_end)
        name = errno_mod.errorcode.get(e.errno or 0, "error")
        self._error = MapWriteError(
            e.errno,
            f"map write to {self._path} failed ({name}: {e.strerror or e}); "
            f"{n} points kept pending, file valid with {self._n_written} points; will retry",
        )
        if self._error_reported:
            return 0
        self._error_reported = True
        raise self._error from e


def read_ply_points(path: str | os.PathLike[str]) -> np.ndarray:
    """Read the (N, 3) float64 vertices of a PLY written by ``PlyMapWriter``, without Open3D.

    Reads exactly the declared count and ignores what follows (an unfinished append), like
    Open3D does. Supports ASCII and binary little-endian with float/double x, y, z only.
    """
    with open(path, "rb") as f:
        if f.readline().rstrip(b"\r\n") != b"ply":
            raise ValueError(f"{path}: not a PLY file")
        fmt = None
        count = None
        props: list[tuple[str, str]] = []
        while True:
            line = f.readline()
            if not line.endswith(b"\n") or f.tell() > _MAX_HEADER_BYTES:
                raise ValueError(f"{path}: truncated or oversized PLY header")
            words = line.decode("ascii").split()
            if not words or words[0] in ("comment", "obj_info"):
                continue
            if words[0] == "end_header":
                break
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                if words[1] != "vertex" or count is not None:
                    raise ValueError(f"{path}: only a single 'vertex' element is supported")
                count = int(words[2], 10)
            elif words[0] == "property":
                if len(words) != 3 or words[1] not in _PLY_TYPES:
                    raise ValueError(f"{path}: unsupported property {' '.join(words[1:])!r}")
                props.append((words[2], _PLY_TYPES[words[1]]))
            else:
                raise ValueError(f"{path}: unexpected header line {line!r}")
        if count is None or [p[0] for p in props] != ["x", "y", "z"]:
            raise ValueError(f"{path}: expected 'element vertex N' with properties x, y, z")
        body = f.read()
    if fmt == "ascii":
        tokens = body.split(maxsplit=3 * count)[: 3 * count]
        if len(tokens) < 3 * count:
            raise ValueError(f"{path}: declares {count} vertices, holds fewer")
        return np.array(tokens, dtype=np.float64).reshape(count, 3)
    if fmt == "binary_little_endian":
        dtype = np.dtype([(name, "<" + code) for name, code in props])
        if len(body) < count * dtype.itemsize:
            raise ValueError(f"{path}: declares {count} vertices, holds fewer")
        rec = np.frombuffer(body, dtype=dtype, count=count)
        return np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)
    raise ValueError(f"{path}: unsupported PLY format {fmt!r}")
