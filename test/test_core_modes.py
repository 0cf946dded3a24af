"""The mode graph (requbis_ros.core.modes): every allowed transition, every refusal."""

import pytest

from requbis_ros.core import modes as mg

A, B = "snake_a", "snake_b"


def state(a="snake", b="snake", attached=False):
    s = mg.RobotState.initial((A, B))
    s.modes.update({A: a, B: b})
    s.attached = attached
    return s


def names(ts):
    return [(t.name, t.snakes) for t in ts]


def test_initial_state():
    s = mg.RobotState.initial((A, B))
    assert s.modes == {A: "snake", B: "snake"} and not s.attached and not s.running
    assert mg.RobotState.initial((A, B), "quadruped").attached
    with pytest.raises(ValueError, match="two distinct snakes"):
        mg.RobotState.initial((A, A))
    with pytest.raises(ValueError, match="unknown initial mode"):
        mg.RobotState.initial((A, B), "crab")


def test_snake_biped_each_snake_alone_and_both():
    s = state()
    assert names(mg.plan(s, "biped", [A])) == [("snake->biped", (A,))]
    assert names(mg.plan(s, "biped")) == [("snake->biped", (A,)), ("snake->biped", (B,))]
    t = mg.plan(s, "biped", [A])[0]
    assert [st.kind for st in t.steps] == ["stop_gait", "keyframes"]
    assert t.steps[1].sequence == "snake_to_biped"
    s = state("biped", "snake")
    assert names(mg.plan(s, "snake")) == [("biped->snake", (A,))]  # B is already there
    assert mg.plan(s, "snake", [B]) == [] and mg.plan(s, "biped", [A]) == []


def test_two_agents_in_parallel():
    s = state()
    mg.begin(s, mg.plan(s, "biped", [A]))
    assert s.modes[A] == mg.TRANSITION
    # snake_b is free while snake_a stands up
    assert names(mg.plan(s, "biped", [B])) == [("snake->biped", (B,))]
    with pytest.raises(mg.ModeRefused, match="snake_a is in the transition 'snake->biped'"):
        mg.plan(s, "snake", [A])
    with pytest.raises(mg.ModeRefused, match="in the transition"):
        mg.plan(s, "quadruped")


def test_join_and_split():
    s = state()
    (t,) = mg.plan(s, "quadruped")
    assert t.name == "snakes->quadruped" and t.snakes == (A, B) and t.attached_after
    assert [st.kind for st in t.steps] == ["stop_gait", "attach", "keyframes"]
    mg.begin(s, [t])
    mg.finish(s, t)
    assert s.modes == {A: "quadruped", B: "quadruped"} and s.attached
    assert mg.plan(s, "quadruped") == []
    (t,) = mg.plan(s, "snake")
    assert t.name == "quadruped->snakes"
    assert [st.kind for st in t.steps] == ["stop_gait", "keyframes", "detach"]
    mg.begin(s, [t])
    mg.finish(s, t, "split")
    assert s.modes == {A: "snake", B: "snake"} and not s.attached and s.last_result == "split"


def test_refusals_with_reasons():
    s = state()
    with pytest.raises(mg.ModeRefused, match="unknown mode 'crab'"):
        mg.plan(s, "crab")
    with pytest.raises(mg.ModeRefused, match="unknown snake 'snake_c'"):
        mg.plan(s, "biped", ["snake_c"])
    with pytest.raises(mg.ModeRefused, match="named twice"):
        mg.plan(s, "biped", [A, A])
    with pytest.raises(mg.ModeRefused, match="takes both snakes"):
        mg.plan(s, "quadruped", [A])
    with pytest.raises(mg.ModeRefused, match="snake_a is biped, snake_b is snake"):
        mg.plan(state("biped", "snake"), "quadruped")
    q = state("quadruped", "quadruped", attached=True)
    with pytest.raises(mg.ModeRefused, match="biped is not allowed from quadruped"):
        mg.plan(q, "biped", [A])
    with pytest.raises(mg.ModeRefused, match="split .* takes both snakes"):
        mg.plan(q, "snake", [A])


def test_direct_biped_to_quadruped_attaches_first(monkeypatch):
    s = state("biped", "biped")
    (t,) = mg.plan(s, "quadruped")
    assert t.name == "bipeds->quadruped" and t.target == "quadruped" and t.attached_after
    assert [st.kind for st in t.steps] == ["stop_gait", "attach", "keyframes"]
    assert t.steps[2].sequence == "bipeds_to_quadruped"
    monkeypatch.setattr(mg, "DIRECT_BIPED_TO_QUADRUPED", None)
    with pytest.raises(mg.ModeRefused, match="not available: lie down to snake first"):
        mg.plan(s, "quadruped")


def test_fault_and_recovery():
    s = state()
    (t,) = mg.plan(s, "biped", [A])
    mg.begin(s, [t])
    mg.fail(s, t, [A], "fell: base pitch 60 deg")
    assert s.modes == {A: "fault", B: "snake"} and not s.running
    assert s.last_result == "snake->biped failed: fell: base pitch 60 deg"
    with pytest.raises(mg.ModeRefused, match=r"snake_a is in fault \(fell: base pitch 60 deg\)"):
        mg.plan(s, "biped", [A])
    assert names(mg.plan(s, "biped", [B])) == [("snake->biped", (B,))]  # the other agent
    (r,) = mg.plan(s, "snake", [A])
    assert r.name == "recover" and r.steps[-1].sequence == "recover"
    mg.begin(s, [r])
    mg.finish(s, r)
    assert s.modes[A] == "snake" and A not in s.faults


def test_a_bent_snake_straightens_on_a_request_for_snake():
    s = state()
    assert mg.plan(s, "snake") == []  # both lie straight: nothing to do
    (t,) = mg.plan(s, "snake", bent=[B])
    assert (t.name, t.snakes, t.target) == ("straighten", (B,), "snake")
    assert [st.kind for st in t.steps] == ["stop_gait", "keyframes"]
    assert t.steps[-1].sequence == "recover"
    assert names(mg.plan(s, "snake", [A], bent=[B])) == []  # only the snakes named
    assert names(mg.plan(s, "biped", [B], bent=[B])) == [("snake->biped", (B,))]
    mg.begin(s, [t])
    mg.finish(s, t)
    assert s.modes == {A: "snake", B: "snake"}
    (t,) = mg.plan(s, "biped", [A])
    mg.begin(s, [t])
    mg.finish(s, t)
    assert mg.plan(s, "snake", [A], bent=[A])[0].name == "biped->snake"  # a biped lies down


def test_a_fault_while_joined_takes_both_and_recovers_both():
    s = state("quadruped", "quadruped", attached=True)
    mg.fail(s, None, [B], "driver snake_b: servo 9 silent")
    assert s.modes == {A: "fault", B: "fault"} and s.attached
    assert s.last_result.startswith("fault on snake_a, snake_b")
    with pytest.raises(mg.ModeRefused, match="takes both snakes"):
        mg.plan(s, "snake", [B])
    (r,) = mg.plan(s, "snake")
    assert r.name == "recover" and [st.kind for st in r.steps] == [
        "stop_gait", "keyframes", "detach"]
    mg.begin(s, [r])
    mg.finish(s, r)
    assert s.modes == {A: "snake", B: "snake"} and not s.attached
