"""The direct biped + biped -> quadruped transition (the paper's future work), planned on
the model (no ROS). :func:`build` writes ``config/keyframes/bipeds_to_quadruped.yaml``.

Start: both snakes standing as bipeds at the end of ``snake_to_biped.yaml`` ([90, 50, 0,
80, 0, 50, 90] deg: feet flat, toes inward, ankles 230 mm apart), side by side and
parallel, snake_b's chain plane 50 mm to snake_a's +y. Standing in the same pose, their
centre links are already in the joined pose (``quadruped.B_IN_A``), so the attachment
engages FIRST, while both stand; then the whole sequence runs joined. The joined pair
stands on four flat feet, a 230 x 100 mm block of soles (four-foot margin 50 mm; lifting
any one foot leaves 39 mm).

The sequence, with the spines at 80 deg until the last phase (stances ``*_bent``):

1. one leg at a time (rr, fr, fl, rl: one side, then the other front first, which keeps
   the three-foot margin highest, 13.3 mm at worst): the ankle tips the toe up (the foot
   pivots on its heel edge: a flat foot toe to toe with the other cannot rise straight:
   the knee and ankle axes lie across the foot, the femur hangs vertical over the heel,
   so a knee or ankle turn moves the heel level at first, and the hip's yaw rolls the
   foot); the knee folds the foot up and forward over the other foot's toe (45 mm up);
   then the leg swings out sideways and unfolds to 50 mm over its quadruped foot spot
   along a path found on a (hip, knee, ankle) grid that keeps the foot 10 mm above the
   ground and clear of every other link (:func:`plan_swing`); it comes down onto its post.
   The body does not move meanwhile (three feet stay planted, flat or on their posts).
2. with the four posts planted where :func:`creep.home_pose` wants them, the body
   pitches level, the spines straighten (80 -> 0 deg) and the body comes down from 143 to
   80 mm (inverse kinematics at ``body_steps`` keyframes), ending in ``home_pose()``.

Model check (:func:`quadruped.check_sequence`): 29.8 s, min margin 13.3 mm (three feet,
the last lift), worst static torque 43 % of stall (snake_a's knee 5 holding the front while
rr swings), peak joint speed 12 % of no-load. Options weighed first: lowering the joined
body onto its centre links is not possible with the feet flat (the knee would need ~150
deg: a flat foot and a flat spine force the coxa level), and flattening the spine on four
flat feet stops at 17-20 deg (knees at their 110 deg limit); stepping from the biped
stance itself needs neither.

The posts land rolled (the hip's yaw axis leans 40 deg with the body), on the lower end of
their lowest line: the targets put that end on the ground (``press`` below it, so that
every placed foot carries load in the world) and the roll goes as the body levels.
"""

from __future__ import annotations

import heapq
import math
import pathlib
from dataclasses import dataclass, field

import numpy as np
import yaml

from . import creep
from . import keyframes as kf
from . import model as m
from . import quadruped as qd

A, B = qd.SNAKE_A, qd.SNAKE_B
UP = np.array([0.0, 0.0, 1.0])
NAME = "bipeds_to_quadruped"
TOUCH = 0.0002  # m: a penetration up to this is two faces touching (the snakes side by side)


def biped_stance() -> np.ndarray:
    """The standing biped: the last keyframe of snake_to_biped.yaml (rad)."""
    return kf.load_sequence("snake_to_biped").keyframes[-1].q()


@dataclass(frozen=True)
class Params:
    home_x: float = -0.02  # m, x of the home body frame in the joined bipeds' body frame
    order: tuple = ("rr", "fr", "fl", "rl")
    toe_up: float = math.radians(18.0)  # ankle turn that tips the toe up
    fold_knee: float = math.radians(40.0)  # knee fold that lifts the foot over the toe
    fold_ankle: float = math.radians(-10.0)
    clearance: float = 0.05  # m, the post this high over its spot before it comes down
    down_steps: int = 2
    press: float = 0.002  # m, the post's target this far below the ground
    body_steps: int = 6
    joint_speed: float = math.radians(40.0)  # rad/s, the largest joint motion's speed
    min_duration: float = 0.4  # s
    hold: float = 0.5  # s, the first keyframe (the joined bipeds, just attached)
    grid: float = math.radians(10.0)  # swing planner grid
    swing_clearance: float = 0.01  # m, the swing foot's lowest point above the ground
    swing_gap: float = 0.003  # m, the swing leg's grid poses this far from its own links
    joint_margin: float = math.radians(2.0)  # kept from the joint limits


