"""Two bipeds side by side -> attach -> ``bipeds_to_quadruped.yaml`` -> the quadruped in
its creep home pose, in a DIRECT PyBullet world (no ROS), judged by ground truth.

The bipeds are placed standing (the end of ``snake_to_biped.yaml``) side by side, snake_b's
chain plane ``gap`` beyond face to face at snake_a's +y, and settle; :func:`run` joins
them with :func:`quadruped_runner.join` (refused past 5 mm) and plays the sequence with the
servos' real limits. ``python -m requbis_sim.bipeds_world [runs]`` is the robustness
bench: friction and every link's mass scaled by random factors in [0.9, 1.1].

Why placed, not risen: two snakes lying side by side and rising with snake_to_biped at
the same time end 7-10 mm out of the joined pose (each biped drifts 8-40 mm sideways as
it rises, not the same way), past the 5 mm the rack needs; walking them together is
another job (the biped gait steps across its chain plane, towards the other biped).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field

import numpy as np
import pybullet as p

from requbis_ros.core import bipeds_to_quadruped as bq
from requbis_ros.core import creep
from requbis_ros.core import keyframes as kf
from requbis_ros.core import model as m
from requbis_ros.core import quadruped as qd
from requbis_sim import keyframe_runner as kr
from requbis_sim import quadruped_runner as qr
from requbis_sim.world import random_variation

A, B = qd.SNAKE_A, qd.SNAKE_B


def place_bipeds(client: int, gap: float = 0.001, settle: float = 0.5, **world_kwargs):
    """A world with both snakes standing as bipeds side by side (snake_a's body frame x
    along world +x), settled ``settle`` s."""
    w = qr.make_world(client, **world_kwargs)
    q = bq.biped_stance()
    # link_0's heading is link_3's turned half round (the feet point inwards)
    kr.place(w, A, q, "both_feet", (0.0, 0.0, math.pi))
    kr.place(w, B, q, "both_feet", (0.0, m.LINK_WIDTH + gap, math.pi))
    w.step(int(settle * w.physics_rate))
    return w


def model_up(q_a, q_b, stance: str) -> np.ndarray:
    """The body frame's z axis (world) the model gives for the pose resting in stance."""
    return qd.base_for_stance(q_a, q_b, qd.straight(stance) or "four_feet").body[:3, 2]


@dataclass
class Outcome:
    align_mm: float = math.nan  # centre links off the joined pose before the join
    run: qr.QuadRun | None = None
    tilt_error_deg: float = 0.0  # worst body roll/pitch off the model's, while standing
    swing_feet_ok: bool = True  # each swing's lifted foot was off the ground mid-swing
    swing_misses: list = field(default_factory=list)
    end_feet: tuple = ()
    end_non_feet: list = field(default_factory=list)
    end_tilt_deg: float = math.nan
    end_height: float = math.nan
    end_q_error_deg: float = math.nan
    wall: float = 0.0

    @property
    def ok(self) -> bool:
        return (self.run is not None and not self.run.fell and self.swing_feet_ok
                and self.end_feet == ("fl", "fr", "rl", "rr") and not self.end_non_feet
                and self.end_tilt_deg < 3.0 and abs(self.end_height - 0.08) < 0.005
                and self.tilt_error_deg < 6.0 and self.end_q_error_deg < 3.0)


def run(client: int, friction=0.5, mass_scale=None, gap: float = 0.001,
        settle: float = 1.0) -> Outcome:
    """Place, join, play bipeds_to_quadruped.yaml (checked first), judge."""
    import time
    t0 = time.time()
    out = Outcome()
    w = place_bipeds(client, gap, lateral_friction=friction, mass_scale=mass_scale)
    out.align_mm = qr.alignment_error(w) * 1000
    qr.join(w)
    seq = kf.load_sequence(bq.NAME)
    q0 = {s: w.joint_positions(s) for s in qd.SNAKES}
    r = qr.run_sequence(w, seq, settle=settle, start_stance="four_feet_bent",
                        observe_every=0.1, max_tilt=math.radians(60))
    out.run = r
    stances = seq.stances()
    times = np.concatenate([[0.0], seq.times()])
    for o in r.observations:
        if o.stance in qd.STANDING and o.t <= seq.duration:
            up = model_up(seq.sample(o.t, q0[A], A), seq.sample(o.t, q0[B], B), o.stance)
            err = math.degrees(math.acos(min(1.0, float(up @ o.body[:3, 2]))))
            out.tilt_error_deg = max(out.tilt_error_deg, err)
    for i, st in enumerate(stances):
        leg = qd.lifted_leg(st)
        if leg and i > 0 and qd.lifted_leg(stances[i - 1]) == leg:
            mid = (times[i] + times[i + 1]) / 2
            o = min(r.observations, key=lambda o: abs(o.t - mid))
            if leg in o.feet():
                out.swing_feet_ok = False
                out.swing_misses.append((leg, round(o.t, 2)))
    end = r.final
    out.end_feet, out.end_non_feet = end.feet(), end.non_feet()
    out.end_tilt_deg, out.end_height = math.degrees(end.tilt), float(end.body[2, 3])
    home = creep.home_pose()
    out.end_q_error_deg = max(float(np.degrees(np.abs(end.q[s] - home[s])).max())
                              for s in qd.SNAKES)
    out.wall = time.time() - t0
    return out


def bench(runs: int = 5, seed: int = 1) -> list[Outcome]:  # pragma: no cover - a tool
    rng = np.random.default_rng(seed)
    outs = []
    for k in range(runs):
        friction, masses = random_variation(rng, qd.SNAKES)
        c = p.connect(p.DIRECT)
        try:
            o = run(c, friction, masses)
        finally:
            p.disconnect(c)
        outs.append(o)
        print(f"run {k}: friction {friction.mean():.3f} (mean of the links) ok={o.ok} "
              f"align {o.align_mm:.1f} mm, "
              f"fell={o.run.fell} {o.run.fall_reason}, tilt error {o.tilt_error_deg:.1f} deg, "
              f"end feet {o.end_feet} others {o.end_non_feet}, tilt {o.end_tilt_deg:.2f} deg, "
              f"height {o.end_height * 1000:.1f} mm, q off {o.end_q_error_deg:.1f} deg, "
              f"swings {o.swing_misses or 'all lifted'}, {o.wall:.1f} s wall")
    print(f"{sum(o.ok for o in outs)}/{runs} succeeded")
    return outs


if __name__ == "__main__":  # pragma: no cover
    bench(int(sys.argv[1]) if len(sys.argv) > 1 else 5)
