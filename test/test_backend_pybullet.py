"""The PyBullet servo backend (requbis_sim.pybullet_backend) on DIRECT clients.

The servo model: position control at the servo's no-load speed and stall torque
(model.velocity_limits, model.effort_limits); goals outside the limits are refused whole.
Then the shared-memory parts: the lock that lets several processes share the sim's one
client block, and the connection helper. No ROS needed.
"""

from __future__ import annotations

import fcntl
import os
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pybullet as p
import pytest

from requbis_ros.backends import BackendError, JointReading, make_backend
from requbis_ros.core import model as m
from requbis_ros.core import urdf
from requbis_sim import pybullet_backend as pbb
from requbis_sim.pybullet_backend import PyBulletBackend, ShmLock, connect_shared_memory
from requbis_sim.world import World

REPO = Path(__file__).resolve().parents[1]
SNAKE = "snake_a"
NAMES = m.joint_names(SNAKE)
LO, HI = m.joint_limits()
VMAX = m.velocity_limits()
EFFORT = m.effort_limits()
RATE = 240.0
G = 9.81


@pytest.fixture
def ground():
    """One snake lying on the ground plane (the sim's World), and its backend."""
    c = p.connect(p.DIRECT)
    world = World.create(c, snakes=[SNAKE], physics_rate=RATE)
    backend = PyBulletBackend(c, SNAKE, NAMES, LO, HI)
    backend.open()
    world.step(120)  # settle
    yield world, backend
    backend.close()
    p.disconnect(physicsClientId=c)


def lever(payload_on_link_1: float | None = None):
    """The snake held straight out horizontally from a fixed link_0: a cantilever.

    Returns (client, body, backend, required torque of joint 0 in N m).
    """
    c = p.connect(p.DIRECT)
    p.setGravity(0, 0, -G, physicsClientId=c)
    p.setTimeStep(1.0 / RATE, physicsClientId=c)
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, f"{SNAKE}.urdf")
        Path(path).write_text(urdf.render(SNAKE))
        body = p.loadURDF(path, [0, 0, 1.0], useFixedBase=True, physicsClientId=c)
    masses = list(m.link_masses())
    if payload_on_link_1 is not None:
        p.changeDynamics(body, 0, mass=payload_on_link_1, physicsClientId=c)  # link_1
        masses[1] = payload_on_link_1
    frames = m.link_frames(np.zeros(m.N_JOINTS))
    required = sum(masses[k] * G * (frames[k][0, 3] + m.link_com(k)[0]) for k in range(1, 8))
    backend = PyBulletBackend(c, SNAKE, NAMES, LO, HI)
    backend.open()
    backend.write(np.zeros(m.N_JOINTS))
    return c, body, backend, required


def step(c: int, n: int) -> None:
    for _ in range(n):
        p.stepSimulation(physicsClientId=c)


# --- opening ------------------------------------------------------------------------


def test_open_maps_the_joints_by_name(ground):
    world, backend = ground
    assert backend.body == world.bodies[SNAKE]
    assert backend.joint_indices == list(range(m.N_JOINTS))
    reading = backend.read()
    assert isinstance(reading, JointReading)
    for a in (reading.positions, reading.velocities, reading.efforts):
        assert a.shape == (m.N_JOINTS,)
    assert np.all(np.abs(reading.positions) < 0.05)  # lying straight
    assert reading.stamp == pytest.approx(time.monotonic(), abs=5.0)


def test_joint_order_is_the_given_order(ground):
    world, _ = ground
    names = list(reversed(NAMES))
    backend = PyBulletBackend(world.client_id, SNAKE, names, LO, HI)
    backend.open()
    assert backend.joint_indices == list(reversed(range(m.N_JOINTS)))


def test_open_fails_without_the_body_or_joints(ground):
    world, _ = ground
    with pytest.raises(BackendError, match="no body named 'snake_z'"):
        PyBulletBackend(world.client_id, "snake_z", NAMES, LO, HI).open()
    wrong = NAMES[:6] + ["snake_a_joint_9"]
    with pytest.raises(BackendError, match="no joints"):
        PyBulletBackend(world.client_id, SNAKE, wrong, LO, HI).open()


def test_use_before_open_fails():
    backend = PyBulletBackend(0, SNAKE, NAMES, LO, HI)
    with pytest.raises(BackendError, match="not open"):
        backend.read()
    with pytest.raises(BackendError, match="not open"):
        backend.write(np.zeros(m.N_JOINTS))


# --- writing goals ------------------------------------------------------------------