# --- model helpers -----------------------------------------------------------------------


def _copy(q):
    return {s: np.array(v, dtype=float) for s, v in q.items()}


def post_contact(q, body, leg: str) -> np.ndarray:
    """The foot post's lowest line: x, y of its middle, z of its lower end (world)."""
    lg = qd.LEGS[leg]
    fr = qd.frames(q[A], q[B], body)[lg.snake][lg.foot]
    pp = qd.post_points(fr, lg.foot, UP)
    c = pp.mean(axis=0)
    c[2] = pp[:, 2].min()
    return c


def foot_low(q, body, leg: str) -> float:
    """Height (m) of the lowest point of the leg's foot above z = 0."""
    lg = qd.LEGS[leg]
    fr = qd.frames(q[A], q[B], body)[lg.snake][lg.foot]
    return float(qd._foot_points(fr, lg.foot, UP)[:, 2].min())


def leg_ik(q, body, leg: str, target, limit: float, iterations: int = 80) -> dict:
    """Damped Newton on the leg's (hip, knee, ankle) (the spine as in q) putting
    :func:`post_contact` at ``target``; joints kept within +-limit. Raises
    QuadrupedError when it does not get within 0.1 mm."""
    lg = qd.LEGS[leg]
    js = list(lg.joints)
    q = _copy(q)
    target = np.asarray(target, dtype=float)
    for _ in range(iterations):
        f = post_contact(q, body, leg)
        e = target - f
        if np.linalg.norm(e) < 1e-8:
            break
        jac = np.zeros((3, 3))
        for k, j in enumerate(js):
            qq = _copy(q)
            qq[lg.snake][j] += 1e-6
            jac[:, k] = (post_contact(qq, body, leg) - f) / 1e-6
        dq = np.linalg.lstsq(jac, e, rcond=None)[0]
        dq *= min(1.0, 0.2 / max(1e-12, float(np.abs(dq).max())))
        q[lg.snake][js] = np.clip(q[lg.snake][js] + dq, -limit, limit)
    err = float(np.linalg.norm(target - post_contact(q, body, leg)))
    if err > 1e-4:
        raise qd.QuadrupedError(f"leg {leg}: no joint angles put its post at "
                                f"{np.round(target, 3).tolist()} ({err * 1000:.1f} mm off)")
    return q


def _leg_links(leg: str) -> list[tuple[str, int]]:
    lg = qd.LEGS[leg]
    return [(lg.snake, i) for i in ((0, 1, 2) if not lg.front else (5, 6, 7))]


def _box(f: np.ndarray, i: int, grow: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centre, axes (3x3, columns), half extents) of link i's collision box, grown."""
    x0, x1 = m.link_span(i)
    c = (f @ np.array([(x0 + x1) / 2.0, 0.0, 0.0, 1.0]))[:3]
    half = np.array([(x1 - x0) / 2.0, m.LINK_WIDTH / 2.0, m.LINK_HEIGHT / 2.0]) + grow
    return c, f[:3, :3], half


def box_overlap(a, b) -> float:
    """Separating-axis overlap of two oriented boxes (m): > 0 the depth they overlap by,
    <= 0 apart (minus a lower bound of the gap)."""
    ca, ra, ha = a
    cb, rb, hb = b
    d = cb - ca
    axes = [ra[:, k] for k in range(3)] + [rb[:, k] for k in range(3)]
    for i in range(3):
        for j in range(3):
            v = np.cross(ra[:, i], rb[:, j])
            n = float(np.linalg.norm(v))
            if n > 1e-6:
                axes.append(v / n)
    best = math.inf
    for ax in axes:
        r = float(ha @ np.abs(ra.T @ ax) + hb @ np.abs(rb.T @ ax))
        best = min(best, r - abs(float(d @ ax)))
    return best


