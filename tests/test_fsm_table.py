"""The state machine's table (snamd/fsm_table.py): its shape, its diagram, its use."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from snamd.config import config_from_dict
from snamd.fsm import SnamFsm
from snamd.fsm_table import (
    TABLE,
    TRANSITIONS,
    Event,
    FsmTableError,
    document,
    mermaid,
    next_state,
)
from snamd.types import State

ROOT = Path(__file__).resolve().parents[1]


def test_the_checked_in_diagram_is_the_table():
    page = (ROOT / "docs" / "fsm.md").read_text()
    assert page == document(), "regenerate: python -m snamd.fsm_table > docs/fsm.md"
    assert mermaid() in page


def test_one_row_per_state_and_event():
    pairs = [(t.src, t.event) for t in TRANSITIONS]
    assert len(pairs) == len(set(pairs)) == len(TABLE)


def test_every_state_is_reachable_from_idle_and_done_is_final():
    seen, todo = {State.IDLE}, [State.IDLE]
    while todo:
        s = todo.pop()
        for (src, _), dst in TABLE.items():
            if src == s and dst not in seen:
                seen.add(dst)
                todo.append(dst)
    assert seen == set(State)
    assert not [k for k in TABLE if k[0] == State.DONE]


@pytest.mark.parametrize("state", [s for s in State if s not in (State.IDLE, State.DONE)])
def test_every_flying_state_ends_on_max_time_and_on_a_stop(state):
    assert next_state(state, Event.MAX_TIME) == State.DONE
    assert next_state(state, Event.STOP) == State.DONE


def test_the_thesis_algorithms_are_in_it():
    """Alg. 1: Exploration -> Traversal on the force (and Turning on the yaw rate, thesis);
    Alg. 2: Turning -> Traversal on the next face's force or its turn limit; Alg. 3:
    Traversal -> Turning on the yaw rate."""
    assert next_state(State.EXPLORATION, Event.CONTACT) == State.TACTILE_TRAVERSAL
    assert next_state(State.EXPLORATION, Event.YAW_SPIKE) == State.TACTILE_TURNING
    assert next_state(State.TACTILE_TURNING, Event.NEXT_FACE) == State.TACTILE_TRAVERSAL
    assert next_state(State.TACTILE_TURNING, Event.TURN_LIMIT) == State.TACTILE_TRAVERSAL
    assert next_state(State.TACTILE_TRAVERSAL, Event.YAW_SPIKE) == State.TACTILE_TURNING
    origins = {t.origin for t in TRANSITIONS}
    assert origins == {"Alg. 1", "Alg. 2", "Alg. 3", "snamd"}


def test_a_pair_not_in_the_table_is_an_error():
    with pytest.raises(FsmTableError, match="no transition from DONE on CONTACT"):
        next_state(State.DONE, Event.CONTACT)
    fsm = SnamFsm(config_from_dict({}, "snamd"))
    fsm.state = State.RECOVER
    with pytest.raises(FsmTableError):
        fsm._go(Event.CONTACT, 0.0, [])


def test_every_event_is_raised_by_the_state_machine_and_every_one_it_raises_is_listed():
    src = (ROOT / "snamd" / "fsm.py").read_text()
    used = {Event[name] for name in re.findall(r"Event\.([A-Z_]+)", src)}
    assert used == {t.event for t in TRANSITIONS}


def test_no_bare_tuning_constant_in_the_state_machine():
    """Every tuning number in snamd/fsm.py is named (config, or a class constant with its
    reason); what may stay bare is arithmetic: 0, 1, 2, a half and round-off guards."""
    import ast

    tree = ast.parse((ROOT / "snamd" / "fsm.py").read_text())
    allowed = {0, 1, 2, 0.5, 1e-6, 1e-9}
    bare = [(fn.name, n.lineno, n.value)
            for fn in ast.walk(tree) if isinstance(fn, ast.FunctionDef)
            for n in ast.walk(fn)
            if isinstance(n, ast.Constant) and type(n.value) in (int, float)
            and abs(n.value) not in allowed]
    assert not bare
