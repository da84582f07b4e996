"""The state machine's transitions as one table: (state, event) -> next state.

Read it against the thesis: Algorithm 1 (Exploration), Algorithm 2 (Tactile Turning),
Algorithm 3 (Tactile Traversal); rows marked ``snamd`` are ours (recovery, the pivot on an
outer corner, loop closure, the safe end of a give-up, the mission's bounds). The state
handlers in snamd/fsm.py decide *which* event happened; the table alone decides where it
leads, and a pair that is not in it is an error (:class:`FsmTableError`), so the table is
the whole truth about the machine's shape. ``docs/fsm.md`` holds the diagram drawn from it
(``python -m snamd.fsm_table`` prints that page; tests/test_fsm_table.py fails when the page
and the table disagree).

Pure data: no clock, no I/O.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from .types import State


class Event(enum.Enum):
    """What a state handler observed (each value is the diagram's label)."""

    START = "start"
    CONTACT = "force above f_0"
    YAW_SPIKE = "yaw rate above psi_dot_0"
    WALL_ENDED = "wall ended at an edge"
    NEXT_FACE = "next face"
    TURN_LIMIT = "turn limit"
    TURN_FAILED = "turned turn_max, no face"
    CONTACT_LOST = "contact lost, no edge"
    NO_PROGRESS = "no progress for stuck_time"
    GUARD_IN_GAP = "guard caught in a gap"
    WALL_NOT_FOUND = "no wall where it was"
    RECOVERED = "backed off"
    GIVE_UP = "give up (return)"
    GIVE_UP_HERE = "give up (hold)"
    RETURN_ENDED = "back, blocked or late"
    LOOP_CLOSED = "loop closed"
    MAX_TIME = "max_time"
    STOP = "stop"


@dataclass(frozen=True)
class Transition:
    src: State
    event: Event
    dst: State
    origin: str          # "Alg. 1" .. "Alg. 3", or "snamd"
    doc: str


class FsmTableError(RuntimeError):
    """A handler asked for a transition the table does not have: a programming error."""


S, E = State, Event
_FLYING = (S.EXPLORATION, S.TACTILE_TRAVERSAL, S.TACTILE_TURNING, S.RECOVER, S.RETURN)
_GIVING_UP = (S.EXPLORATION, S.TACTILE_TRAVERSAL, S.TACTILE_TURNING)

TRANSITIONS: tuple[Transition, ...] = (
    Transition(S.IDLE, E.START, S.EXPLORATION, "Alg. 1",
               "fly the exploration line along the body's +x from the start pose"),
    Transition(S.EXPLORATION, E.CONTACT, S.TACTILE_TRAVERSAL, "Alg. 1",
               "|f| above f_0 (continuous normal mode: or a guard held touching)"),
    Transition(S.EXPLORATION, E.YAW_SPIKE, S.TACTILE_TURNING, "Alg. 1",
               "thesis profile: the yaw-rate test comes first, as in the pseudo-code"),
    Transition(S.TACTILE_TRAVERSAL, E.YAW_SPIKE, S.TACTILE_TURNING, "Alg. 3",
               "thesis profile: a corner shows as the yaw rate crossing psi_dot_0"),
    Transition(S.TACTILE_TRAVERSAL, E.WALL_ENDED, S.TACTILE_TURNING, "snamd",
               "the trailing guard left the face: pivot clockwise about its edge"),
    Transition(S.TACTILE_TURNING, E.NEXT_FACE, S.TACTILE_TRAVERSAL, "Alg. 2",
               "force above f_psi0 (snamd: or the leading guard on the next face, or the "
               "yaw blocked by it), after turn_min"),
    Transition(S.TACTILE_TURNING, E.TURN_LIMIT, S.TACTILE_TRAVERSAL, "Alg. 2",
               "thesis profile: about 180 deg turned"),
    Transition(S.TACTILE_TURNING, E.TURN_FAILED, S.RECOVER, "snamd",
               "snamd: turn_max turned about the edge without the next face"),
    Transition(S.TACTILE_TRAVERSAL, E.CONTACT_LOST, S.RECOVER, "snamd",
               "contact lost where no edge was seen"),
    Transition(S.TACTILE_TRAVERSAL, E.NO_PROGRESS, S.RECOVER, "snamd",
               "no new ground covered in contact for stuck_time"),
    Transition(S.TACTILE_TRAVERSAL, E.GUARD_IN_GAP, S.RECOVER, "snamd",
               "the face ended under the leading guard and something is right ahead"),
    Transition(S.EXPLORATION, E.WALL_NOT_FOUND, S.RECOVER, "snamd",
               "after a recovery, no wall within the search margin of where it was"),
    Transition(S.RECOVER, E.RECOVERED, S.EXPLORATION, "snamd",
               "backed off (and slid past a trap): explore towards the wall again, or "
               "after a search that found none straight at the last touch"),
    *(Transition(s, E.GIVE_UP, S.RETURN, "snamd",
                 "recover_max_attempts failed, or nothing within search_radius: fly back "
                 "to the last contact (or the start), give_up_action return")
      for s in _GIVING_UP),
    *(Transition(s, E.GIVE_UP_HERE, S.DONE, "snamd",
                 "as GIVE_UP with give_up_action hold: end where the vehicle is")
      for s in _GIVING_UP),
    Transition(S.RETURN, E.RETURN_ENDED, S.DONE, "snamd",
               "back at the safe point, something in the way, or its deadline passed"),
    Transition(S.TACTILE_TRAVERSAL, E.LOOP_CLOSED, S.DONE, "snamd",
               "back at the first contact after loop_min_travel in contact, the path "
               "turned loop_min_turn_deg (thesis profile too: its stop rule)"),
    Transition(S.TACTILE_TURNING, E.LOOP_CLOSED, S.DONE, "snamd", "as from Traversal"),
    *(Transition(s, E.LOOP_CLOSED, S.DONE, "snamd",
                 "the loop had closed, and its mission.loop_overlap_m past it was cut short "
                 "(the contact lost on the way)")
      for s in (S.EXPLORATION, S.RECOVER)),
    *(Transition(s, E.MAX_TIME, S.DONE, "snamd", "mission.max_time_s elapsed")
      for s in _FLYING),
    *(Transition(s, E.STOP, S.DONE, "snamd",
                 "stopped from outside (pilot, signal, end of a recording)")
      for s in (S.IDLE, *_FLYING)),
)

TABLE: dict[tuple[State, Event], State] = {(t.src, t.event): t.dst for t in TRANSITIONS}


def next_state(state: State, event: Event) -> State:
    """The table's answer, or :class:`FsmTableError` for a pair it does not have."""
    try:
        return TABLE[(state, event)]
    except KeyError:
        raise FsmTableError(f"no transition from {state.name} on {event.name} "
                            "(snamd/fsm_table.py)") from None


def mermaid() -> str:
    """The table as a Mermaid state diagram (one arrow per (src, dst), events joined)."""
    arrows: dict[tuple[State, State], list[str]] = {}
    for t in TRANSITIONS:
        labels = arrows.setdefault((t.src, t.dst), [])
        if t.event.value not in labels:
            labels.append(t.event.value)
    lines = ["stateDiagram-v2", "    [*] --> IDLE"]
    for (src, dst), labels in arrows.items():
        lines.append(f"    {src.name} --> {dst.name} : {' / '.join(labels)}")
    lines.append("    DONE --> [*]")
    return "\n".join(lines)


def markdown_table() -> str:
    rows = ["| from | event | to | from the thesis? | when |", "|---|---|---|---|---|"]
    rows += [f"| {t.src.name} | {t.event.name} | {t.dst.name} | {t.origin} | {t.doc} |"
             for t in TRANSITIONS]
    return "\n".join(rows)


def document() -> str:
    """docs/fsm.md, generated."""
    from .explore import explore_document  # the explore mission builds on this table
    return "\n".join([
        "# The SNAM state machine",
        "",
        "Generated by `python -m snamd.fsm_table > docs/fsm.md` from `snamd/fsm_table.py`; "
        "`tests/test_fsm_table.py` fails when this page and the table disagree. The state "
        "handlers in `snamd/fsm.py` decide which event happened; this table alone decides "
        "where it leads.",
        "",
        "```mermaid",
        mermaid(),
        "```",
        "",
        markdown_table(),
        "",
        explore_document(),
    ])


if __name__ == "__main__":
    print(document(), end="")
