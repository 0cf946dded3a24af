"""A/B of the planners' CPU priority: ``bench_realtime`` with the gait node's and the mode
manager's autogroup niceness set to N (docs/DESIGN.md, "CPU priority", 2026-12-20).

    python tools/priority_ab.py N [WINDOW_S]      # e.g. 0 then 10, alternating, same load

Starts the stack as ``make bench ARGS="--only realtime"`` does, then writes N into
``/proc/<pid>/autogroup`` of those two processes (each leads its session under bringup; a
user may set a niceness of 0 or more on their own processes' autogroups), and prints the
realtime figures. The gait node and the mode manager run at 0: at 10 their trajectories
came late on a busy machine (docs/DESIGN.md, "CPU priority").
"""
import json
import os
import sys

from requbis_ros import bench, commander
from requbis_ros.node_glue import write_autogroup

if len(sys.argv) < 2:
    sys.exit(__doc__)
NICE = int(sys.argv[1])
WHO = ("gait", "mode_manager")
_start = commander.Commander.start.__func__


def _tree(pid: int) -> list[int]:
    try:
        kids = [int(k) for k in open(f"/proc/{pid}/task/{pid}/children").read().split()]
    except OSError:
        return []
    return kids + [g for k in kids for g in _tree(k)]


def _exe(pid: int) -> str:
    cmd = open(f"/proc/{pid}/cmdline").read().split("\0")
    exe = os.path.basename(cmd[0])
    return os.path.basename(cmd[1]) if exe.startswith("python") and len(cmd) > 1 else exe


def _start_reniced(cls, **kw):
    c = _start(cls, **kw)
    found = {_exe(pid): pid for pid in _tree(c.suite.proc.pid)}
    missing = [w for w in WHO if w not in found]
    if missing:
        c.close()
        sys.exit(f"no {missing} among the stack's processes {sorted(found)}")
    for w in WHO:
        problem = write_autogroup(found[w], NICE)
        if problem:
            c.close()
            sys.exit(f"{w}: {problem}")
    return c


commander.Commander.start = classmethod(_start_reniced)
out = bench.bench_realtime(float(sys.argv[2]) if len(sys.argv) > 2 else 60.0, 200)
print(json.dumps({"nice": NICE, "load_avg": os.getloadavg()[0],
                  **{k: round(v, 4) for k, v in out.items()}}))
