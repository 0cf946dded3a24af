"""Keyframe sequences: YAML files, validation, interpolation and pre-run checks (no ROS).

A sequence file (``config/keyframes/*.yaml``)::

    name: snake_to_biped
    interpolation: linear          # linear (the paper) | minimum_jerk | smoothstep
    keyframes:
      - duration: 2.0              # s to move from the previous keyframe into this one (> 0)
        stance: lying              # optional: lying | foot_a | foot_b | both_feet
        angles_deg: [90, 0, 0, 5, 0, 0, 90]   # joint_0..joint_6, all seven
      - duration: 2.0
        angles_deg: {joint_0: 64, joint_1: 0, joint_2: 0, joint_3: 65, joint_4: 0,
                     joint_5: 0, joint_6: 100}  # or a mapping naming every joint

``angles_deg`` may also map snake names to such a list or mapping (sequences for several
snakes). A keyframe's ``stance`` names what rests on the ground at that keyframe and
during the motion from it to the next keyframe (so a keyframe that lands on the feet
says ``both_feet`` and the motion into it is still checked with the stance before it);
without one the previous keyframe's stance carries on; before keyframe 0 it is
``start_stance`` (default ``lying``). ``lying`` is not checked for stability; the
standing stances are. A two-snake (quadruped) sequence may also use the stances
``four_feet`` and ``lift_<fl|fr|rl|rr>``; it is checked by
:func:`requbis_ros.core.quadruped.check_sequence`, and :func:`check_sequence` refuses it.

Before a sequence runs, :func:`check_sequence` samples it (every keyframe and the
interpolated poses between them at a fine step) against the joint limits, the servos'
speed, the static stability margin with the base pose that puts the stance on the ground
(:func:`base_for_stance`) and the static gravity torques against the servos' stall
torque. A failure raises :class:`KeyframeCheckError` naming the keyframe and the reason.
"""

from __future__ import annotations

import functools
import math
import pathlib
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
import yaml

from . import model as m
from . import stability as st

STANCES = ("lying", "foot_a", "foot_b", "both_feet")
STANDING = ("foot_a", "foot_b", "both_feet")
# Two snakes joined into a quadruped (requbis_ros.core.quadruped, which checks them):
# all four feet down, or the named leg lifted (front/rear, left/right); the ``_bent``
# twins leave the spine joints free (the joined bipeds on the way to the quadruped).
QUADRUPED_STANCES = tuple(s + bent for bent in ("", "_bent")
                          for s in ("four_feet", "lift_fl", "lift_fr", "lift_rl", "lift_rr"))
INTERPOLATIONS = ("linear", "minimum_jerk", "smoothstep")
# Peak of d/ds of the time profile (the factor on |dq| / T for the peak joint speed).
PEAK_RATE = {"linear": 1.0, "minimum_jerk": 1.875, "smoothstep": 1.5}
DEFAULT_SNAKE = "*"
FOOT_A, FOOT_B = 0, m.N_LINKS - 1
KEYFRAME_DIR = pathlib.Path(__file__).resolve().parents[2] / "config" / "keyframes"


class KeyframeError(ValueError):
    """A sequence file or mapping that is not a valid sequence; the message says why."""


class KeyframeCheckError(ValueError):
    """A valid sequence refused by the pre-run checks, at keyframe ``index``."""

    def __init__(self, index: int, reason: str, time: float | None = None):
        self.index, self.reason, self.time = index, reason, time
        at = "" if time is None else f" (t = {time:.3f} s into the sequence)"
        super().__init__(f"keyframe {index}{at}: {reason}")


@dataclass(frozen=True)
class Keyframe:
    angles: Mapping[str, np.ndarray]  # snake name (or DEFAULT_SNAKE) -> (7,) rad
    duration: float  # s
    stance: str | None = None

    def q(self, snake: str = DEFAULT_SNAKE) -> np.ndarray:
        if snake in self.angles:
            return self.angles[snake]
        if DEFAULT_SNAKE in self.angles:
            return self.angles[DEFAULT_SNAKE]
        raise KeyError(f"keyframe has no angles for snake {snake!r}")