def penetration(q, body, leg: str, own_gap: float = 0.0) -> float:
    """How deep (m) the leg's links reach into another link's box (separating axes; < 0:
    apart, 0: touching, as two snakes' faces side by side), the boxes of the leg's own
    snake grown by ``own_gap``. Links next to each other along a chain (they share a
    joint) and the leg's coxa and femur against its own body links are not compared."""
    fr = qd.frames(q[A], q[B], body)
    mine = _leg_links(leg)
    worst = -math.inf
    for s, i in mine:
        box = _box(fr[s][i], i)
        for s2 in qd.SNAKES:
            for i2, f2 in enumerate(fr[s2]):
                if (s2, i2) in mine or (s2 == s and abs(i2 - i) <= 1):
                    continue
                if s2 == s and {i, i2} <= {1, 2, 3, 4, 5, 6}:
                    continue
                worst = max(worst, box_overlap(box, _box(f2, i2, own_gap if s2 == s else 0)))
    return worst


def segment_clearance(q0, q1, body, leg: str, n: int = 12) -> tuple[float, float]:
    """(lowest foot height, deepest penetration) over the joint-space segment q0 -> q1
    (samples after q0)."""
    low, pen = math.inf, -math.inf
    for t in np.linspace(1.0 / n, 1.0, n):
        qi = {s: q0[s] + t * (q1[s] - q0[s]) for s in q0}
        low = min(low, foot_low(qi, body, leg))
        pen = max(pen, penetration(qi, body, leg))
    return low, pen


def plan_swing(q_from, q_to, body, leg: str, p: Params) -> list[dict]:
    """Keyframes (joint space, straight segments) moving ``leg`` from q_from to q_to with
    the foot at least ``p.swing_clearance`` above the ground and no link in another:
    Dijkstra on a (hip, knee, ankle) grid of ``p.grid`` through q_from (grid poses
    ``p.swing_gap`` from the other links of the leg's snake), then the longest straight
    segments that stay clear (half the clearance, no link in another, 16 samples each)."""
    lg = qd.LEGS[leg]
    s, js = lg.snake, list(lg.joints)
    lim = m.JOINT_LIMIT - p.joint_margin
    # the grid runs through q_from (so the planned path starts there), within the limits
    axes = []
    for j in js:
        q0 = float(q_from[s][j])
        k0 = math.ceil((-lim - q0) / p.grid - 1e-9)
        k1 = math.floor((lim - q0) / p.grid + 1e-9)
        axes.append(q0 + p.grid * np.arange(k0, k1 + 1))
    n = [len(a) for a in axes]

    def q_of(node):
        q = _copy(q_from)
        q[s][js] = [axes[k][node[k]] for k in range(3)]
        return q

    cache: dict = {}

    def free(node) -> bool:
        if node not in cache:
            q = q_of(node)
            cache[node] = (foot_low(q, body, leg) >= p.swing_clearance
                           and penetration(q, body, leg, p.swing_gap) <= TOUCH)
        return cache[node]

    def nearest(q):
        return tuple(int(np.argmin(np.abs(axes[k] - q[s][j]))) for k, j in enumerate(js))

    start, goal = nearest(q_from), nearest(q_to)
    cache[start] = cache[goal] = True
    steps = [(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)
             if (a, b, c) != (0, 0, 0)]
    dist, prev, heap = {start: 0.0}, {}, [(0.0, start)]
    while heap:
        d, u = heapq.heappop(heap)
        if u == goal:
            break
        if d > dist[u]:
            continue
        for st in steps:
            v = tuple(a + b for a, b in zip(u, st))
            if not all(0 <= x < k for x, k in zip(v, n)) or not free(v):
                continue
            nd = d + math.sqrt(sum(x * x for x in st))
            if nd < dist.get(v, math.inf):
                dist[v], prev[v] = nd, u
                heapq.heappush(heap, (nd, v))
    if goal not in dist:
        raise qd.QuadrupedError(f"leg {leg}: no swing keeps the foot "
                                f"{p.swing_clearance * 1000:.0f} mm above the ground")
    path = [goal]
    while path[-1] != start:
        path.append(prev[path[-1]])
    qs = [q_from] + [q_of(x) for x in reversed(path[1:-1])] + [q_to]

    def clear(q0, q1) -> bool:
        low, pen = segment_clearance(q0, q1, body, leg, n=16)
        return low >= p.swing_clearance / 2 and pen <= TOUCH

    out, i = [], 0
    while i < len(qs) - 1:
        j = len(qs) - 1
        while j > i + 1 and not clear(qs[i], qs[j]):
            j -= 1
        if not clear(qs[i], qs[j]):
            raise qd.QuadrupedError(f"leg {leg}: the swing between two grid poses touches")
        out.append(qs[j])
        i = j
    return out


