"""Benchmarks of the legged modes in a DIRECT PyBullet world, judged by ground truth.

    python -m requbis_ros.bench --only legged      # (make bench runs it with the rest)

- ``quadruped.stride_m`` (mean over 10 creep strides) and ``quadruped.min_margin_m`` (the
  model's minimum static margin over those strides, three feet down), nominal world;
- ``biped.steps_without_fall`` over an attempt of 20 steps (a fall: base roll or pitch past
  45 deg off the model's stance, or a link other than a foot on the ground) and
  ``biped.step_m`` (the feet's midpoint per step along the walk, the chain's direction
  from foot A to foot B);
- ``transform.<name>.success_rate`` and ``transform.<name>.duration_s`` for snake_to_biped,
  biped_to_snake, snakes_to_quadruped and quadruped_to_snakes, each over 10 runs with the
  friction and every link's mass scaled randomly by +-10 % (seeded). A run succeeds when
  it does not fall and ends as it should: a biped on its two feet only with both feet flat;
  a snake lying flat and straight; a quadruped on its four feet only, body level; two
  snakes lying flat and straight after the split. The duration is the sequence's (the
  keyframes' timing; the world follows it at the servos' real limits).
"""

from __future__ import annotations

import math

import numpy as np
import pybullet as p

from requbis_ros.core import biped, creep
from requbis_ros.core import keyframes as kf
from requbis_ros.core import model as m
from requbis_ros.core import quadruped as qd
from requbis_sim import keyframe_runner as kr
from requbis_sim import quadruped_runner as qr
from requbis_sim.world import World, random_variation

SEED = 20261214


def _lying_flat(world: World, snakes) -> bool:
    for s in snakes:
        if np.abs(np.degrees(world.joint_positions(s))).max() > 3.0:
            return False
        if any(abs(kr.link_transform(world, s, i)[2, 3] - m.LINK_HEIGHT / 2) > 0.004
               for i in range(m.N_LINKS)):
            return False
    return True


def biped_transforms(rng: np.random.Generator | None) -> dict:
    """One run of snake -> biped -> snake: {name: (ok, duration, why)}."""
    c = p.connect(p.DIRECT)
    try:
        fric, masses = random_variation(rng, ["snake_a"])
        w = World.create(c, snakes=["snake_a"], lateral_friction=fric)
        if masses:
            w.scale_masses("snake_a", masses["snake_a"])
        kr.place(w, "snake_a", np.zeros(m.N_JOINTS), "lying")
        w.step(60)
        out = {}
        up = kf.load_sequence("snake_to_biped")
        r = kr.run_sequence(w, "snake_a", up, settle=0.5)
        e = r.final
        ok = (not r.fell and e.contacts == {0, 7} and max(e.tilt_a, e.tilt_b) < math.radians(3))
        why = r.fall_reason or ("" if ok else f"ends on links {sorted(e.contacts)}")
        out["snake_to_biped"] = (ok, up.duration, why)
        if not ok:
            out["biped_to_snake"] = (False, 0.0, "not standing")
            return out
        down = kf.load_sequence("biped_to_snake")
        r = kr.run_sequence(w, "snake_a", down, settle=0.5, start_stance="both_feet")
        ok = not r.fell and _lying_flat(w, ["snake_a"])
        out["biped_to_snake"] = (ok, down.duration, r.fall_reason or ("" if ok else "not flat"))
        return out
    finally:
        p.disconnect(c)


