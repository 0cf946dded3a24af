"""Bus benchmark: the dynamixel backend's control loop against the virtual bus.

``bench_bus(seconds)`` returns (flat, name -> number):

- ``bus.hz``: cycles per second of the backend's loop for one 7-servo chain (snake_a: MX-28,
  5 x AX-12A, MX-28), each cycle :meth:`write` (one SYNC_WRITE of goal + speed) and
  :meth:`read` (a READ of each AX-12A, then one BULK_READ of the two MX-28, 10 bytes a
  servo), against the ``virtual_bus`` executable in a separate process with wire timing at
  1 Mbps, return delay 0 and an FTDI latency timer of 1 ms (``--usb-latency-model timer``,
  the emulator's default: a reply reaches the host at the timer's next tick, see
  :mod:`requbis_sim.virtual_bus`). Cycles over the whole run / its time.
- ``bus.wire_limit_hz``: the theoretical rate of that same loop with a host that takes no
  time at all (see :func:`wire_limit`); ``bus.ratio_to_wire_limit`` = ``bus.hz`` / it (the
  goal is >= 0.95).
- ``bus.fixed_hz``, ``bus.fixed_wire_limit_hz``, ``bus.fixed_ratio_to_wire_limit``: the same
  loop against the emulator with ``--usb-latency-model fixed`` (the whole 1 ms after every
  reply's last byte: the worst case of the timer), and its limit.
- ``bus.naive_hz``: in the same run, against the same emulator (timer model), a naive loop
  with dynamixel-sdk 4.1.0's defaults (``LATENCY_TIMER`` 16): for each servo one
  ``write2ByteTxRx`` of the goal and one ``readTxRx`` of position, speed and load;
  ``bus.naive_wire_limit_hz`` its limit.
- ``bus.hz_median`` (1 / the median cycle time: the rate without the cycles that other
  processes on the machine delayed), ``bus.cycle_ms_p99``, ``bus.cpu_cores`` (CPU time of
  the loop / wall time), ``bus.load_avg_1min`` (of the machine, at the end).
- ``bus.emulator_fifo`` (1: the emulator ran under SCHED_FIFO priority 60, which the bench
  asks for when the user may: an adapter is hardware and never waits for a CPU, so an
  emulator delayed by other processes would charge latency no adapter has) and
  ``bus.emulator_late_median_us`` / ``_p99_us`` (how late it wrote replies against the
  model; it never writes early).
- ``python -m requbis_ros.bench_bus --fifo 10 --no-naive`` gives the same figures as
  ``bus.fifo_*`` with the loop itself under SCHED_FIFO too (what ``chrt -f 10`` does for
  the driver on the robot): on a loaded 2-core machine the kernel then wakes the loop at
  once instead of after another process's time slice.

The limits (10 bits a byte at ``baud``; ``L`` = the latency timer; return delay 0). The
loop's transactions that wait for a reply, each with the bytes it puts on the wire (the
instruction, any reply-less instruction sent just before it, and its status packets)::

    B_sync = 8 + n * (1 + 4) = 43        SYNC_WRITE of goal + speed to n = 7 servos
    B_read = 8 + (6 + 10)    = 24        READ instruction + its status packet (each AX-12A)
    B_bulk = (7 + 3 * n_mx) + n_mx * (6 + 10) = 45   BULK_READ + the two MX status packets

- timer model (an FTDI chip: the latency timer restarts at every send to the host, an idle
  chip sends every L, so sends fall on a grid of period L): a transaction that starts at a
  tick (the host answers at once) has its reply at the first tick after its last byte,
  ``L * ceil(10 * B / baud / L)``. Here the first READ carries the SYNC_WRITE
  (43 + 24 bytes = 0.67 ms), the others 0.24 ms, the bulk read 0.45 ms: each fits one
  period, ``T = (n_ax + 1) * L = 6 ms``, **166.7 Hz**. The sum of wire times (2.08 ms)
  does not show: it hides inside the periods. A host must answer within the slack of the
  period (0.33 ms after the tick for the first READ) or the transaction takes two.
- fixed model: ``T = 10/baud * (B_sync + B_bulk + n_ax * B_read) + (1 + n_ax) * L =
  2.08 ms + 6 ms = 8.08 ms``, 123.8 Hz (the figure of the first version of this bench).

Six periods a cycle is the least with Protocol 1.0 on a half-duplex chain: the AX-12A has
no BULK_READ, and an instruction sent before the previous reply's end would collide with
it (the host sees a reply only a tick after it ended). The servos' processing time between
an instruction and its reply (some 10..50 us) is not in the limits (the emulator has none).

``python -m requbis_ros.bench_bus [seconds] [--fifo PRIO] [--no-naive]`` prints the
figures as JSON.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from requbis_ros.backends import dxl_bus
from requbis_ros.backends.dynamixel import READ_LEN, from_options
from requbis_ros.commander import stop_group
from requbis_ros.core import model
from requbis_sim.virtual_bus import ControlClient

REPO = Path(__file__).resolve().parents[1]
BAUD = 1_000_000
USB_LATENCY = 0.001


def transactions(n_mx: int = 2, n_ax: int = 5, read_len: int = READ_LEN) -> list[int]:
    """Bytes on the wire of each transaction of one cycle that waits for a reply, in the
    backend's order (module doc): the SYNC_WRITE rides with the first."""
    n = n_mx + n_ax
    out = [dxl_bus.wire_bytes_read(read_len)] * n_ax
    if n_mx >= 2:
        out.append(dxl_bus.wire_bytes_bulk_read([read_len] * n_mx))
    else:
        out += [dxl_bus.wire_bytes_read(read_len)] * n_mx
    out[0] += dxl_bus.wire_bytes_sync_write(n, 4)
    return out


