"""How snamd finds the simulator without importing it: the entry points sim_bridge registers.

``snamd.commands``: ``snamd sim``, ``demo`` and ``worlds`` are added to snamd's parser by
sim_bridge (sim_bridge.commands); ``snamd.ground_truth``: a replay's world and metrics
(sim_bridge.ground_truth). The obstacles say their ``kind`` so a plot needs no import.
"""

from __future__ import annotations

from importlib.metadata import entry_points

import pytest

from sim_bridge import ground_truth
from sim_bridge.worlds import world_from_dict
from snamd.cli import COMMAND_GROUP, build_parser


def test_the_simulators_commands_are_registered_and_load():
    eps = {ep.name: ep for ep in entry_points(group=COMMAND_GROUP)}
    assert set(eps) == {"demo", "sim", "worlds"}
    assert all(callable(ep.load()) for ep in eps.values())


@pytest.mark.parametrize("argv, command", [
    (["sim", "--world", "corners", "--out", "o", "--profile", "thesis", "--seed", "3",
      "--max-time", "20", "--quiet", "--sim-config", "s.yaml", "--config", "c.yaml"], "sim"),
    (["demo", "--world", "box", "--speed", "2", "--out", "o", "--max-time", "30"], "demo"),
    (["worlds", "generate", "--family", "room", "--seed", "4", "--out", "w.yaml"], "worlds"),
])
def test_snamd_parses_the_plugged_in_commands_as_the_readme_shows(argv, command):
    from sim_bridge import commands

    args = build_parser().parse_args(argv)
    assert args.command == command
    assert args.func in (commands.cmd_sim, commands.cmd_demo, commands.cmd_worlds_generate)
    if command == "sim":
        assert (args.world, args.profile, args.seed, args.max_time, args.quiet) == \
            ("corners", "thesis", 3, 20.0, True)


def test_the_ground_truth_hook_is_registered():
    eps = list(entry_points(group="snamd.ground_truth"))
    assert [ep.name for ep in eps] == ["sim"]
    assert eps[0].load() is ground_truth


def test_world_for_recording(tmp_path):
    notes: list[str] = []
    assert ground_truth.world_for_recording({"source": "sim", "world": "box"}, notes).name \
        == "box"
    assert ground_truth.world_for_recording({"source": "drone", "world": "box"}, notes) is None
    assert notes == []
    assert ground_truth.world_for_recording({"source": "demo", "world": "nowhere"},
                                            notes) is None
    assert notes == ["world 'nowhere' not found: no ground-truth metrics"]
    f = tmp_path / "mine.yaml"
    f.write_text("name: mine\nstart: [0, 0, 0]\nobstacles:\n"
                 "  - circle: {center: [1, 0], radius: 0.2}\n")
    w = ground_truth.world_for_recording(
        {"source": "sim", "world": "mine", "world_source": str(f)}, notes)
    assert w.name == "mine" and len(w.obstacles) == 1
    f.write_text("name: mine\nobstacles: 3\n")
    assert ground_truth.world_for_recording(
        {"source": "sim", "world": "mine", "world_source": str(f)}, notes) is None
    assert "not loadable" in notes[-1]


def test_obstacles_say_their_kind_as_the_file_names_it():
    w = world_from_dict({"start": [0, 0, 0], "obstacles": [
        {"polygon": [[1, 0], [2, 0], [2, 1]]}, {"wall": [[0, 2], [1, 2]]},
        {"circle": {"center": [-1, 0], "radius": 0.3}}]})
    assert [ob.kind for ob in w.obstacles] == ["polygon", "wall", "circle"]
