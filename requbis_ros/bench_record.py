"""The recorder's cost and completeness (``make bench ARGS="--only record"``).

One stack (bringup, sim free-running, both snakes crawling with linear progression) and
segments of ``seconds`` wall seconds, without and with a recorder process (the command
``bringup --record`` starts; each with-segment begins once it has subscribed), in the
order off, on, off, on, ..., off (``pairs`` with-segments), so that each segment with
the recorder is framed by two without it on the same machine seconds apart (other work
on a shared machine moves the real-time factor by tens of % from minute to minute):

- ``record.rtf_ratio``: the median over the with-segments of the stack's real-time factor
  (sim s per wall s, from /clock) with the recorder over the mean of the two segments
  around it without; ``record.rtf_ratio_min`` / ``_max``: the spread of those ratios.
- ``record.lost_fraction``: messages the publishers sent while the recorder was
  recording and that are not in its bags, over those sent: per topic with one publisher,
  the span of the publisher's sequence numbers (DDS counts every publish) between the
  first and the last message in the bag, against the messages in the bag.
  ``record.lost_checked_fraction``: the share of the bags' messages on such topics.
- ``record.bytes_per_s``: bag bytes per wall second of recording, at the stack's
  real-time factor then (``record.real_time_factor``); ``record.bytes_per_sim_s``: per
  sim second, which does not depend on the machine.
- ``record.cpu_fraction``: the recorder process's CPU time per wall second (of one core).
- ``record.load_avg``: the machine's 1-minute load average at the start (other work on
  it changes every figure here).
"""

from __future__ import annotations

import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

from requbis_ros.commander import Commander, stop_group
from requbis_ros.core.urdf import SNAKES

GAIT = "linear_progression"


def _cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _recorder_command(directory: str) -> list[str]:
    from requbis_ros.bringup import command, installed_dirs
    from requbis_ros.nodes import with_observers

    spec = with_observers([], record_dir=directory)[0]
    spec.parameters["snakes"] = list(SNAKES)
    lib, config = installed_dirs()
    return command(spec, lib, config)


def _lost(path: str, single: set[str]) -> tuple[int, int, int]:
    """(sent, in the bag, all messages in the bag) over the topics in ``single``."""
    from mcap.reader import make_reader

    first, last, count, total = {}, {}, {}, 0
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            total += 1
            topic = channel.topic
            if topic not in single:
                continue
            seq = message.sequence
            first[topic] = min(first.get(topic, seq), seq)
            last[topic] = max(last.get(topic, seq), seq)
            count[topic] = count.get(topic, 0) + 1
    sent = sum(last[t] - first[t] + 1 for t in count)
    return sent, sum(count.values()), total


def bench_record(seconds: float = 8.0, pairs: int = 6) -> dict:
    """The figures of the module doc, from ``pairs`` x (without, with) segments."""
    load = os.getloadavg()[0]
    work = tempfile.mkdtemp(prefix="requbis-bench-record-")
    rtf = {"off": [0.0, 0.0], "on": [0.0, 0.0]}  # sim s, wall s
    segments = []  # real-time factor of each segment, in order
    sent = kept = checked = total = 0
    bag_bytes, rec_wall, rec_sim, cpu = 0, 0.0, 0.0, 0.0
    try:
        with Commander.start(real_time_factor=0.0, quiet=True,  # on a ROS domain of its own
                             name="bench_record") as c:
            for s in SNAKES:
                c.set_gait(s, GAIT).check(f"/set_gait {s} {GAIT}")
            t_gait = c.sim_time()
            c.spin_until(lambda: c.sim_time() >= t_gait + 3.0, 120, "the gaits to run")
            for k in range(2 * pairs + 1):
                side = "on" if k % 2 else "off"
                rec = None
                if side == "on":
                    directory = os.path.join(work, f"bag{k}")
                    rec = subprocess.Popen(_recorder_command(directory), start_new_session=True,
                                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                           env=c.suite.env)
                    # measured once it has subscribed to the stack's topics
                    want = {f"/{s}/{t}" for s in SNAKES for t in ("joint_states", "ground_truth")}
                    c.spin_until(lambda: want <= _subscribed(c.node), 60,
                                 "the recorder's subscriptions")
                    cpu0 = _cpu_seconds(rec.pid)
                sim0, wall0 = c.sim_time(), time.monotonic()
                c.spin_until(lambda: time.monotonic() - wall0 >= seconds, seconds + 60, side)
                d_sim, d_wall = c.sim_time() - sim0, time.monotonic() - wall0
                rtf[side][0] += d_sim
                rtf[side][1] += d_wall
                segments.append(d_sim / d_wall)
                print(f"  {side:>3}: real-time factor {d_sim / d_wall:.3f} "
                      f"(load {os.getloadavg()[0]:.1f})", flush=True)
                if rec is not None:
                    cpu += _cpu_seconds(rec.pid) - cpu0
                    single = {name for name, _ in c.node.get_topic_names_and_types()
                              if c.node.count_publishers(name) == 1}
                    if stop_group(rec) != 0:
                        raise RuntimeError("the recorder did not stop cleanly")
                    path = os.path.join(directory, "run.mcap")
                    bag_bytes += os.path.getsize(path)
                    rec_wall += d_wall
                    rec_sim += d_sim
                    s_, k_, t_ = _lost(path, single)
                    sent, kept, total = sent + s_, kept + k_, total + t_
                    checked += k_
    finally:
        shutil.rmtree(work, ignore_errors=True)
    on = rtf["on"][0] / rtf["on"][1]
    ratios = [segments[k] / (0.5 * (segments[k - 1] + segments[k + 1]))
              for k in range(1, len(segments), 2)]
    return {"record.rtf_ratio": statistics.median(ratios),
            "record.rtf_ratio_min": min(ratios), "record.rtf_ratio_max": max(ratios),
            "record.real_time_factor": on,
            "record.lost_fraction": (sent - kept) / sent if sent else float("nan"),
            "record.lost_checked_fraction": checked / total if total else float("nan"),
            "record.bytes_per_s": bag_bytes / rec_wall,
            "record.bytes_per_sim_s": bag_bytes / rec_sim if rec_sim else float("nan"),
            "record.cpu_fraction": cpu / rec_wall, "record.load_avg": load}


def _subscribed(node) -> set[str]:
    """Topics a node named ``recorder`` subscribes to (one recorder runs at a time)."""
    out = set()
    for name, _ in node.get_topic_names_and_types():
        if any(i.node_name == "recorder" for i in node.get_subscriptions_info_by_topic(name)):
            out.add(name)
    return out


if __name__ == "__main__":
    import json

    args = [float(a) for a in sys.argv[1:3]]
    print(json.dumps(bench_record(args[0] if args else 8.0,
                                  int(args[1]) if len(args) > 1 else 6), indent=2))