def cycle_time(byte_counts: list[int], model: str = "timer", baud: int = BAUD,
               latency: float = USB_LATENCY) -> float:
    """Seconds of a cycle of these transactions with a host that takes no time."""
    wire = [b * 10.0 / baud for b in byte_counts]
    if latency <= 0:
        return sum(wire)
    if model == "fixed":
        return sum(wire) + len(wire) * latency
    return sum(latency * math.ceil(w / latency - 1e-9) for w in wire)


def wire_limit(n_mx: int = 2, n_ax: int = 5, read_len: int = READ_LEN, baud: int = BAUD,
               latency: float = USB_LATENCY, model: str = "timer") -> float:
    """Theoretical cycles per second of the backend's loop (module doc)."""
    return 1.0 / cycle_time(transactions(n_mx, n_ax, read_len), model, baud, latency)


def naive_wire_limit(n: int = 7, baud: int = BAUD, latency: float = USB_LATENCY,
                     model: str = "timer") -> float:
    """The naive loop's: per servo WRITE 2 bytes (9 + 6) and READ 6 bytes (8 + 12)."""
    return 1.0 / cycle_time([9 + 6, 8 + 12] * n, model, baud, latency)


EMULATOR_FIFO = 60  # SCHED_FIFO priority of the emulator: above the bench loop's (--fifo 10)
# and the drivers' (thread_priority 50), as an adapter is hardware that no process delays


def _emulator_priority() -> None:
    """In the emulator's process: SCHED_FIFO if the user may (else it stays normal). A USB
    adapter is hardware that never waits for a CPU; an emulator that other processes
    delay would charge the loop latency no adapter has (see ``bus.emulator_late_*``)."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(EMULATOR_FIFO))
    except (OSError, AttributeError):
        pass


def start_virtual_bus(tmp: str, snake: str = "snake_a") -> tuple[subprocess.Popen, str, str]:
    """The emulator of ``snake``'s chain (wire timing, the FTDI timer model) in a process of
    its own, output to ``<tmp>/<snake>.log``; (process, link, control socket)."""
    link, sock = os.path.join(tmp, f"{snake}.tty"), os.path.join(tmp, f"{snake}.sock")
    log_path = os.path.join(tmp, f"{snake}.log")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO)] + [
        p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    with open(log_path, "w") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "requbis_sim.virtual_bus", "--snake", snake, "--link",
             link, "--control", sock, "--return-delay", "0", "--wire-timing",
             "--usb-latency-ms", str(USB_LATENCY * 1e3), "--usb-latency-model", "timer",
             "--baudrate", str(BAUD)],
            stdout=log, stderr=subprocess.STDOUT, text=True, env=env,
            start_new_session=True, preexec_fn=_emulator_priority)
    deadline = time.monotonic() + 30.0
    while True:
        with open(log_path) as f:
            text = f.read()
        if "virtual_bus: control" in text:
            return proc, link, sock
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError(f"virtual_bus did not start: {text}")
        time.sleep(0.05)


def stop(proc: subprocess.Popen) -> None:
    stop_group(proc, timeout=10)


def run_backend_loop(port: str, seconds: float, busy_wait: float | None = None
                     ) -> tuple[list[float], float]:
    """Cycle times (s) of write + read for ``seconds``, and the process's CPU use (cores).
    ``busy_wait``: the backend's parameter (us; None = its default)."""
    names = model.joint_names("snake_a")
    lo, hi = model.joint_limits()
    options = {} if busy_wait is None else {"busy_wait": busy_wait}
    backend = from_options(names, lo, hi, port=port, snake="snake_a", latency_timer=16.0,
                           **options)
    backend.open()
    try:
        backend.torque(True)
        q0 = backend.read().positions
        times = []
        # the goals are computed before (the loop under test is the backend's, not numpy's)
        k = np.arange(1000)[:, None]
        goals = np.clip(q0 + 0.3 * np.sin(0.01 * k + np.arange(7)), lo + 0.1, hi - 0.1)
        cpu0 = time.process_time()
        t_start = time.monotonic()
        t_prev = t_start
        k = 0
        while t_prev - t_start < seconds:
            backend.write(goals[k % len(goals)])
            backend.read()
            t = time.monotonic()
            times.append(t - t_prev)
            t_prev = t
            k += 1
        cpu = (time.process_time() - cpu0) / max(1e-9, t_prev - t_start)
        missed = sum(s.timeouts + s.corrupt for s in backend.servos)
        if missed:
            print(f"bench_bus: {missed} replies missed or damaged", file=sys.stderr)
        backend.torque(False)
        return times, cpu
    finally:
        backend.close()