@dataclass(frozen=True)
class KeyframeSequence:
    name: str
    keyframes: tuple[Keyframe, ...]
    interpolation: str = "linear"
    snakes: tuple[str, ...] = (DEFAULT_SNAKE,)

    @property
    def duration(self) -> float:
        return float(sum(k.duration for k in self.keyframes))

    def stances(self) -> list[str | None]:
        """The stance in force for each keyframe (carried over when not given)."""
        out, cur = [], None
        for k in self.keyframes:
            cur = k.stance if k.stance is not None else cur
            out.append(cur)
        return out

    def times(self) -> np.ndarray:
        """Arrival time of each keyframe from the sequence start (the start pose at 0)."""
        return np.cumsum([k.duration for k in self.keyframes])

    def stance_at(self, t: float, start_stance: str | None = "lying") -> str | None:
        """The stance in force at time t (see the module doc)."""
        i, s = self.locate(t)
        stances = self.stances()
        if s >= 1.0:
            return stances[i]
        return start_stance if i == 0 else stances[i - 1]

    def sample(self, t: float, start: np.ndarray | None = None,
               snake: str = DEFAULT_SNAKE) -> np.ndarray:
        """Joint angles at time t; the motion into keyframe 0 starts from ``start``
        (default: keyframe 0 itself, i.e. the sequence starts at keyframe 0)."""
        i, s = self.locate(t)
        q1 = self.keyframes[i].q(snake)
        if i == 0:
            q0 = q1 if start is None else np.asarray(start, dtype=float)
        else:
            q0 = self.keyframes[i - 1].q(snake)
        return q0 + profile(s, self.interpolation) * (q1 - q0)

    def locate(self, t: float) -> tuple[int, float]:
        """(keyframe index being moved into, phase 0..1 of that segment) at time t."""
        ends = self.times()
        if t >= ends[-1]:
            return len(self.keyframes) - 1, 1.0
        i = int(np.searchsorted(ends, t, side="right"))
        t0 = 0.0 if i == 0 else ends[i - 1]
        return i, max(0.0, (t - t0) / self.keyframes[i].duration)


def profile(s: float, kind: str = "linear") -> float:
    """Time-scaling 0..1 -> 0..1: linear, smoothstep (3s^2 - 2s^3) or minimum jerk."""
    s = min(1.0, max(0.0, float(s)))
    if kind == "linear":
        return s
    if kind == "smoothstep":
        return s * s * (3.0 - 2.0 * s)
    if kind == "minimum_jerk":
        return s**3 * (10.0 - 15.0 * s + 6.0 * s * s)
    raise KeyframeError(f"unknown interpolation {kind!r}; use one of {list(INTERPOLATIONS)}")


def profile_rate(s: float, kind: str = "linear") -> float:
    """d profile / d s: the speed of the time-scaling at phase s (0 outside 0..1)."""
    if not 0.0 <= s <= 1.0:
        return 0.0
    if kind == "linear":
        return 1.0
    if kind == "smoothstep":
        return 6.0 * s * (1.0 - s)
    if kind == "minimum_jerk":
        return 30.0 * s * s * (1.0 - s) ** 2
    raise KeyframeError(f"unknown interpolation {kind!r}; use one of {list(INTERPOLATIONS)}")


@dataclass(frozen=True)
class CycleGait:
    """A keyframe sequence played over and over as a gait (biped walking, quadruped
    creep): gait time tau runs through the sequence modulo its duration, each period
    moving from the last keyframe (the pose the cycle starts and ends in) through the
    others. Duck-types :class:`requbis_ros.core.gaits.SinusoidGait` for
    :class:`requbis_ros.core.gait_motion.SnakeMotion`: ``angles``, ``velocities``,
    ``period``. ``snake`` picks that snake's angles in a two-snake sequence."""

    seq: KeyframeSequence
    snake: str = DEFAULT_SNAKE

    def __post_init__(self):
        first = self.seq.keyframes[0]
        if len(self.seq.keyframes) < 2 or first.duration <= 0:
            raise KeyframeError(f"{self.seq.name}: a cycle needs two keyframes or more")

    def start_pose(self) -> np.ndarray:
        return self.seq.keyframes[-1].q(self.snake)

    def period(self) -> float:
        return self.seq.duration

    def angles(self, tau: float) -> np.ndarray:
        return self.seq.sample(float(tau) % self.period(), self.start_pose(), self.snake)

    def velocities(self, tau: float) -> np.ndarray:
        i, s = self.seq.locate(float(tau) % self.period())
        k = self.seq.keyframes
        q0 = self.start_pose() if i == 0 else k[i - 1].q(self.snake)
        rate = profile_rate(s, self.seq.interpolation) / k[i].duration
        return rate * (k[i].q(self.snake) - q0)


