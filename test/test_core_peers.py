"""The mode manager's view of its peers on the steady clock (requbis_ros.core.peers)."""

from __future__ import annotations

from requbis_ros.core.peers import PeerWatch

SNAKES = ("snake_a", "snake_b")


def run(watch: PeerWatch, t0: float, t1: float, dt: float = 0.25, clock=None, hear=()):
    """Tick from t0 to t1 (steady s); ``clock(t)`` the node clock; ``hear`` peers heard."""
    t = t0
    while t <= t1 + 1e-9:
        watch.tick(t)
        if clock is not None:
            watch.clock(clock(t))
        for p in hear:
            watch.heard(p)
        t += dt
    return t


def judge(watch, gaits=None, node=None, sim_time=True):
    return watch.judge(SNAKES, sim_time=sim_time, gaits=gaits or {},
                       drivers_silent=node or {}, joint_state_timeout=1.0)


def test_a_stopped_sim_clock_faults_every_snake_and_names_the_sim():
    w = PeerWatch(timeout=1.5)
    peers = ["driver:snake_a", "driver:snake_b"]
    run(w, 0.0, 5.0, clock=lambda t: 100.0 + 0.3 * t, hear=peers)
    assert judge(w) == []
    run(w, 5.25, 6.5, clock=lambda t: 101.5)  # the sim died: /clock and the states stop
    assert judge(w) == []  # 1.25 s: not yet, and the drivers are not blamed
    run(w, 6.75, 7.0, clock=lambda t: 101.5)
    (v,) = judge(w)
    assert v.peer == "sim" and v.snakes == SNAKES and "no /clock for 2.0 s" in v.reason


def test_no_clock_yet_is_not_a_dead_sim_and_the_wall_clock_needs_none():
    w = PeerWatch()
    run(w, 0.0, 10.0, clock=lambda t: 0.0)
    assert judge(w) == []
    assert judge(w, sim_time=False) == []


def test_a_silent_driver_needs_both_clocks():
    w = PeerWatch()
    run(w, 0.0, 2.0, clock=lambda t: 10 + t, hear=["driver:snake_a", "driver:snake_b"])
    run(w, 2.25, 4.0, clock=lambda t: 10 + t, hear=["driver:snake_b"])
    # 2 s of the steady clock; the node clock (a slow sim) says only 0.5 s: not yet
    assert judge(w, node={"snake_a": 0.5, "snake_b": 0.0}) == []
    (v,) = judge(w, node={"snake_a": 1.2, "snake_b": 0.0})
    assert v.snakes == ("snake_a",) and "no joint states from snake_a for 2.0 s" in v.reason


def test_the_gait_node_gone_faults_the_snakes_it_moved():
    w = PeerWatch(timeout=1.5)
    beats = ["gait:snake_a", "gait:snake_b"]
    run(w, 0.0, 3.0, clock=lambda t: 10 + t, hear=beats)
    gaits = {"snake_a": "biped_walk", "snake_b": "stop"}
    assert judge(w, gaits) == []
    run(w, 3.25, 5.0, clock=lambda t: 10 + t)  # killed
    a, b = judge(w, gaits)
    assert a.snakes == ("snake_a",) and "no /snake_a/gait for 2.0 s while it played " \
                                       "biped_walk" in a.reason
    assert b.snakes == () and "gait node is gone" in b.reason  # snake_b: a warning only


def test_never_heard_gait_node_is_not_judged():
    w = PeerWatch()
    run(w, 0.0, 10.0, clock=lambda t: 10 + t)
    assert judge(w, {"snake_a": "biped_walk"}) == []


def test_the_watchdogs_own_stall_is_not_the_peers_silence():
    """A watchdog starved for 10 s (a loaded machine) counts at most max_gap of it."""
    w = PeerWatch(timeout=1.5, max_gap=0.5)
    run(w, 0.0, 1.0, clock=lambda t: 10 + t, hear=["gait:snake_a"])
    w.tick(11.0)  # the next tick comes 10 s late; the peers were heard meanwhile
    assert w.silence("gait:snake_a") == 0.5
    w.heard("gait:snake_a")
    w.clock(25.0)
    assert judge(w, {"snake_a": "biped_walk"}) == []
