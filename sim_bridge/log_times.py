"""When a daemon or autopilot log line was written: its ``YYYY-mm-dd HH:MM:SS,mmm`` prefix.

The fault scenarios, the PX4 fault table and the PX4 flights all time events by the log
lines of the processes they run; this is the one parser of those stamps."""

from __future__ import annotations

import datetime as _dt
import re

_STAMP = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) ")


def line_time(line: str) -> float | None:
    """POSIX time of a log line's ``YYYY-mm-dd HH:MM:SS,mmm`` prefix (local time)."""
    m = _STAMP.match(line)
    if not m:
        return None
    return _dt.datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp()


def first_time(lines: list[str], pattern: str, after: float | None = None) -> float | None:
    """Time of the first timestamped line matching ``pattern`` (at or after ``after``)."""
    rx = re.compile(pattern)
    for line in lines:
        if rx.search(line):
            t = line_time(line)
            if t is not None and (after is None or t >= after - 0.0015):
                return t
    return None
