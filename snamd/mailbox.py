"""A bounded FIFO a real-time loop appends to without waking the thread that drains it.

The flight recorder's writer thread drains one; the daemon uses another for its own
background writes. ``queue.Queue`` notifies a condition variable on every put: the writer
thread woke for every record, a thread and GIL hand-off inside each 50 Hz tick. Here the
loop only appends to a deque (atomic under the GIL) and the consumer polls it every 20 ms.
"""

from __future__ import annotations

import collections
import queue
import time

__all__ = ["Mailbox"]


class Mailbox:
    """A bounded FIFO with a Queue's ``put_nowait``/``put``/``get``/``get_nowait`` and its
    ``queue.Full``/``queue.Empty``; a waiting ``get`` or ``put`` polls every ``POLL_S`` (a
    recording is flushed every ``flush_interval_s`` anyway, so the poll costs it nothing).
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