@pytest.mark.parametrize("joint, goal", [(2, 1.0), (1, -0.8), (6, -1.0)])
def test_write_moves_the_joint_no_faster_than_its_speed_limit(ground, joint, goal):
    world, backend = ground
    target = np.zeros(m.N_JOINTS)
    target[joint] = goal
    backend.write(target)
    speeds, positions = [], []
    for _ in range(int(1.5 * RATE)):
        world.step()
        r = backend.read()
        speeds.append(abs(r.velocities[joint]))
        positions.append(r.positions[joint])
    assert abs(positions[-1] - goal) < 0.02, positions[-1]
    # it ran at the servo's speed limit, and not faster (3 % for the solver)
    assert max(speeds) <= VMAX[joint] * 1.03
    assert max(speeds) >= VMAX[joint] * 0.8
    reached = next(i for i, q in enumerate(positions) if abs(q - goal) < 0.02) / RATE
    assert reached >= (abs(goal) - 0.02) / (VMAX[joint] * 1.03)


def test_write_outside_the_limits_raises_and_writes_nothing(ground):
    world, backend = ground
    first = np.zeros(m.N_JOINTS)
    first[2] = 0.5
    backend.write(first)
    world.step(int(0.5 * RATE))
    other = np.full(m.N_JOINTS, -0.4)
    other[4] = HI[4] + 0.01  # one joint outside: the whole goal is refused
    with pytest.raises(BackendError, match="outside its limits"):
        backend.write(other)
    other[4] = LO[4] - 1.0
    with pytest.raises(BackendError, match="outside its limits"):
        backend.write(other)
    world.step(int(1.0 * RATE))
    q = backend.read().positions
    assert q[2] == pytest.approx(0.5, abs=0.02)  # still the first goal
    others = [i for i in range(m.N_JOINTS) if i != 2]
    assert np.all(np.abs(q[others]) < 0.05), q


@pytest.mark.parametrize("goal, reason", [
    (np.full(m.N_JOINTS, np.nan), "non-finite"),
    (np.array([0.0, 0.0, np.inf, 0.0, 0.0, 0.0, 0.0]), "non-finite"),
    (np.zeros(6), "6 positions for 7 joints"),
    (np.zeros(8), "8 positions for 7 joints"),
])
def test_write_refuses_malformed_goals(ground, goal, reason):
    _, backend = ground
    with pytest.raises(BackendError, match=reason):
        backend.write(goal)


def test_limits_are_inclusive(ground):
    _, backend = ground
    backend.write(HI.copy())
    backend.write(LO.copy())


# --- torque -------------------------------------------------------------------------


def test_lever_within_the_torque_limit_holds_and_reports_the_effort():
    c, _, backend, required = lever()
    try:
        assert required < EFFORT[0]  # 1.5 N m of 2.5: the MX-28 holds the snake straight out
        step(c, int(1.0 * RATE))
        r = backend.read()
        # PyBullet's solver (50 iterations) leaves a steady error under load: about 0.05 rad
        # at joint 1 (1.1 of 1.5 N m) here; a loaded AX-12A also gives way by a few degrees.
        assert np.all(np.abs(r.positions) < 0.07), r.positions
        assert abs(r.efforts[0]) == pytest.approx(required, rel=0.05)
    finally:
        p.disconnect(physicsClientId=c)


def test_lever_beyond_the_torque_limit_sags():
    c, _, backend, required = lever(payload_on_link_1=4.0)
    try:
        assert required > 1.15 * EFFORT[0]
        sag = []
        for _ in range(int(1.0 * RATE)):
            step(c, 1)
            r = backend.read()
            sag.append(r.positions[0])
            # the motor never gives more than the servo's stall torque
            assert abs(r.efforts[0]) <= EFFORT[0] * (1 + 1e-6)
        assert abs(sag[-1]) > 0.3, sag[-1]  # the lever dropped
    finally:
        p.disconnect(physicsClientId=c)


def test_torque_off_goes_limp_and_on_holds_where_it_is():
    c, _, backend, _ = lever()
    try:
        step(c, int(0.5 * RATE))
        backend.torque(False)
        with pytest.raises(BackendError, match="torque is off"):
            backend.write(np.zeros(m.N_JOINTS))
        step(c, int(0.5 * RATE))
        limp = backend.read()
        assert abs(limp.positions[0]) > 0.3  # fell under its own weight
        backend.torque(True)
        held = backend.read().positions
        step(c, int(0.5 * RATE))
        # holds the pose it had when enabled (within what its servos can carry)
        assert backend.read().positions[0] == pytest.approx(held[0], abs=0.1)
        backend.write(np.zeros(m.N_JOINTS))
        step(c, int(1.5 * RATE))
        assert np.all(np.abs(backend.read().positions) < 0.07)
    finally:
        p.disconnect(physicsClientId=c)


# --- choosing a backend -------------------------------------------------------------


def test_make_backend_by_name():
    b = make_backend("pybullet", NAMES, LO, HI, snake=SNAKE, shm_key=4242)
    assert isinstance(b, pbb.SharedMemoryPyBulletBackend)
    assert b.key == 4242 and b.body_name == SNAKE
    assert b.torque_off_at_exit is False
    with pytest.raises(BackendError, match="unknown backend 'ur5'"):
        make_backend("ur5", NAMES, LO, HI)
    with pytest.raises(BackendError, match="needs a port"):
        make_backend("dynamixel", NAMES, LO, HI)