def quadruped_run(rng: np.random.Generator | None, strides: int = 0) -> dict:
    """Snakes -> quadruped, ``strides`` creep strides, quadruped -> snakes."""
    c = p.connect(p.DIRECT)
    out: dict = {}
    try:
        fric, masses = random_variation(rng, qd.SNAKES)
        w = qr.make_world(c, lateral_friction=fric, mass_scale=masses)
        w.step(60)
        up = kf.load_sequence("snakes_to_quadruped")
        try:
            qr.join(w)
        except ValueError as e:
            out["snakes_to_quadruped"] = (False, up.duration, f"attach: {e}")
            return out
        r = qr.run_sequence(w, up, settle=1.0)
        e = r.final
        ok = (not r.fell and e.feet() == tuple(sorted(qd.LEGS)) and not e.non_feet()
              and e.tilt < math.radians(3))
        out["snakes_to_quadruped"] = (ok, up.duration, r.fall_reason or (
            "" if ok else f"feet {e.feet()}, others {e.non_feet()}"))
        if not ok:
            return out
        params = creep.CreepParams()
        cycles = [creep.creep_cycle(params, check=False)[0],
                  creep.creep_cycle(creep.mirrored(params), check=False)[0]]
        heading = e.body[:3, 0] * np.array([1.0, 1.0, 0.0])
        heading /= np.linalg.norm(heading)
        pos, steps = [e.centre()], []
        for k in range(strides):
            r = qr.run_sequence(w, cycles[k % 2], settle=0.0, check=False,
                                start_stance="four_feet", start=creep.home_pose(params))
            pos.append(r.final.centre())
            steps.append(float((pos[-1] - pos[-2]) @ heading))
            if r.fell:
                out["creep_fell"] = f"stride {k}: {r.fall_reason}"
                return out
        out["strides"] = steps
        down = kf.load_sequence("quadruped_to_snakes")
        r = qr.run_sequence(w, down, settle=1.0, start_stance="four_feet")
        if r.fell:
            out["quadruped_to_snakes"] = (False, down.duration, r.fall_reason)
            return out
        qr.split(w)
        w.step(120)
        ok = _lying_flat(w, qd.SNAKES)
        out["quadruped_to_snakes"] = (ok, down.duration, "" if ok else "not flat and straight")
        return out
    finally:
        p.disconnect(c)


def bench_biped_walk(steps: int = 20) -> dict:
    """An attempt of ``steps`` biped steps from the walking stance, nominal world."""
    c = p.connect(p.DIRECT)
    try:
        w = World.create(c, snakes=["snake_a"])
        kr.place(w, "snake_a", np.zeros(m.N_JOINTS), "lying")
        w.step(60)
        r = kr.run_sequence(w, "snake_a", kf.load_sequence("snake_to_biped"), settle=0.5)
        if r.fell:
            return {"biped.steps_without_fall": 0.0, "biped.step_m": 0.0}
        seq, labels = biped.walk_sequence(biped.WalkParams(steps=steps))
        start = kr.link_transform(w, "snake_a", 0), kr.link_transform(w, "snake_a", 7)
        r = kr.run_sequence(w, "snake_a", seq, settle=0.5, check=False,
                            start_stance="both_feet")
        ends = np.cumsum([k.duration for k in seq.keyframes])
        # a step is done when its last keyframe ("centre") is reached before any fall
        done = [int(lab.split()[1].rstrip(":")) for lab, t in zip(labels, ends)
                if lab.endswith("centre") and (not r.fell or t <= r.fall_time)]
        n = len(done)
        end = kr.link_transform(w, "snake_a", 0), kr.link_transform(w, "snake_a", 7)
        mid0 = (start[0][:3, 3] + start[1][:3, 3]) / 2
        mid1 = (end[0][:3, 3] + end[1][:3, 3]) / 2
        # forward: the sidestep walks along the chain, towards foot B's side
        fwd = (start[1][:3, 3] - start[0][:3, 3]) * np.array([1.0, 1.0, 0.0])
        fwd /= np.linalg.norm(fwd)
        return {"biped.steps_without_fall": float(n),
                "biped.step_m": float((mid1 - mid0) @ fwd) / max(n, 1)}
    finally:
        p.disconnect(c)


def bench_legged(runs: int = 10, strides: int = 10) -> dict:
    out: dict = {}
    nominal = quadruped_run(None, strides)
    if "strides" in nominal:
        out["quadruped.stride_m"] = float(np.mean(nominal["strides"]))
        out["quadruped.min_stride_m"] = float(np.min(nominal["strides"]))
    out["quadruped.min_margin_m"] = float(
        creep.creep_cycle(creep.CreepParams())[1].check.min_margin_three)
    out.update(bench_biped_walk())
    rng = np.random.default_rng(SEED)
    results: dict[str, list] = {}
    for _ in range(runs):
        for name, res in {**biped_transforms(rng), **quadruped_run(rng)}.items():
            if isinstance(res, tuple):
                results.setdefault(name, []).append(res)
    for name in ("snake_to_biped", "biped_to_snake", "snakes_to_quadruped",
                 "quadruped_to_snakes"):
        res = results.get(name, [])
        out[f"transform.{name}.success_rate"] = (sum(ok for ok, _, _ in res) / runs)
        out[f"transform.{name}.duration_s"] = float(np.mean([d for _, d, _ in res])) if res \
            else math.nan
        why = sorted({w for ok, _, w in res if not ok})
        if why:
            print(f"[bench] {name} failures: {why}", flush=True)
    return out
