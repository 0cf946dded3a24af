"""The mode graph: which locomotion mode each snake is in and which transitions are allowed.

No ROS here. The mode manager node keeps a :class:`RobotState`, asks :func:`plan` for the
transitions a request needs (raising :class:`ModeRefused` with the reason when it is not
allowed), runs their steps, and reports the result back with :func:`begin`,
:func:`finish` and :func:`fail`.

Modes: each snake alone is ``snake`` or ``biped``; joined they are both ``quadruped``.
While a transition runs its snakes are ``transition``; after a failure they are
``fault`` until a recovery (a request for ``snake``) lays them down again.

Transitions (name: from -> to, snakes, steps):

- ``snake->biped``: one snake, snake -> biped: stop its gait, keyframes ``snake_to_biped``;
- ``biped->snake``: one snake, biped -> snake: stop its gait, keyframes ``biped_to_snake``;
- ``snakes->quadruped``: both snakes in snake mode and not attached -> quadruped: stop
  both gaits, attach (the rack of the first snake; refused unless aligned), keyframes
  ``snakes_to_quadruped``;
- ``quadruped->snakes``: quadruped -> both snake: stop the gait, keyframes
  ``quadruped_to_snakes``, detach;
- ``bipeds->quadruped``: both bipeds (side by side, aligned) -> quadruped directly, the
  paper's future work: stop both gaits, attach while both stand, keyframes
  ``bipeds_to_quadruped`` (requbis_ros/core/bipeds_to_quadruped.py: each leg steps out to
  the creep's stance, then the body levels and comes down);
- ``recover``: fault -> snake, per snake (both when joined): stop the gait, keyframes
  ``recover`` (lie down straight from wherever the snake is), detach when joined.
- ``straighten``: snake -> snake, per snake, for a snake that lies bent (a stopped gait
  leaves it so; the caller says which: ``bent``): stop its gait, keyframes ``recover``.

Several requests may run at once on different snakes: the two snakes are two agents while
split. A request is atomic: either every transition it needs is allowed and they all
start, or nothing changes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

from .echo import show, show_list

MODES = ("snake", "biped", "quadruped")
TRANSITION = "transition"
FAULT = "fault"

# the direct biped + biped -> quadruped transition's keyframes (None: not possible)
DIRECT_BIPED_TO_QUADRUPED: str | None = "bipeds_to_quadruped"
DIRECT_BIPED_TO_QUADRUPED_WHY = (
    "the direct biped + biped -> quadruped transition is not available: lie down to snake "
    "first")


class ModeRefused(ValueError):
    """A mode request that is not allowed; the message says why."""


@dataclass(frozen=True)
class Step:
    """One step of a transition: ``stop_gait``, ``keyframes`` (``sequence`` names a file
    in config/keyframes), ``attach`` or ``detach``; ``snakes`` it acts on."""

    kind: str
    snakes: tuple[str, ...]
    sequence: str = ""

    def __str__(self) -> str:
        what = f"{self.kind} {self.sequence}".strip()
        return f"{what} ({', '.join(self.snakes)})"


@dataclass(frozen=True)
class Transition:
    name: str
    snakes: tuple[str, ...]
    target: str  # the mode of its snakes when it succeeds
    steps: tuple[Step, ...]
    attached_after: bool


@dataclass
class RobotState:
    """What the mode manager knows: per snake its mode, the transition running (by snake),
    whether the snakes are attached, the last fault's reason per snake and the mode it was
    in when it faulted (``fault_from``: a mode, ``transition``, or "" when not known)."""

    snakes: tuple[str, ...]
    modes: dict[str, str] = field(default_factory=dict)
    attached: bool = False
    running: dict[str, Transition] = field(default_factory=dict)
    faults: dict[str, str] = field(default_factory=dict)
    fault_from: dict[str, str] = field(default_factory=dict)
    last_result: str = ""

    @classmethod
    def initial(cls, snakes: Sequence[str], mode: str = "snake") -> "RobotState":
        snakes = tuple(snakes)
        if len(snakes) != 2 or len(set(snakes)) != 2:
            raise ValueError(f"the robot has two distinct snakes, got {list(snakes)}")
        if mode not in ("snake", "biped", "quadruped"):
            raise ValueError(f"unknown initial mode {mode!r}; modes: {', '.join(MODES)}")
        return cls(snakes, {s: mode for s in snakes}, attached=(mode == "quadruped"))

    def mode(self, snake: str) -> str:
        return self.modes[snake]


def _stop(snakes) -> Step:
    return Step("stop_gait", tuple(snakes))


def _refuse_unknown(state: RobotState, mode: str, snakes: Sequence[str]) -> tuple[str, ...]:
    if mode not in MODES:
        raise ModeRefused(f"unknown mode {show(mode)}; modes: {', '.join(MODES)}")
    unknown = [s for s in snakes if s not in state.snakes]
    if unknown:
        raise ModeRefused(f"unknown snake {show(unknown[0])}; snakes: {', '.join(state.snakes)}")
    if len(set(snakes)) != len(snakes):
        raise ModeRefused(f"a snake is named twice: {show_list(snakes)}")
    return tuple(snakes) if snakes else state.snakes


def plan(state: RobotState, mode: str, snakes: Sequence[str] = (),
         bent: Sequence[str] = ()) -> list[Transition]:
    """The transitions that take ``snakes`` (empty: both) to ``mode``; ``bent``: the snakes
    that do not lie straight (a request for ``snake`` straightens those in snake mode).

    Returns [] when they are already there. Raises ModeRefused for an unknown mode or
    snake, a snake in a running transition, a transition not allowed from the present
    state, or a fault that only a recovery (``snake``) may leave."""
    wanted = _refuse_unknown(state, mode, snakes)
    busy = [s for s in wanted if s in state.running]
    if busy:
        t = state.running[busy[0]]
        raise ModeRefused(f"{busy[0]} is in the transition {t.name!r}: wait for it to end")
    modes = {s: state.mode(s) for s in wanted}
    joined = state.attached or any(m == "quadruped" for m in state.modes.values())
    faulted = [s for s in wanted if modes[s] == FAULT]
    if faulted and mode != "snake":
        why = state.faults.get(faulted[0], "")
        raise ModeRefused(f"{faulted[0]} is in fault ({why}): recover with mode 'snake' first")

    if mode == "quadruped":
        if set(wanted) != set(state.snakes):
            raise ModeRefused("a quadruped takes both snakes: name both (or none)")
        if all(m == "quadruped" for m in modes.values()):
            return []
        if all(m == "snake" for m in modes.values()) and not state.attached:
            return [Transition("snakes->quadruped", state.snakes, "quadruped", (
                _stop(state.snakes), Step("attach", state.snakes),
                Step("keyframes", state.snakes, "snakes_to_quadruped")), True)]
        if all(m == "biped" for m in modes.values()):
            if DIRECT_BIPED_TO_QUADRUPED is None:
                raise ModeRefused(DIRECT_BIPED_TO_QUADRUPED_WHY)
            # side by side in the same pose, the bipeds' centre links are in the joined pose:
            # the rack engages while both stand, then the joined pair walks into the stance
            return [Transition("bipeds->quadruped", state.snakes, "quadruped", (
                _stop(state.snakes), Step("attach", state.snakes),
                Step("keyframes", state.snakes, DIRECT_BIPED_TO_QUADRUPED)), True)]
        desc = ", ".join(f"{s} is {m}" for s, m in modes.items())
        raise ModeRefused(f"quadruped is not allowed from here ({desc}): both snakes must be "
                          f"snake (or both biped)")

    out: list[Transition] = []
    if joined and mode == "snake" and any(m in ("quadruped", FAULT) for m in modes.values()):
        if set(wanted) != set(state.snakes):
            raise ModeRefused("the snakes are joined: a split (or a recovery) takes both "
                              "snakes: name both (or none)")
        if all(m == "quadruped" for m in modes.values()):
            return [Transition("quadruped->snakes", state.snakes, "snake", (
                _stop(state.snakes), Step("keyframes", state.snakes, "quadruped_to_snakes"),
                Step("detach", state.snakes)), False)]
        return [Transition("recover", state.snakes, "snake", (
            _stop(state.snakes), Step("keyframes", state.snakes, "recover"),
            Step("detach", state.snakes)), False)]
    for s, m in modes.items():
        if m == mode == "snake" and s in bent:
            out.append(Transition("straighten", (s,), "snake", (
                _stop([s]), Step("keyframes", (s,), "recover")), state.attached))
            continue
        if m == mode:
            continue
        if m == "quadruped":
            raise ModeRefused(f"{s} is part of the quadruped: {mode} is not allowed from "
                              f"quadruped; switch to snake first")
        if mode == "biped" and m == "snake":
            out.append(Transition("snake->biped", (s,), "biped", (
                _stop([s]), Step("keyframes", (s,), "snake_to_biped")), state.attached))
        elif mode == "snake" and m == "biped":
            out.append(Transition("biped->snake", (s,), "snake", (
                _stop([s]), Step("keyframes", (s,), "biped_to_snake")), state.attached))
        elif mode == "snake" and m == FAULT:
            out.append(Transition("recover", (s,), "snake", (
                _stop([s]), Step("keyframes", (s,), "recover")), state.attached))
        else:
            raise ModeRefused(f"{mode} is not allowed from {m} for {s}")
    return out


def begin(state: RobotState, transitions: Sequence[Transition]) -> None:
    """Mark the snakes of ``transitions`` as in transition."""
    for t in transitions:
        for s in t.snakes:
            state.running[s] = t
            state.modes[s] = TRANSITION


def finish(state: RobotState, t: Transition, result: str = "") -> None:
    """A transition succeeded: its snakes reach its target mode."""
    for s in t.snakes:
        state.running.pop(s, None)
        state.modes[s] = t.target
        state.faults.pop(s, None)
        state.fault_from.pop(s, None)
    state.attached = t.attached_after
    state.last_result = result or f"{t.name} done"


def fail(state: RobotState, t: Transition | None, snakes: Sequence[str], reason: str,
         attached: bool | None = None, known: bool = True) -> None:
    """A fault on ``snakes`` (and the transition ``t`` running there, if any); ``known``
    False: the mode they were in is not what they are in (``fault_from`` "")."""
    names = set(snakes) | (set(t.snakes) if t else set())
    if state.attached or attached:  # joined snakes fail together
        names |= set(state.snakes)
    for s in names:
        if state.modes[s] != FAULT:
            state.fault_from[s] = state.modes[s] if known else ""
        state.running.pop(s, None)
        state.modes[s] = FAULT
        state.faults[s] = reason
    if attached is not None:
        state.attached = attached
    what = f"{t.name} failed" if t else f"fault on {', '.join(sorted(names))}"
    state.last_result = f"{what}: {reason}"
