"""Imports run one way: sim_bridge may import snamd's public names, snamd never sim_bridge.

Every module under snamd/ is parsed (``ast``, not imported: an import inside a function
counts as much as one at the top), and every ``import sim_bridge...`` / ``from sim_bridge
... import`` is a failure, naming the file and the line.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

def sim_bridge_imports(path: Path) -> list[int]:
    """Line numbers of the imports of sim_bridge (or a submodule) in one source file."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    lines = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        if any(n == "sim_bridge" or n.startswith("sim_bridge.") for n in names):
            lines.append(node.lineno)
    return lines


def test_the_finder_sees_both_import_forms(tmp_path: Path):
    src = tmp_path / "m.py"
    src.write_text("import os\n"
                   "def f():\n"
                   "    from sim_bridge.worlds import load_world\n"
                   "    import sim_bridge.physics as p\n"
                   "from snamd import sim_bridge_like\n"
                   "from . import sim_bridge\n")
    assert sim_bridge_imports(src) == [3, 4]


def test_no_snamd_module_imports_sim_bridge():
    found = {}
    for path in sorted((ROOT / "snamd").rglob("*.py")):
        lines = sim_bridge_imports(path)
        if lines:
            found[path.relative_to(ROOT).as_posix()] = lines
    assert not found, f"snamd must not import sim_bridge: {found}"