# --- the sequence ------------------------------------------------------------------------


@dataclass
class Plan:
    seq: kf.KeyframeSequence
    notes: list = field(default_factory=list)
    body: np.ndarray | None = None  # the joined bipeds' body frame (world, model)
    home_body: np.ndarray | None = None  # the quadruped's body frame at the end


def build(p: Params = Params()) -> Plan:
    """Plan the transition on the model (takes about a minute: the swing planner)."""
    qb = biped_stance()
    lim = m.JOINT_LIMIT - p.joint_margin
    cur = {A: qb.copy(), B: qb.copy()}
    frames: list = []
    notes: list = []

    def add(qn, stance: str, note: str, dmin: float | None = None) -> None:
        nonlocal cur
        dq = max(float(np.abs(qn[s] - cur[s]).max()) for s in qd.SNAKES)
        dur = max(p.min_duration if dmin is None else dmin, dq / p.joint_speed)
        frames.append(kf.Keyframe(_copy(qn), round(dur, 2), stance))
        notes.append(note)
        cur = _copy(qn)

    add(cur, "four_feet_bent", "the joined bipeds (attached) on four flat feet", p.hold)
    body = qd.base_for_stance(cur[A], cur[B], "four_feet").body
    home_body = m.trans(p.home_x, 0.0, creep.CreepParams().height)
    home = creep.home_pose()
    spots = {leg: post_contact(home, home_body, leg) for leg in qd.LEGS}
    for leg in p.order:
        lg = qd.LEGS[leg]
        s = lg.snake
        lift = f"lift_{leg}_bent"
        q1 = _copy(cur)
        q1[s][lg.ankle] += p.toe_up
        add(q1, lift, f"{leg}: the ankle tips the toe up (the foot on its heel edge)")
        q2 = _copy(cur)
        q2[s][lg.knee] += p.fold_knee
        q2[s][lg.ankle] += p.fold_ankle
        add(q2, lift, f"{leg}: the knee folds the foot up over the other foot's toe")
        seed = _copy(cur)
        seed[s][lg.hip] = (-1.0 if lg.snake == A else 1.0)
        seed[s][lg.knee], seed[s][lg.ankle] = 0.0, 1.2
        above = leg_ik(seed, body, leg, spots[leg] + [0, 0, p.clearance], lim)
        for w in plan_swing(cur, above, body, leg, p):
            add(w, lift, f"{leg}: swing out over its spot")
        for k in range(1, p.down_steps + 1):
            t = k / p.down_steps
            z = p.clearance * (1 - t) - p.press * t
            qn = leg_ik(cur, body, leg, spots[leg] + [0, 0, z], lim)
            add(qn, lift if k < p.down_steps else "four_feet_bent",
                f"{leg}: down onto its post" + ("" if k == p.down_steps else " (half way)"))
    # the body levels, the spines straighten, the body comes down: the posts stay put
    planted = {leg: post_contact(cur, body, leg) for leg in qd.LEGS}
    r0 = body[:3, :3]
    pitch0 = math.atan2(r0[0, 2], r0[0, 0])
    spine0 = {s: cur[s][qd.SPINE] for s in qd.SNAKES}
    for k in range(1, p.body_steps + 1):
        t = k / p.body_steps
        c, sn = math.cos(pitch0 * (1 - t)), math.sin(pitch0 * (1 - t))
        bt = np.eye(4)
        bt[:3, :3] = [[c, 0, sn], [0, 1, 0], [-sn, 0, c]]
        bt[:3, 3] = body[:3, 3] * (1 - t) + home_body[:3, 3] * t
        qn = _copy(cur)
        for s in qd.SNAKES:
            qn[s][qd.SPINE] = spine0[s] * (1 - t)
        for leg in qd.LEGS:
            goal = planted[leg] + [0, 0, p.press * t] if k == p.body_steps else planted[leg]
            qn = leg_ik(qn, bt, leg, goal, lim)
        last = k == p.body_steps
        if last:
            off = max(float(np.abs(qn[s] - home[s]).max()) for s in qd.SNAKES)
            if off > math.radians(0.5):
                raise AssertionError(f"the body move ends {math.degrees(off):.2f} deg off "
                                     "home_pose()")
            qn = _copy(home)
        add(qn, "four_feet" if last else "four_feet_bent",
            "the creep gait's home pose" if last else
            f"body {t:.0%} of the way: pitch, spine and height (posts planted)")
    seq = kf.KeyframeSequence(NAME, tuple(frames), "linear", qd.SNAKES)
    return Plan(seq, notes, body, home_body)