def sampled(seq: KeyframeSequence, start: np.ndarray | None = None,
            snake: str = DEFAULT_SNAKE, period: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """(times, positions) of ``seq`` every ``period`` s from the start pose, ending exactly
    at the last keyframe: the points of a JointTrajectory that plays it (the first point
    at ``period``; the driver interpolates from the pose it holds)."""
    if period <= 0:
        raise ValueError(f"period must be > 0, got {period}")
    n = max(1, int(math.ceil(seq.duration / period - 1e-9)))
    times = np.minimum(np.arange(1, n + 1) * period, seq.duration)
    return times, np.array([seq.sample(t, start, snake) for t in times])


def stance_tilt(q, candidates: Sequence[str | None], link: int,
                measured_rotation: np.ndarray) -> float | None:
    """Angle (rad) between the vertical seen from link ``link`` as measured (its world
    rotation, 3x3) and as the model gives it for joint angles q resting in one of the
    standing ``candidates`` (the body's roll/pitch off the stance; yaw does not count), or
    None when the model has no standing pose for q among them."""
    _, pose = resolve_stance(q, candidates)
    if pose is None:
        return None
    model_r = m.link_frames(q, pose.base)[link][:3, :3]
    up_model, up_meas = model_r[2, :], np.asarray(measured_rotation, dtype=float)[2, :]
    return math.acos(min(1.0, max(-1.0, float(up_model @ up_meas))))


# --- parsing ---------------------------------------------------------------------------

_JOINT_KEYS = tuple(f"joint_{i}" for i in range(m.N_JOINTS))


def _angles(where: str, value) -> np.ndarray:
    if isinstance(value, Mapping):
        keys = {str(k) for k in value}
        unknown = sorted(k for k in keys if k not in _JOINT_KEYS and not _is_prefixed_joint(k))
        if unknown:
            raise KeyframeError(f"{where}: unknown joints {unknown}; expected joint_0..joint_6")
        norm = {_joint_key(str(k)): v for k, v in value.items()}
        missing = [k for k in _JOINT_KEYS if k not in norm]
        if missing:
            raise KeyframeError(f"{where}: missing values for {missing}")
        values = [norm[k] for k in _JOINT_KEYS]
    elif isinstance(value, (list, tuple)):
        if len(value) != m.N_JOINTS:
            raise KeyframeError(f"{where}: {len(value)} angles, need {m.N_JOINTS} (joint_0..6)")
        values = list(value)
    else:
        raise KeyframeError(f"{where}: angles_deg must be a list of 7 or a joint mapping")
    out = []
    for j, v in enumerate(values):
        if v is None or isinstance(v, bool):
            raise KeyframeError(f"{where}: joint_{j} has no value")
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise KeyframeError(f"{where}: joint_{j} = {v!r} is not a number") from None
        if not math.isfinite(f):
            raise KeyframeError(f"{where}: joint_{j} is not finite")
        out.append(math.radians(f))
    return np.array(out)


def _is_prefixed_joint(k: str) -> bool:
    head, _, tail = k.rpartition("_joint_")
    return bool(head) and tail.isdigit() and int(tail) < m.N_JOINTS


def _joint_key(k: str) -> str:
    return k if k in _JOINT_KEYS else "joint_" + k.rpartition("_joint_")[2]


def parse_sequence(data: Mapping, name: str = "sequence") -> KeyframeSequence:
    """A sequence from its YAML mapping, or KeyframeError with the reason."""
    if not isinstance(data, Mapping):
        raise KeyframeError(f"{name}: a sequence must be a mapping")
    allowed = {"name", "interpolation", "keyframes", "description", "notes"}
    extra = sorted(set(map(str, data)) - allowed)
    if extra:
        raise KeyframeError(f"{name}: unknown keys {extra}")
    name = str(data.get("name", name))
    interp = str(data.get("interpolation", "linear"))
    if interp not in INTERPOLATIONS:
        raise KeyframeError(f"{name}: unknown interpolation {interp!r}; "
                            f"use one of {list(INTERPOLATIONS)}")
    raw = data.get("keyframes")
    if not isinstance(raw, list) or not raw:
        raise KeyframeError(f"{name}: needs a non-empty list 'keyframes'")
    frames, snakes = [], None
    for i, kf in enumerate(raw):
        where = f"{name}: keyframe {i}"
        if not isinstance(kf, Mapping):
            raise KeyframeError(f"{where}: must be a mapping")
        extra = sorted(set(map(str, kf)) - {"duration", "stance", "angles_deg", "note"})
        if extra:
            raise KeyframeError(f"{where}: unknown keys {extra}")
        if "duration" not in kf:
            raise KeyframeError(f"{where}: missing duration")
        try:
            dur = float(kf["duration"])
        except (TypeError, ValueError):
            raise KeyframeError(f"{where}: duration {kf['duration']!r} is not a number") from None
        if not math.isfinite(dur) or dur <= 0.0:
            raise KeyframeError(f"{where}: duration must be > 0 s, got {kf['duration']!r}")
        stance = kf.get("stance")
        if stance is not None and stance not in STANCES + QUADRUPED_STANCES:
            raise KeyframeError(f"{where}: unknown stance {stance!r}; "
                                f"use one of {list(STANCES + QUADRUPED_STANCES)}")
        if "angles_deg" not in kf:
            raise KeyframeError(f"{where}: missing angles_deg")
        a = kf["angles_deg"]
        if isinstance(a, Mapping) and a and all(isinstance(v, (list, tuple, Mapping))
                                                for v in a.values()):
            angles = {str(s): _angles(f"{where} ({s})", v) for s, v in a.items()}
        else:
            angles = {DEFAULT_SNAKE: _angles(where, a)}
        keys = tuple(sorted(angles))
        if snakes is None:
            snakes = keys
        elif keys != snakes:
            raise KeyframeError(f"{where}: snakes {list(keys)} differ from keyframe 0's "
                                f"{list(snakes)}")
        frames.append(Keyframe(angles, dur, stance))
    return KeyframeSequence(name, tuple(frames), interp, snakes)


def load_sequence(path_or_name) -> KeyframeSequence:
    """Load ``config/keyframes/<name>.yaml`` (a bare name) or a path."""
    path = pathlib.Path(path_or_name)
    if not path.suffix:
        path = KEYFRAME_DIR / f"{path_or_name}.yaml"
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as e:
        raise KeyframeError(f"cannot read {path}: {e}") from None
    except yaml.YAMLError as e:
        raise KeyframeError(f"{path}: not valid YAML: {e}") from None
    return parse_sequence(data, path.stem)


# --- base pose for a stance -----------------------------------------------------------


_POST_ANGLES = np.radians([-90.0, -45.0, 0.0, 45.0, 90.0])


def support_corners(frames: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Per link, the points of its collision shape that can bear on the ground (world).

    A middle link: the 8 corners of its box. A foot: the 4 corners of its box at the
    ankle end, and its rounded post (a cylinder of radius LINK_HEIGHT / 2 across the
    body, as in the URDF) as 5 points on each of its two end circles, from the bottom
    face round the tip to the top face; the post's bottom and top points lie in the
    foot's flat faces, so a flat foot bears on 4 corners of a face.
    """
    out = []
    r = m.LINK_HEIGHT / 2.0
    hw, hh = m.LINK_WIDTH / 2.0, m.LINK_HEIGHT / 2.0
    for i, f in enumerate(frames):
        x0, x1 = m.link_span(i)
        if i in (FOOT_A, FOOT_B):
            heel, tip, out_dir = (x1, x0 + r, -1.0) if i == FOOT_A else (x0, x1 - r, 1.0)
            pts = [[heel, y, z] for y in (-hw, hw) for z in (-hh, hh)]
            pts += [[tip + out_dir * r * math.cos(a), y, r * math.sin(a)]
                    for y in (-hw, hw) for a in _POST_ANGLES]
            local = np.hstack([np.array(pts), np.ones((len(pts), 1))])
        else:
            local = np.array([[x, y, z, 1.0] for x in (x0, x1) for y in (-hw, hw)
                              for z in (-hh, hh)])
        out.append((f @ local.T).T[:, :3])
    return out


def _rotation_onto_z(n: np.ndarray) -> np.ndarray:
    """Smallest rotation taking unit vector n onto +z."""
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(n, z)
    c = float(n @ z)
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = v / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    ang = math.atan2(s, c)
    return np.eye(3) + math.sin(ang) * kx + (1 - math.cos(ang)) * kx @ kx


@functools.lru_cache(maxsize=8)
def _triples(n: int) -> np.ndarray:
    """All index triples a < b < c < n."""
    return np.array([(a, b, c) for a in range(n) for b in range(a + 1, n)
                     for c in range(b + 1, n)])


@dataclass(frozen=True)
class StancePose:
    base: np.ndarray  # 4x4 world transform of link_0 with the stance on z = 0
    contacts: np.ndarray  # (k, 3) corners on the ground
    contact_links: tuple[int, ...]
    gap: float  # m, how far the stance links that should touch are above the ground (0 = all)


def base_for_stance(q, stance: str, xy_yaw: tuple[float, float, float] = (0.0, 0.0, 0.0),
                    tolerance: float = 0.002) -> StancePose:
    """link_0's world transform that rests the robot on z = 0 in the given stance.

    The ground is a plane under the body that touches the stance links:
    ``foot_a`` / ``foot_b``: a flat face of that foot (all four corners of the face), and no
    other link below it; ``both_feet``: a plane that touches both feet and has the whole
    body above it (a face of the body's convex hull through corners of both feet), the
    flattest for the feet; ``lying``: the plane under the body supporting the CoM (the
    face of the hull with the most contact corners). Brute force over planes through
    three corners of the stance links, so no solver state and no initial guess.
    ``xy_yaw`` places the result: the stance links' contact centroid at (x, y) and the
    body's heading (link_0's x axis projected) at yaw. Raises ValueError when no plane
    fits (e.g. both_feet with the feet at different heights the body cannot lean onto).
    """
    if stance not in STANCES:
        raise ValueError(f"unknown stance {stance!r}")
    q = np.asarray(q, dtype=float)
    frames = m.link_frames(q)
    corners = support_corners(frames)
    allpts = np.vstack(corners)
    owner = np.concatenate([np.full(len(c), i) for i, c in enumerate(corners)])
    if stance == "foot_a":
        want = (FOOT_A,)
    elif stance == "foot_b":
        want = (FOOT_B,)
    elif stance == "both_feet":
        want = (FOOT_A, FOOT_B)
    else:
        want = tuple(range(m.N_LINKS))
    com = m.centre_of_mass(q)
    if stance in ("foot_a", "foot_b"):
        # the two flat faces of the foot (local z = -h and z = +h), normal into the body
        f = frames[want[0]]
        hh = m.LINK_HEIGHT / 2.0
        normals = np.array([f[:3, 2], -f[:3, 2]])
        p0 = np.array([f[:3, 3] - hh * f[:3, 2], f[:3, 3] + hh * f[:3, 2]])
    else:
        cand = np.vstack([corners[i] for i in want])
        if stance == "lying":  # the lowest corners of the hull are enough candidates
            cand = cand[np.argsort(cand[:, 2])[:16]]
        idx = _triples(len(cand))
        p0, p1, p2 = cand[idx[:, 0]], cand[idx[:, 1]], cand[idx[:, 2]]
        normals = np.cross(p1 - p0, p2 - p0)
        norm = np.linalg.norm(normals, axis=1)
        ok = norm > 1e-9
        normals, p0 = normals[ok] / norm[ok, None], p0[ok]
    dist = (allpts @ normals.T).T - np.einsum("pj,pj->p", p0, normals)[:, None]
    flip = dist.sum(axis=1) < 0  # orient each normal so that the body lies on its + side
    normals[flip] *= -1
    dist[flip] *= -1
    touching_all = dist <= tolerance
    valid = dist.min(axis=1) >= -tolerance
    on_a = touching_all[:, owner == FOOT_A].sum(axis=1)
    on_b = touching_all[:, owner == FOOT_B].sum(axis=1)
    others = touching_all[:, (owner != FOOT_A) & (owner != FOOT_B)].sum(axis=1)
    if stance == "foot_a":
        valid &= (on_a >= 4) & (on_b == 0) & (others == 0)
    elif stance == "foot_b":
        valid &= (on_b >= 4) & (on_a == 0) & (others == 0)
    elif stance == "both_feet":
        valid &= (on_a > 0) & (on_b > 0) & (others == 0)
    count = touching_all.sum(axis=1)
    best = None
    seen = set()
    cand_k = np.nonzero(valid)[0]
    if stance in ("both_feet", "lying") and len(cand_k) > 48:
        # the planes with the most corners on the ground first: the rest cannot win on
        # flatness, and a tilted plane through few corners is not how the robot rests
        cand_k = cand_k[np.argsort(-count[cand_k], kind="stable")[:48]]
    for k in cand_k:
        n = normals[k]
        key = tuple(np.round(n, 4)) + (round(float(n @ p0[k]), 4),)
        if key in seen:
            continue
        seen.add(key)
        touching = touching_all[k]
        pts = allpts[touching]
        r = _rotation_onto_z(n)  # margin of the CoM over these contacts in the plane's frame
        flat = (r @ (pts - p0[k]).T).T
        c2 = r @ (com - p0[k])
        mg = st.margin(c2[:2], st.convex_hull(flat[:, :2]))
        if stance == "lying":
            score = (1 if mg > 0 else 0, int(count[k]), mg)
        elif stance == "both_feet":  # a stable rest, the flattest for the feet, then margin
            score = (1 if mg > 0 else 0, int(count[k]), mg)
        else:
            score = (mg,)
        if best is None or score > best[0]:
            best = (score, n, p0[k], touching)
    if best is None:
        raise ValueError(f"no ground plane puts the stance {stance!r} on the ground for this pose")
    _, n, p, touching = best
    r = _rotation_onto_z(n)
    t = np.eye(4)
    t[:3, :3] = r
    t[:3, 3] = -r @ p
    pts = (t[:3, :3] @ allpts.T).T + t[:3, 3]
    # place: stance contact centroid at (x, y), heading at yaw
    x, y, yaw = xy_yaw
    heading = t[:3, :3] @ np.array([1.0, 0.0, 0.0])
    cur = math.atan2(heading[1], heading[0]) if np.hypot(heading[0], heading[1]) > 1e-6 else 0.0
    rz = m.rot_z(yaw - cur)
    t = rz @ t
    pts = (rz[:3, :3] @ pts.T).T
    cen = pts[touching].mean(axis=0)
    t[:2, 3] += np.array([x, y]) - cen[:2]
    pts[:, :2] += np.array([x, y]) - cen[:2]
    pts[:, 2] = np.where(np.abs(pts[:, 2]) < tolerance, np.maximum(pts[:, 2], 0.0), pts[:, 2])
    contact_links = tuple(sorted(set(owner[touching].tolist())))
    gap = 0.0
    return StancePose(t, pts[touching], contact_links, gap)


def resolve_stance(q, candidates: Sequence[str | None]) -> tuple[str | None, StancePose | None]:
    """The stance among ``candidates`` the robot rests in at q, with its base pose.

    One foot flat with the other in the air comes first (it is what happens when the
    other foot is off the ground), then both feet, then lying (whose pose is not needed
    for the checks: (``lying``, None)). (None, None) when no candidate fits.
    """
    order = ("foot_a", "foot_b", "both_feet")
    for stance in sorted({c for c in candidates if c in STANDING}, key=order.index):
        try:
            return stance, base_for_stance(q, stance)
        except ValueError:
            pass
    if any(c not in STANDING for c in candidates):
        return "lying", None
    return None, None


# --- static torques -------------------------------------------------------------------


def _gravity_torques_fixed(frames, masses, coms, fixed: int, extra=()) -> np.ndarray:
    """Joint torques holding the links on the free side of each joint against gravity,
    with link ``fixed`` (0 or 7) held by the ground; ``extra`` = [(point, force)] on links
    (attributed to the side of the joint they lie on, by link index)."""
    g = np.array([0.0, 0.0, -9.81])
    coms_a = np.asarray(coms)
    tau = np.zeros(m.N_JOINTS)
    for j in range(m.N_JOINTS):
        # joint j joins link j and link j+1; its axis is link_{j+1}'s frame axis
        fr = frames[j + 1]
        axis = fr[:3, 1] if m.JOINT_AXES[j] == "y" else fr[:3, 2]
        origin = fr[:3, 3]
        side = range(j + 1, m.N_LINKS) if fixed == FOOT_A else range(0, j + 1)
        idx = list(side)
        mom = np.cross(masses[idx, None] * (coms_a[idx] - origin), g).sum(axis=0)
        for link, point, force in extra:
            if link in side:
                mom += np.cross(point - origin, force)
        tau[j] = float(mom @ axis)
    return tau


def gravity_torques(q, stance: str, base: np.ndarray | None = None) -> np.ndarray:
    """Static joint torques (N m, 7) to hold pose q in a stance against gravity.

    One foot: that foot is held by the ground, every joint carries the rest of the body.
    Both feet: the weight is shared between the feet's contact centroids by the lever rule
    along the line joining them (vertical reactions only), then foot A is taken as fixed
    with foot B's reaction acting on it. Lying (or none): zeros (the ground holds it).
    """
    if stance not in STANDING:
        return np.zeros(m.N_JOINTS)
    q = np.asarray(q, dtype=float)
    if base is None:
        base = base_for_stance(q, stance).base
    frames = m.link_frames(q, base)
    masses = np.array(m.link_masses())
    coms = [(f @ np.append(m.link_com(i), 1.0))[:3] for i, f in enumerate(frames)]
    if stance == "foot_a":
        return _gravity_torques_fixed(frames, masses, coms, FOOT_A)
    if stance == "foot_b":
        return _gravity_torques_fixed(frames, masses, coms, FOOT_B)
    corners = support_corners(frames)
    ca, cb = corners[FOOT_A].mean(axis=0), corners[FOOT_B].mean(axis=0)
    com = m.centre_of_mass(q, base)
    ab = (cb - ca)[:2]
    lam = float(np.clip((com[:2] - ca[:2]) @ ab / max(ab @ ab, 1e-12), 0.0, 1.0))
    weight = masses.sum() * 9.81
    return _gravity_torques_fixed(frames, masses, coms, FOOT_A,
                                  extra=[(FOOT_B, cb, np.array([0.0, 0.0, lam * weight]))])


# --- checks ---------------------------------------------------------------------------


@dataclass
class CheckReport:
    samples: int = 0
    min_margin: float = math.inf  # m, over the standing samples (inf if none)
    min_margin_at: int | None = None  # keyframe index
    worst_torque_ratio: float = 0.0  # max |tau| / effort limit over standing samples
    worst_torque_joint: int | None = None
    worst_torque_at: int | None = None
    worst_speed_ratio: float = 0.0  # peak joint speed / velocity limit
    margins: list = field(default_factory=list)  # (t, keyframe, margin)


def check_sequence(seq: KeyframeSequence, start: np.ndarray | None = None,
                   snake: str = DEFAULT_SNAKE, dt: float = 0.02, min_margin: float = 0.0,
                   start_stance: str | None = "lying",
                   speed_fraction: float = 0.8, torque_fraction: float = 1.0,
                   check_torque: bool = True) -> CheckReport:
    """Check a sequence before it runs; raise KeyframeCheckError at the first failure.

    - joint limits: every keyframe and every interpolated sample (every ``dt`` s);
    - speed: each segment's peak joint speed (|dq| / T times the profile's peak rate)
      against ``speed_fraction`` x the servo's no-load speed (a loaded servo is slower);
    - static margin: where the stance is standing (foot_a, foot_b, both_feet), the CoM's
      ground projection must be at least ``min_margin`` m inside the support polygon of the
      stance, with the base pose from :func:`base_for_stance`; (the stance of keyframe i
      holds at it and on the way to keyframe i + 1, ``start_stance`` before keyframe 0);
    - static torque: |gravity torque| <= ``torque_fraction`` x stall torque per joint.
    ``start``: the pose the motion into keyframe 0 starts from (default keyframe 0).
    """
    lo, hi = m.joint_limits()
    vmax = m.velocity_limits() * speed_fraction
    effort = m.effort_limits() * torque_fraction
    rep = CheckReport()
    stances = seq.stances()
    for i, s in enumerate(stances):
        if s in QUADRUPED_STANCES:
            raise KeyframeCheckError(i, f"stance {s} is a quadruped's: check the sequence with "
                                        "requbis_ros.core.quadruped.check_sequence")
    prev = None if start is None else np.asarray(start, dtype=float)
    t_start = 0.0
    for i, kf in enumerate(seq.keyframes):
        q1 = kf.q(snake)
        q0 = q1 if prev is None else prev
        bad = np.nonzero((q1 < lo - 1e-9) | (q1 > hi + 1e-9))[0]
        if bad.size:
            j = int(bad[0])
            raise KeyframeCheckError(i, f"joint_{j} = {math.degrees(q1[j]):.1f} deg is outside "
                                        f"its limits [{math.degrees(lo[j]):.0f}, "
                                        f"{math.degrees(hi[j]):.0f}] deg")
        speed = np.abs(q1 - q0) / kf.duration * PEAK_RATE[seq.interpolation]
        ratio = speed / m.velocity_limits()
        rep.worst_speed_ratio = max(rep.worst_speed_ratio, float(ratio.max()))
        over = np.nonzero(speed > vmax)[0]
        if over.size:
            j = int(over[np.argmax(ratio[over])])
            raise KeyframeCheckError(
                i, f"joint_{j} needs {math.degrees(speed[j]):.0f} deg/s over {kf.duration:.3g} s, "
                   f"more than {speed_fraction:.0%} of the servo's "
                   f"{math.degrees(m.velocity_limits()[j]):.0f} deg/s")
        before = start_stance if i == 0 else stances[i - 1]
        n = max(1, int(math.ceil(kf.duration / dt)))
        for k in range(1, n + 1):
            s = k / n
            stance = stances[i] if k == n else before
            q = q0 + profile(s, seq.interpolation) * (q1 - q0)
            t = t_start + s * kf.duration
            rep.samples += 1
            bad = np.nonzero((q < lo - 1e-9) | (q > hi + 1e-9))[0]
            if bad.size:
                j = int(bad[0])
                raise KeyframeCheckError(i, f"joint_{j} leaves its limits between keyframes", t)
            if before != stances[i] and k < n:
                # the stance changes on the way: the robot rests in whichever fits
                stance, pose = resolve_stance(q, (before, stances[i]))
                if stance is None:
                    raise KeyframeCheckError(
                        i, f"neither stance {before} nor {stances[i]} fits the pose on the way", t)
            elif stance not in STANDING:
                continue
            else:
                try:
                    pose = base_for_stance(q, stance)
                except ValueError as e:
                    raise KeyframeCheckError(i, f"stance {stance}: {e}", t) from None
            if stance not in STANDING:
                continue
            stab = st.evaluate(m.centre_of_mass(q, pose.base), pose.contacts)
            rep.margins.append((t, i, stab.margin))
            if stab.margin < rep.min_margin:
                rep.min_margin, rep.min_margin_at = stab.margin, i
            if stab.margin < min_margin:
                raise KeyframeCheckError(
                    i, f"static margin {stab.margin * 1000:.1f} mm < {min_margin * 1000:.1f} mm "
                       f"in stance {stance} (CoM outside the support polygon)", t)
            if check_torque:
                tau = gravity_torques(q, stance, pose.base)
                r = np.abs(tau) / m.effort_limits()
                j = int(np.argmax(r))
                if r[j] > rep.worst_torque_ratio:
                    rep.worst_torque_ratio, rep.worst_torque_joint = float(r[j]), j
                    rep.worst_torque_at = i
                if abs(tau[j]) > effort[j]:
                    raise KeyframeCheckError(
                        i, f"joint_{j} must hold {abs(tau[j]):.2f} N m against gravity, more "
                           f"than its servo's {effort[j]:.2f} N m", t)
        prev = q1
        t_start += kf.duration
    return rep