def run_naive_loop(port: str, seconds: float) -> list[float]:
    """One write and one read per servo with dynamixel-sdk's defaults."""
    import dynamixel_sdk as sdk

    ph = sdk.PortHandler(port)
    if not ph.openPort() or not ph.setBaudRate(BAUD):
        raise RuntimeError(f"dynamixel-sdk cannot open {port}")
    pk = sdk.PacketHandler(1.0)
    ids = list(range(1, 8))
    centre = {i: 2048 if i in (1, 7) else 512 for i in ids}
    times = []
    try:
        t_start = time.monotonic()
        t_prev = t_start
        k = 0
        while t_prev - t_start < seconds:
            for i in ids:
                pk.write2ByteTxRx(ph, i, 30, centre[i] + (k % 20))
                pk.readTxRx(ph, i, 36, 6)
            t = time.monotonic()
            times.append(t - t_prev)
            t_prev = t
            k += 1
    finally:
        ph.closePort()
    return times


def set_latency_model(sock: str, model: str) -> None:
    with ControlClient(sock) as c:
        reply = c.send("timing", usb_latency_model=model)
    if not reply.get("ok"):
        raise RuntimeError(f"virtual_bus refused latency model {model}: {reply}")


def bench_bus(seconds: float = 10.0, rounds: int = 4, naive: bool = True) -> dict:
    """The bus figures (module doc): ``seconds`` for the backend's loop with its defaults
    (timer model), and half of it each for the same loop against the fixed model and for
    the naive loop (unless ``naive`` is False), interleaved in ``rounds`` rounds so that
    all see the same load from other processes on the machine."""
    times: list[float] = []
    fixed: list[float] = []
    naive_times: list[float] = []
    cpu = 0.0
    part = max(0.25, seconds / rounds)
    with tempfile.TemporaryDirectory(prefix="requbis-bench-bus-") as tmp:
        proc, link, sock = start_virtual_bus(tmp)
        try:
            for _ in range(rounds):
                t, c = run_backend_loop(link, part)
                times += t
                cpu += c / rounds
                set_latency_model(sock, "fixed")
                fixed += run_backend_loop(link, part / 2.0)[0]
                set_latency_model(sock, "timer")
                if naive:
                    naive_times += run_naive_loop(link, part / 2.0)
            with ControlClient(sock) as c:
                late = c.send("status")["timing"]
            emulator_fifo = os.sched_getscheduler(proc.pid) == os.SCHED_FIFO
        finally:
            stop(proc)
    cycles = np.array(times)
    hz = len(cycles) / float(cycles.sum())
    fixed_hz = len(fixed) / float(np.sum(fixed))
    limit = wire_limit()
    fixed_limit = wire_limit(model="fixed")
    out = {
        "bus.hz": round(hz, 2),
        "bus.ratio_to_wire_limit": round(hz / limit, 4),
        "bus.wire_limit_hz": round(limit, 2),
        "bus.hz_median": round(1.0 / float(np.median(cycles)), 2),
        "bus.cycle_ms_p99": round(1e3 * float(np.percentile(cycles, 99)), 3),
        "bus.cpu_cores": round(cpu, 3),
        "bus.fixed_hz": round(fixed_hz, 2),
        "bus.fixed_wire_limit_hz": round(fixed_limit, 2),
        "bus.fixed_ratio_to_wire_limit": round(fixed_hz / fixed_limit, 4),
        "bus.load_avg_1min": round(os.getloadavg()[0], 2),
        "bus.emulator_fifo": int(emulator_fifo),
        "bus.emulator_late_median_us": late.get("late_median_us", -1.0),
        "bus.emulator_late_p99_us": late.get("late_p99_us", -1.0),
    }
    if naive:
        out["bus.naive_hz"] = round(len(naive_times) / float(np.sum(naive_times)), 2)
        out["bus.naive_wire_limit_hz"] = round(naive_wire_limit(), 2)
    return out


def main(argv=None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="bench_bus", description="the bus figures as JSON")
    ap.add_argument("seconds", nargs="?", type=float, default=10.0)
    ap.add_argument("--no-naive", action="store_true", help="skip the naive SDK loop")
    ap.add_argument("--fifo", type=int, default=0, metavar="PRIO",
                    help="run the loop and the emulator with SCHED_FIFO at PRIO (as "
                         "`chrt -f PRIO`; needs the privilege)")
    args = ap.parse_args(argv)
    if args.fifo:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.fifo))  # children inherit
    out = bench_bus(args.seconds, naive=not args.no_naive)
    if args.fifo:
        out = {k.replace("bus.", "bus.fifo_", 1): v for k, v in out.items()}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
