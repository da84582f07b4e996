"""Fixtures of the fault-injection suite; the scenarios themselves are in scenarios.py
(shared with benchmarks/faults.py)."""

from __future__ import annotations

import pytest

from . import scenarios


@pytest.fixture
def small_tmpfs():
    """A factory of small tmpfs mounts (root only; the test is skipped, saying why, if the
    mount is not permitted); every mount is undone afterwards."""
    mounts = []

    def make(size_kib: int):
        d, why = scenarios.tmpfs(size_kib)
        if d is None:
            pytest.skip(f"disk-full fault needs a small filesystem: {why}")
        mounts.append(d)
        return d

    yield make
    for d in mounts:
        scenarios.umount(d)