def test_backend_checks_its_limits():
    with pytest.raises(ValueError):
        PyBulletBackend(0, SNAKE, NAMES, LO[:6], HI)
    with pytest.raises(ValueError):
        PyBulletBackend(0, SNAKE, NAMES, HI, LO)


# --- shared memory ------------------------------------------------------------------


def free_key() -> int:
    sys.path.insert(0, str(REPO / "test"))
    import rosproc

    return rosproc.unique_shm_key()


def test_connect_without_a_server_times_out_with_the_reason():
    key = free_key()
    t0 = time.monotonic()
    with pytest.raises(BackendError, match=f"no PyBullet shared-memory server with key {key}"):
        connect_shared_memory(key, timeout=0.3)
    assert time.monotonic() - t0 < 5.0


def test_shm_lock_excludes_other_processes(tmp_path):
    lock = ShmLock(1, directory=str(tmp_path))
    code = textwrap.dedent(f"""
        import fcntl, os, sys
        fd = os.open({lock.path!r}, os.O_RDWR | os.O_CREAT)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            sys.exit(3)
        sys.exit(0)
    """)
    with lock:
        with lock:  # re-entrant in one thread
            busy = subprocess.run([sys.executable, "-c", code], timeout=30).returncode
    free = subprocess.run([sys.executable, "-c", code], timeout=30).returncode
    assert (busy, free) == (3, 0)
    lock.close()
    fd = os.open(lock.path, os.O_RDWR)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # released
    os.close(fd)


CLIENT = textwrap.dedent("""
    import sys, time
    import numpy as np
    from requbis_ros.core import model as m
    from requbis_sim.pybullet_backend import SharedMemoryPyBulletBackend
    key, snake, goal = int(sys.argv[1]), sys.argv[2], float(sys.argv[3])
    b = SharedMemoryPyBulletBackend(key, snake, m.joint_names(snake), *m.joint_limits(),
                                    timeout=30.0)
    b.open()
    target = np.zeros(7)
    target[2] = goal
    n, t0 = 0, time.monotonic()
    while time.monotonic() - t0 < 2.0:
        r = b.read()
        assert r.positions.shape == (7,), r
        b.write(target)
        n += 1
    while abs(b.read().positions[2] - goal) > 0.02:
        assert time.monotonic() - t0 < 30.0, b.read().positions
        time.sleep(0.01)
    b.close()
    print("ok", n, flush=True)
""")


def test_two_client_processes_share_the_block_under_the_lock():
    """Two backends in other processes hammer block `key` while this process steps."""
    key = free_key()
    assert pbb.release_stale_shm(key) == []
    cid = p.connect(p.SHARED_MEMORY_SERVER, key=key)
    assert cid >= 0
    stop = threading.Event()
    stepper = None
    try:
        world = World.create(cid, physics_rate=RATE)
        seg = pbb.shm_segment(key)
        assert seg is not None and seg.creator_pid == os.getpid()
        assert pbb.shm_server_pid(key) == os.getpid()
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get(
            "PYTHONPATH", "")]))
        # a second sim on the same key must refuse, not take the live segments over
        second = subprocess.run(
            [sys.executable, "-c", "import sys; from requbis_sim.pybullet_backend import "
             f"release_stale_shm as r; r({key})"], env=env, capture_output=True, text=True,
            timeout=60)
        assert second.returncode != 0 and "belongs to the running process" in second.stderr

        def run():
            while not stop.is_set():
                world.step()
                time.sleep(1.0 / RATE)

        stepper = threading.Thread(target=run, daemon=True)
        stepper.start()
        procs = [subprocess.Popen([sys.executable, "-c", CLIENT, str(key), s, str(g)],
                                  env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  text=True)
                 for s, g in (("snake_a", 0.6), ("snake_b", -0.6))]
        outputs = [pr.communicate(timeout=90)[0] for pr in procs]
        for pr, out in zip(procs, outputs):
            assert pr.returncode == 0, out
            assert "ok" in out, out
    finally:
        stop.set()
        if stepper is not None:
            stepper.join(timeout=10.0)
        p.disconnect(physicsClientId=cid)
        ShmLock.remove_file(key)
    assert pbb.shm_segment(key) is None and pbb.shm_segment(key + 1) is None  # released


def test_stale_segments_are_detected_and_removed():
    """A server killed with SIGKILL leaves its segments; connecting to them would hang."""
    key = free_key()
    code = textwrap.dedent(f"""
        import os, signal, pybullet as p
        p.connect(p.SHARED_MEMORY_SERVER, key={key})
        print("up", flush=True)
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    assert "up" in out.stdout
    if pbb.shm_segment(key) is None:
        pytest.skip("no /proc/sysvipc on this system")
    assert pbb.shm_server_pid(key) is None  # its creator is dead
    with pytest.raises(BackendError, match="left by the dead process"):
        connect_shared_memory(key, timeout=0.2)
    assert sorted(pbb.release_stale_shm(key)) == [key, key + 1]
    assert pbb.shm_segment(key) is None and pbb.shm_segment(key + 1) is None
