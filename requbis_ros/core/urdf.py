"""Render the snake's URDF from :mod:`requbis_ros.core.model`.

One description, any name prefix: ``render(prefix)`` gives the URDF of one snake whose
links and joints are called ``<prefix>_link_i`` and ``<prefix>_joint_i``. The files in
``urdf/`` are this function's output (``python -m requbis_ros.core.urdf --write urdf``);
a test keeps them equal to it.
"""

from __future__ import annotations

import argparse
import pathlib

from . import model as m

SNAKES = ("snake_a", "snake_b")

_COLOURS = {"mx": "0.15 0.15 0.18 1", "ax": "0.55 0.55 0.6 1", "attach": "0.85 0.45 0.1 1"}


def _f(x: float) -> str:
    return f"{x:.6g}"


def _box(x0: float, x1: float) -> str:
    cx = (x0 + x1) / 2.0
    return (
        f'<origin xyz="{_f(cx)} 0 0" rpy="0 0 0"/>'
        f'<geometry><box size="{_f(x1 - x0)} {_f(m.LINK_WIDTH)} {_f(m.LINK_HEIGHT)}"/></geometry>'
    )


def _link(prefix: str, i: int, side: int) -> str:
    x0, x1 = m.link_span(i)
    mass = m.link_masses()[i]
    com = m.link_com(i)
    ixx, iyy, izz = m.link_inertia(i)
    if i == m.CENTRE_LINK:  # the rack is a link of its own (RACK_MASS of the model's link_3)
        scale = (mass - m.RACK_MASS) / mass
        mass, ixx, iyy, izz = mass - m.RACK_MASS, ixx * scale, iyy * scale, izz * scale
    terminal = i in (0, m.N_LINKS - 1)
    colour = "mx" if terminal else "ax"
    parts = [
        f'  <link name="{prefix}_link_{i}">',
        "    <inertial>",
        f'      <origin xyz="{_f(com[0])} 0 0" rpy="0 0 0"/>',
        f'      <mass value="{_f(mass)}"/>',
        f'      <inertia ixx="{_f(ixx)}" ixy="0" ixz="0" iyy="{_f(iyy)}" iyz="0" izz="{_f(izz)}"/>',
        "    </inertial>",
    ]
    if terminal:
        # Box up to the foot post, then a rounded post (cylinder across the body) at the tip.
        r = m.LINK_HEIGHT / 2.0
        tip = x0 + r if i == 0 else x1 - r
        bx0, bx1 = (tip, x1) if i == 0 else (x0, tip)
        post = (
            f'<origin xyz="{_f(tip)} 0 0" rpy="1.5707963 0 0"/>'
            f'<geometry><cylinder radius="{_f(r)}" length="{_f(m.LINK_WIDTH)}"/></geometry>'
        )
        shapes = [_box(bx0, bx1), post]
    else:
        shapes = [_box(x0, x1)]
    for s in shapes:
        parts.append(f'    <visual>{s}<material name="{colour}"/></visual>')
        parts.append(f"    <collision>{s}</collision>")
    if i == m.CENTRE_LINK:
        # The attachment module's magnet plate on the rack's side face of the centre link.
        parts.append(
            f'    <visual><origin xyz="{_f((x0 + x1) / 2)} {_f(side * m.LINK_WIDTH / 2)} 0" '
            'rpy="0 0 0"/><geometry><box size="0.03 0.004 0.02"/></geometry>'
            '<material name="attach"/></visual>'
        )
    parts.append("  </link>")
    return "\n".join(parts)


def _joint(prefix: str, i: int) -> str:
    ox, oy, oz = m.joint_origin_in_parent(i)
    axis = {"y": "0 1 0", "z": "0 0 1"}[m.JOINT_AXES[i]]
    lo, hi = m.joint_limits()
    return "\n".join(
        [
            f'  <joint name="{prefix}_joint_{i}" type="revolute">',
            f'    <parent link="{prefix}_link_{i}"/>',
            f'    <child link="{prefix}_link_{i + 1}"/>',
            f'    <origin xyz="{_f(ox)} {_f(oy)} {_f(oz)}" rpy="0 0 0"/>',
            f'    <axis xyz="{axis}"/>',
            f'    <limit lower="{_f(lo[i])}" upper="{_f(hi[i])}" '
            f'effort="{_f(m.effort_limits()[i])}" velocity="{_f(m.velocity_limits()[i])}"/>',
            '    <dynamics damping="0.0" friction="0.0"/>',
            "  </joint>",
        ]
    )


