"""Snakes -> quadruped -> N creep strides -> snakes in the DIRECT world, over several runs
with the friction and the link masses scaled randomly by +-10 %; prints the numbers.

    python tools/quadruped_bench.py --runs 10 --strides 10 [--seed 1] [--lab]

Judged by ground truth only: the body's displacement (middle of the four hips) along its
heading at the start of the walk, per stride; which links touch the ground; the body's
roll/pitch; at the end both snakes lying flat and straight after the split.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import pybullet as p

from requbis_ros.core import creep
from requbis_ros.core import keyframes as kf
from requbis_ros.core import model as m
from requbis_ros.core import quadruped as qd
from requbis_sim import keyframe_runner as kr
from requbis_sim import quadruped_runner as qr
from requbis_sim.world import random_variation


def one_run(strides: int, params: creep.CreepParams, rng: np.random.Generator | None,
            measure_margin: bool = True) -> dict:
    c = p.connect(p.DIRECT)
    try:
        fric, masses = random_variation(rng, qd.SNAKES)
        w = qr.make_world(c, lateral_friction=fric, mass_scale=masses)
        w.step(60)
        out = {"align_mm": qr.alignment_error(w) * 1000, "ok": False, "why": ""}
        qr.join(w)
        w.step(24)
        up = kf.load_sequence("snakes_to_quadruped")
        r = qr.run_sequence(w, up, settle=1.0)
        out["up_s"] = up.duration
        if r.fell or r.final.feet() != tuple(sorted(qd.LEGS)) or r.final.non_feet():
            out["why"] = f"stand up: {r.fall_reason or r.final.contacts}"
            return out
        seq, rep = creep.creep_cycle(params)
        cycles = (seq, creep.creep_cycle(creep.mirrored(params))[0])  # alternate, as creep_sequence
        out["model_stride"] = rep.stride
        out["model_min_margin_mm"] = rep.check.min_margin_three * 1000
        out["stride_s"] = seq.duration
        start = r.final
        heading = start.body[:3, 0].copy()
        heading[2] = 0
        heading /= np.linalg.norm(heading)
        pos = [start.centre()]
        meas = []
        strides_m = []
        for k in range(strides):
            r = qr.run_sequence(w, cycles[k % 2], settle=0.0, check=False,
                                start_stance="four_feet",
                                start=creep.home_pose(params))
            if measure_margin:
                for o in r.observations[::5]:
                    if o.stance in qd.LIFT_STANCES:
                        meas.append(qd.quadruped_stability(o.q[qr.A], o.q[qr.B], o.body).margin)
            pos.append(r.final.centre())
            strides_m.append(float((pos[-1] - pos[-2]) @ heading))
            if r.fell:
                out["why"] = f"stride {k}: {r.fall_reason} at {r.fall_time:.1f} s"
                break
        end = r.final
        out["strides"] = strides_m
        out["lateral_mm"] = float(np.cross(heading, pos[-1] - pos[0])[2]) * 1000
        h1 = end.body[:3, 0]
        out["yaw_deg"] = math.degrees(math.atan2(np.cross(heading, h1)[2], heading @ h1))
        out["max_tilt_deg"] = math.degrees(end.tilt)
        out["measured_min_margin_mm"] = min(meas) * 1000 if meas else None
        if out["why"]:
            return out
        down = kf.load_sequence("quadruped_to_snakes")
        r = qr.run_sequence(w, down, settle=1.0, start_stance="four_feet")
        out["down_s"] = down.duration
        if r.fell:
            out["why"] = f"lie down: {r.fall_reason}"
            return out
        qr.split(w)
        w.step(120)
        zs = [kr.link_transform(w, s, i)[2, 3] for s in qd.SNAKES for i in range(m.N_LINKS)]
        qs = np.concatenate([w.joint_positions(s) for s in qd.SNAKES])
        flat = max(abs(z - m.LINK_HEIGHT / 2) for z in zs) < 0.004
        straight = float(np.abs(np.degrees(qs)).max()) < 3.0
        out["flat_mm"] = max(abs(z - m.LINK_HEIGHT / 2) for z in zs) * 1000
        if not (flat and straight):
            out["why"] = f"after the split: flat {flat}, straight {straight}"
            return out
        out["ok"] = min(strides_m) >= 0.11
        if not out["ok"]:
            out["why"] = f"shortest stride {min(strides_m):.3f} m"
        return out
    finally:
        p.disconnect(c)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--strides", type=int, default=10)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--lab", action="store_true", help="one body move a stride (the lab's)")
    ap.add_argument("--nominal", action="store_true", help="first run without randomization")
    args = ap.parse_args()
    params = creep.CreepParams(body_moves=1 if args.lab else 2,
                            min_margin=0.0 if args.lab else creep.CreepParams().min_margin)
    rng = np.random.default_rng(args.seed)
    results = []
    t0 = time.time()
    for k in range(args.runs):
        res = one_run(args.strides, params, None if (args.nominal and k == 0) else rng)
        results.append(res)
        s = res.get("strides", [])
        print(f"run {k}: ok={res['ok']} {res['why']} strides mean "
              f"{np.mean(s) if s else float('nan'):.4f} min {min(s) if s else float('nan'):.4f}"
              f" lateral {res.get('lateral_mm', float('nan')):.0f} mm yaw "
              f"{res.get('yaw_deg', float('nan')):.1f} deg measured min margin "
              f"{res.get('measured_min_margin_mm')} mm", flush=True)
    s = [x for r in results for x in r.get("strides", [])]
    r0 = results[0]
    print(f"success {sum(r['ok'] for r in results)}/{len(results)}; stride mean {np.mean(s):.4f}"
          f" m, min {min(s):.4f} m over {len(s)} strides; model stride {r0.get('model_stride')}"
          f" m, model min margin (3 feet) {r0.get('model_min_margin_mm', float('nan')):.1f} mm;"
          f" stand up {r0.get('up_s')} s, stride {r0.get('stride_s', float('nan')):.1f} s, "
          f"lie down {r0.get('down_s')} s; wall {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
