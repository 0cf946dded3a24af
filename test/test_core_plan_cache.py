"""The plan cache: plans kept on disk across runs, keyed by the core's code."""

import os
import pickle

import pytest

from requbis_ros.core import plan_cache as pc


def counting(value):
    calls = []

    def compute():
        calls.append(1)
        return value
    return compute, calls


def test_a_plan_is_computed_once_and_read_back_by_another_run(tmp_path):
    compute, calls = counting({"plan": [1.0, 2.0]})
    assert pc.PlanCache(tmp_path).get("legged", ("creep",), compute) == {"plan": [1.0, 2.0]}
    again = pc.PlanCache(tmp_path)  # a new run: nothing in memory
    assert again.get("legged", ("creep",), compute) == {"plan": [1.0, 2.0]}
    assert len(calls) == 1 and (again.hits, again.misses) == (1, 0)
    # other arguments, another plan
    assert again.get("legged", ("biped_walk",), lambda: "walk") == "walk"
    assert again.misses == 1


def test_a_changed_core_is_a_new_key(tmp_path, monkeypatch):
    cache = pc.PlanCache(tmp_path)
    cache.get("g", (1,), lambda: "old")
    monkeypatch.setattr(pc, "code_digest", lambda: "another core")
    assert cache.get("g", (1,), lambda: "new") == "new"


def test_the_digest_covers_every_core_source():
    from pathlib import Path

    d = pc.code_digest()
    assert len(d) == 64 and d == pc.code_digest()
    assert len(list(Path(pc.__file__).parent.glob("*.py"))) > 20  # (the whole core)


def test_a_torn_file_is_planned_again_and_replaced(tmp_path):
    cache = pc.PlanCache(tmp_path)
    cache.get("g", (1,), lambda: "good")
    path = cache.path("g", (1,))
    path.write_bytes(path.read_bytes()[:5])  # a write cut short (not by us: ours rename)
    assert cache.get("g", (1,), lambda: "again") == "again"
    assert pc.PlanCache(tmp_path).get("g", (1,), lambda: "third") == "again"
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


def test_a_file_that_holds_something_else_is_planned_again(tmp_path):
    """A foreign pickle (another value, another plan's key) is not taken for the plan."""
    cache = pc.PlanCache(tmp_path)
    cache.get("g", (1,), lambda: ("plan", 1))
    path = cache.path("g", (1,))
    for foreign in (42, ("another key", ("plan", 9)), (cache.key("g", (2,)), "other")):
        path.write_bytes(pickle.dumps(foreign))
        assert pc.PlanCache(tmp_path).get("g", (1,), lambda: ("plan", 2)) == ("plan", 2)
    assert pc.PlanCache(tmp_path).get("g", (1,), lambda: "unused") == ("plan", 2)


def test_a_path_that_is_a_file_says_so(tmp_path):
    (tmp_path / "plans").write_text("")
    assert pc.PlanCache(tmp_path / "plans").problem == f"{tmp_path / 'plans'} is not a directory"


@pytest.mark.skipif(not hasattr(os, "getuid"), reason="POSIX permissions")
def test_a_directory_others_can_write_is_not_used(tmp_path):
    d = tmp_path / "shared"
    d.mkdir()
    d.chmod(0o777)
    cache = pc.PlanCache(d)
    assert "writable by others" in cache.problem and cache.directory is None
    compute, calls = counting(3)
    cache.get("g", (), compute)
    cache.get("g", (), compute)
    assert len(calls) == 2 and os.listdir(d) == []


def test_a_directory_that_cannot_be_made_says_why(tmp_path):
    (tmp_path / "file").write_text("")
    cache = pc.PlanCache(tmp_path / "file" / "plans")
    assert cache.problem and cache.directory is None
    assert cache.get("g", (), lambda: 5) == 5


def test_no_directory_keeps_nothing():
    cache = pc.PlanCache(None)
    assert cache.problem == "" and cache.get("g", (), lambda: 7) == 7 and cache.misses == 1


def test_the_made_directory_is_private(tmp_path):
    pc.PlanCache(tmp_path / "a" / "plans")
    assert (tmp_path / "a" / "plans").stat().st_mode & 0o077 == 0


def test_the_biped_drive_reads_its_checked_gaits_from_the_cache(tmp_path):
    """What the gait node's planning process does: the second run plans nothing."""
    from requbis_ros.core.biped_drive import BipedDrive
    from requbis_ros.core.drive import Twist

    first = BipedDrive(check=False, cache=pc.PlanCache(tmp_path))
    p1 = first.plan(Twist(0.0, 0.0, 0.01))
    second = BipedDrive(check=False, cache=pc.PlanCache(tmp_path))
    p2 = second.plan(Twist(0.0, 0.0, 0.01))
    assert second.cache.misses == 0 and second.cache.hits >= 1
    assert p2.gait == p1.gait == "turn" and p2.speed == p1.speed
    assert p2.sequences[0].duration == p1.sequences[0].duration