def _rack(prefix: str, side: int) -> str:
    """The rack: a visual-only link on a prismatic joint after the servo joints.

    The joint sits at link_3's centre of mass (the middle of the link) and slides along
    ``side`` * y of link_3 from 0 (retracted: the rack lies inside its own module, from the
    middle to the side face) to RACK_TRAVEL (its tip halfway into the other snake's centre
    module). The rack's mass is at the joint, so the retracted rack leaves the snake's centre
    of mass where the model has it. No collision: it never touches anything (the other
    module has a slot for it). Its motor: the SG-90 through the pinion (RACK_FORCE,
    RACK_SPEED), commanded with setJointMotorControl2 like the servos. Mirrored racks sit
    10 mm before / after the middle (-side * 10 mm in x) so that two never meet.
    """
    length, w, h = m.RACK_TRAVEL, 0.008, 0.006
    inertia = m.RACK_MASS * (length**2 + h**2) / 12.0
    xc = m.link_com(m.CENTRE_LINK)[0]
    return "\n".join([
        f'  <link name="{prefix}_rack_link">',
        "    <inertial>",
        '      <origin xyz="0 0 0" rpy="0 0 0"/>',
        f'      <mass value="{_f(m.RACK_MASS)}"/>',
        f'      <inertia ixx="{_f(inertia)}" ixy="0" ixz="0" iyy="{_f(inertia)}" iyz="0" '
        f'izz="{_f(inertia)}"/>',
        "    </inertial>",
        f'    <visual><origin xyz="{_f(-side * 0.010)} {_f(side * length / 2)} 0" rpy="0 0 0"/>'
        f'<geometry><box size="{_f(w)} {_f(length)} {_f(h)}"/></geometry>'
        '<material name="attach"/></visual>',
        "  </link>",
        f'  <joint name="{prefix}_rack" type="prismatic">',
        f'    <parent link="{prefix}_link_{m.CENTRE_LINK}"/>',
        f'    <child link="{prefix}_rack_link"/>',
        f'    <origin xyz="{_f(xc)} 0 0" rpy="0 0 0"/>',
        f'    <axis xyz="0 {side} 0"/>',
        f'    <limit lower="0" upper="{_f(m.RACK_TRAVEL)}" effort="{_f(m.RACK_FORCE)}" '
        f'velocity="{_f(m.RACK_SPEED)}"/>',
        '    <dynamics damping="0.0" friction="0.0"/>',
        "  </joint>",
    ])


def render(prefix: str, rack_side: int | None = None) -> str:
    """The URDF of snake ``prefix``; ``rack_side`` +1 / -1 (default: model.rack_side).

    Joints 0..6 are the servos (PyBullet joint j = ``<prefix>_joint_j``); the rack joint
    ``<prefix>_rack`` comes after them (PyBullet joint 7).
    """
    side = m.rack_side(prefix) if rack_side is None else int(rack_side)
    if side not in (-1, 1):
        raise ValueError(f"rack_side must be +1 or -1, got {rack_side}")
    materials = "\n".join(
        f'  <material name="{k}"><color rgba="{v}"/></material>' for k, v in _COLOURS.items()
    )
    body = [_link(prefix, i, side) for i in range(m.N_LINKS)]
    body += [_joint(prefix, i) for i in range(m.N_JOINTS)]
    body.append(_rack(prefix, side))
    return (
        '<?xml version="1.0"?>\n'
        "<!-- Generated by requbis_ros.core.urdf from requbis_ros/core/model.py. -->\n"
        f'<robot name="{prefix}">\n{materials}\n' + "\n".join(body) + "\n</robot>\n"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--write", metavar="DIR", help="write <prefix>.urdf for both snakes into DIR")
    ap.add_argument("--prefix", default="snake_a")
    args = ap.parse_args()
    if args.write:
        for prefix in SNAKES:
            pathlib.Path(args.write, f"{prefix}.urdf").write_text(render(prefix))
    else:
        print(render(args.prefix), end="")


if __name__ == "__main__":
    main()