def swing_report(plan: Plan) -> dict:
    """Per leg, (lowest foot height, deepest penetration) over its swing keyframes (m),
    on the model with the body where the sequence holds it."""
    seq, out = plan.seq, {}
    ks = seq.keyframes
    for i in range(1, len(ks)):
        st = ks[i].stance or ""
        leg = qd.lifted_leg(st)
        if leg is None or qd.lifted_leg(ks[i - 1].stance) != leg:
            continue
        q0 = {s: ks[i - 1].q(s) for s in qd.SNAKES}
        q1 = {s: ks[i].q(s) for s in qd.SNAKES}
        low, pen = segment_clearance(q0, q1, plan.body, leg, n=6)
        lo0, pe0 = out.get(leg, (math.inf, -math.inf))
        out[leg] = (min(lo0, low), max(pe0, pen))
    return out


def to_yaml(plan: Plan) -> str:
    lines = ["# The direct biped + biped -> quadruped transition (the paper's future work),",
             "# generated by requbis_ros.core.bipeds_to_quadruped.build() (see its docstring):",
             "# python -m requbis_ros.core.bipeds_to_quadruped",
             "# START: both bipeds at the end of snake_to_biped.yaml side by side, snake_b's",
             "# chain plane 50 mm at snake_a's +y: their centre links are in the joined pose.",
             "# ATTACH BEFORE KEYFRAME 0 (the rack engages while both stand): the whole",
             "# sequence runs joined (stop gaits -> attach -> these keyframes).",
             "# Stances *_bent: the spines (joint_3) free; the rest as four_feet / lift_<leg>.",
             "# Angles in degrees, joint_0..6 per snake (snake_b's yaw joints 2, 4 mirror).",
             "# Checked with requbis_ros.core.quadruped.check_sequence; played in the DIRECT",
             "# world by test/test_sim_bipeds_to_quadruped.py."]
    data = {"name": plan.seq.name, "interpolation": plan.seq.interpolation, "keyframes": []}
    for key, note in zip(plan.seq.keyframes, plan.notes):
        data["keyframes"].append({
            "note": note, "duration": float(key.duration), "stance": key.stance,
            "angles_deg": {s: [round(float(math.degrees(v)), 2) for v in key.q(s)]
                           for s in qd.SNAKES}})
    body = yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=100)
    return "\n".join(lines) + "\n" + body


def main() -> None:  # pragma: no cover - generation tool
    plan = build()
    path = pathlib.Path(kf.KEYFRAME_DIR) / f"{NAME}.yaml"
    path.write_text(to_yaml(plan))
    seq = kf.load_sequence(NAME)
    qb = biped_stance()
    rep = qd.check_sequence(seq, start={A: qb, B: qb}, start_stance="four_feet_bent")
    print(f"wrote {path}: {len(seq.keyframes)} keyframes, {seq.duration:.1f} s; min margin "
          f"{rep.min_margin * 1000:.1f} mm, worst torque {rep.worst_torque_ratio:.0%} "
          f"{rep.worst_torque}, peak speed {rep.worst_speed_ratio:.0%}")
    for leg, (low, pen) in swing_report(plan).items():
        print(f"  {leg}: swing foot >= {low * 1000:.1f} mm, deepest {pen * 1000:.1f} mm")


if __name__ == "__main__":  # pragma: no cover
    main()
