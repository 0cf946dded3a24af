"""The commander (requbis_ros/commander.py) against a real bringup in sim, on this test
run's ROS domain: the README's example, run as written; refusals as Result(False, the
node's reason); a transition waited for; a stack that is gone as StackError, at once."""

from __future__ import annotations

import contextlib
import io
import math
import os
import re
import signal
from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy")
import rosproc  # noqa: E402  (test/rosproc.py)

from requbis_ros import commander  # noqa: E402
from requbis_ros.commander import Commander, Result, StackError  # noqa: E402
from requbis_ros.core import modes as mg  # noqa: E402

README = Path(__file__).resolve().parents[1] / "README.md"
HEADING = "## Scripting it: the commander API"


def readme_example() -> str:
    """The one python block of the README's commander section."""
    text = README.read_text()
    assert HEADING in text, f"README.md has no section {HEADING!r}"
    section = text.split(HEADING, 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    assert len(blocks) == 1, f"{len(blocks)} python blocks in the commander section"
    return blocks[0]


def domain() -> int:
    rosproc.isolated_env()
    return int(os.environ["ROS_DOMAIN_ID"])


@pytest.mark.timeout(240)
def test_the_readme_example_runs(monkeypatch):
    code = readme_example()
    assert 6 <= len(code.strip().splitlines()) <= 14, code
    monkeypatch.setattr(commander, "OWN_DOMAINS", [domain()])  # this run's private domain
    out = io.StringIO()
    ns: dict = {}
    with contextlib.redirect_stdout(out):
        exec(compile(code, str(README), "exec"), ns)
    printed = out.getvalue()
    assert "Result(success=True" in printed, printed
    moved = float(re.search(r"crawled (\S+) m", printed).group(1))
    assert moved > 0.02, printed  # linear progression moves it forward
    assert ns["robot"].suite.returncode == 0  # the with block stopped bringup cleanly


@pytest.fixture(scope="module")
def robot():
    with Commander.start(real_time_factor=0, domain=domain(), name="test_commander") as r:
        yield r


def test_an_unknown_mode_is_refused_with_the_nodes_reason(robot):
    r = robot.set_mode("dance")
    with pytest.raises(mg.ModeRefused) as e:  # the core's words, which the node answers
        mg.plan(mg.RobotState.initial(list(robot.modes())), "dance")
    assert r == Result(False, f"refused: {e.value}")
    assert robot.set_mode("snake") == Result(True, "already snake")
    with pytest.raises(commander.Refused, match="dance: refused: unknown mode"):
        r.check("dance")


def test_an_unknown_gait_is_refused(robot):
    r = robot.set_gait("snake_a", "moonwalk")
    assert not r.success and "moonwalk" in r.reason, r
    assert not robot.set_gait("snake_c", "linear_progression").success


def test_a_transition_is_waited_for(robot):
    r = robot.set_mode("biped", ["snake_a"])
    assert r.success, r
    assert robot.modes() == {"snake_a": "biped", "snake_b": "snake"}
    robot.spin_until(lambda: (s := robot.stability("snake_a")) and s.stance == "both_feet",
                     30, "snake_a's stability on both feet")
    assert robot.set_mode("snake", ["snake_a"]).success
    assert robot.modes()["snake_a"] == "snake"


def test_join_a_running_suite(robot):
    with Commander.join(domain=robot.domain, name="test_commander_join") as other:
        assert other.suite is None and other.modes() == robot.modes()
        assert other.sim_time() > 0.0 and other.ground_truth("snake_b") is not None


def test_no_stack_is_a_clear_error_not_a_hang():
    alone = Commander(domain=int(rosproc.other_domain_env(os.environ)["ROS_DOMAIN_ID"]))
    try:
        alone.call_timeout = 1.0
        with pytest.raises(StackError, match="no /set_mode server"):
            alone.set_mode("biped")
        with pytest.raises(TimeoutError, match="/clock"):
            alone.wait_sim(1.0)
        # what a join waits for, and what is still missing when it gives up
        with pytest.raises(TimeoutError, match=r"not up after 1 s: still no /clock, "
                           r"/snake_a/ground_truth, .*/set_mode, /mode_state, the mode "
                           r"manager hearing every driver"):
            alone.wait_ready(1.0)
        with pytest.raises(TimeoutError, match=r"still no /set_gait$"):
            alone.wait_ready(1.0, sim=False, modes=False)
    finally:
        alone.close()


def test_a_start_that_never_comes_times_out_and_is_cancelled(tmp_path):
    """A gait node with no driver (no joint states: a start waits for the pose): set_gait
    gives up after call_timeout and cancels the start, which would otherwise begin behind
    the caller's back when a driver came (a review: 12 s after the exception)."""
    env = rosproc.other_domain_env(os.environ)
    gait = rosproc.start_node("gait", env=env, log_dir=tmp_path)
    alone = Commander(domain=int(env["ROS_DOMAIN_ID"]))
    try:
        alone.wait_ready(60.0, sim=False, modes=False)
        alone.call_timeout = 3.0
        with pytest.raises(TimeoutError, match=r"snake_a to start linear_progression; the "
                           r"start is cancelled: snake_a stopped \(its pending start is "
                           r"cancelled\)"):
            alone.set_gait("snake_a", "linear_progression")
        assert alone.stop_gait("snake_a") == Result(True, "snake_a already stopped")
    finally:
        alone.close()
        assert gait.stop() == 0


def test_bad_arguments_and_a_closed_commander_are_clear_errors():
    """What a script gets wrong is a ValueError naming it, before anything is sent; a
    closed commander says so (it gave rclpy's InvalidHandle, or stale readings)."""
    with pytest.raises(ValueError, match="ROS domain must be an integer in 0..232"):
        Commander(domain=999)
    alone = Commander(domain=int(rosproc.other_domain_env(os.environ)["ROS_DOMAIN_ID"]))
    try:
        with pytest.raises(ValueError, match="timeout must be a finite"):
            alone.spin_until(lambda: False, math.nan)
        with pytest.raises(ValueError, match="start must be a sim time"):
            alone.set_gait("snake_a", "linear_progression", start=math.inf)
        with pytest.raises(ValueError, match="not an agent's name"):
            alone.cmd_vel("a b", 0.01)
        with pytest.raises(ValueError, match="not a topic name"):
            alone.ground_truth("bad name!")
    finally:
        alone.close()
    alone.close()  # twice: nothing
    for call in (lambda: alone.sim_time(), lambda: alone.modes(),
                 lambda: alone.cmd_vel("snake_a"), lambda: alone.wait_sim(1.0),
                 lambda: alone.set_gait("snake_a", "stop")):
        with pytest.raises(StackError, match="this commander is closed"):
            call()


def test_a_dead_stack_is_a_clear_error_not_a_hang(robot):
    """(last: it ends the module's suite) a node killed: bringup exits 1, the next request
    says so at once."""
    pid = robot.suite.proc.pid
    children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    assert children
    os.kill(int(children[0]), signal.SIGKILL)
    robot.suite.proc.wait(30)
    with pytest.raises(StackError, match=r"the stack exited \(exit code 1\)"):
        robot.set_mode("biped")
