"""Peers watched on the steady clock: is the sim, a driver, the gait node still there? (no ROS)

The mode manager runs its transitions on the node clock, which in simulation is the sim's
/clock: when the sim dies that clock stops, and with it every timer on it, in silence
(issue 10, case 5). Its watchdog therefore runs on the steady clock and judges with
:class:`PeerWatch` what it has heard of each peer:

- the sim: the node clock must move (use_sim_time only). No change for ``timeout``
  steady seconds: the sim is gone, or stopped; every snake is faulted (each driver, paced
  by the sim, has stopped too: the reason names the sim, not them);
- a driver: its joint states, silent for ``joint_state_timeout`` of the node clock *and*
  of the steady clock (a slow simulation is not a fault; while the sim's clock stands,
  the verdict is the sim's, not the drivers');
- the gait node: its heartbeat (it republishes each ``/<snake>/gait`` every half second
  of the steady clock), silent for ``timeout``: the snakes whose gait was playing are
  faulted (a biped left mid-step by a dead gait node holds a pose nobody checked); a
  snake whose gait was stopped only loses its gaits, with a warning. A gait node never
  heard is not a fault (the suite may run without one).

Never heard is not silent: a peer is judged only after it was heard once. A watchdog
that itself did not run for a while (a loaded machine, a stopped process) does not count
that time as the peers' silence: its clock advances at most ``max_gap`` per tick.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Mapping

STOPPED = (None, "", "stop")  # /<snake>/gait values that play nothing
HEARTBEAT = 0.5  # s (steady) between two /<snake>/gait of the gait node


@dataclass(frozen=True)
class Verdict:
    """A peer judged gone: the snakes it faults (maybe none) and why."""

    peer: str
    snakes: tuple[str, ...]
    reason: str


@dataclass
class PeerWatch:
    timeout: float = 1.5  # s (steady) of silence of the sim or the gait node
    max_gap: float = 0.5  # s the watch clock advances at most between two ticks
    _now: float | None = None  # the watch clock (steady seconds the watchdog ran)
    _wall: float | None = None  # steady clock at the last tick
    _heard: dict = field(default_factory=dict)  # peer -> watch clock when last heard
    _clock: float | None = None  # the node clock's last value seen

    def tick(self, wall: float) -> float:
        """Advance the watch clock to steady time ``wall``; returns it."""
        if self._wall is None:
            self._now = 0.0
        else:
            self._now += min(max(0.0, wall - self._wall), self.max_gap)
        self._wall = wall
        return self._now

    def heard(self, peer: str) -> None:
        """``peer`` was heard of now (at the last tick's watch time)."""
        self._heard[peer] = self._now if self._now is not None else 0.0

    def clock(self, value: float) -> None:
        """The node clock reads ``value`` (<= 0: not started); heard when it moved."""
        if value > 0 and value != self._clock:
            self._clock = value
            self.heard("sim")

    def silence(self, peer: str) -> float | None:
        """Watch seconds since ``peer`` was last heard, None if never."""
        if peer not in self._heard or self._now is None:
            return None
        return self._now - self._heard[peer]

    def judge(self, snakes: Iterable[str], *, sim_time: bool, gaits: Mapping[str, str | None],
              drivers_silent: Mapping[str, float | None], joint_state_timeout: float
              ) -> list[Verdict]:
        """The peers gone, at the last tick. ``gaits``: each snake's last /<snake>/gait;
        ``drivers_silent``: each snake's joint states' silence on the node clock (None:
        unknown, the steady side alone counts; the steady side is this watch's
        ``driver:<snake>``)."""
        snakes = tuple(snakes)
        out = []
        quiet = self.silence("sim")
        if sim_time and quiet is not None and quiet > self.timeout:
            return [Verdict("sim", snakes, f"no /clock for {quiet:.1f} s: the sim is gone "
                                           f"(or stopped), and every node on sim time with it")]
        if sim_time and quiet is not None and quiet > joint_state_timeout:
            return out  # the sim's clock stands: its verdict comes, not the drivers'
        for s in snakes:
            wall = self.silence(f"driver:{s}")
            node = drivers_silent.get(s)
            if wall is not None and wall > joint_state_timeout and (
                    node is None or node > joint_state_timeout):
                out.append(Verdict(f"driver:{s}", (s,),
                                   f"no joint states from {s} for {wall:.1f} s (is its driver "
                                   f"running?)"))
        for s in snakes:
            quiet = self.silence(f"gait:{s}")
            if quiet is None or quiet <= self.timeout:
                continue
            playing = gaits.get(s) not in STOPPED
            what = f" while it played {gaits.get(s)}" if playing else ""
            out.append(Verdict(f"gait:{s}", (s,) if playing else (),
                               f"the gait node is gone: no /{s}/gait for {quiet:.1f} s{what}"))
        return out
