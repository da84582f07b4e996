"""Ground truth for a replayed simulated flight: its world and the map metrics against it.

``snamd replay`` knows nothing of the simulator: it finds this module through the
``snamd.ground_truth`` entry-point group (``pyproject.toml``) and calls
:func:`world_for_recording` with the recording's metadata, then
:func:`mission_metrics` (the metrics ``snamd sim`` computes) with that world or None.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .metrics import compute_mission_metrics as mission_metrics  # noqa: F401 - the hook
from .worlds import World, WorldError, bundled_worlds, load_world


def world_for_recording(meta: dict[str, Any], notes: list[str]) -> World | None:
    """The world of a simulated flight's recording (``meta``: its metadata), or None with
    a line in ``notes`` saying why there is no ground truth."""
    if meta.get("source") not in ("sim", "demo") or not meta.get("world"):
        return None
    src, name = meta.get("world_source"), meta["world"]
    try:
        if src and Path(src).is_file():
            return load_world(src)
        if name in bundled_worlds():
            return load_world(name)
    except (WorldError, OSError) as e:
        notes.append(f"world {name!r} not loadable ({e}): no ground-truth metrics")
        return None
    notes.append(f"world {name!r} not found: no ground-truth metrics")
    return None
