"""The dynamixel backend against the in-process virtual bus (no ROS).

Each test builds a fresh :class:`VirtualBus` (a pty in a thread of this process) and a
:class:`DynamixelBackend` on it. Timeouts use ``latency_timer`` 60 ms (about 120 ms a
missing reply): short enough for the silence tests, long enough for a loaded 2-core
machine (at 20 ms, beside two busy processes, the emulator thread was once kept from a
core for longer than a reply's deadline: an undamaged servo read as not fresh).
Waits poll with deadlines; nothing sleeps a fixed time.
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np
import pytest

from requbis_ros.backends import DIAG_ERROR, DIAG_OK, DIAG_WARN, BackendError
from requbis_ros.backends import dxl_protocol as ct
from requbis_ros.backends.dxl_bus import DxlBus, packet
from requbis_ros.backends.dxl_protocol import status_packet
from requbis_ros.backends.dynamixel import DynamixelBackend, from_options
from requbis_ros.backends.servo_table import ServoTable, default_table_path
from requbis_ros.core import model as m
from requbis_sim.virtual_bus import VirtualBus, default_servos

NAMES = m.joint_names("snake_a")
LO, HI = m.joint_limits()
LATENCY_MS = 60.0


@pytest.fixture(autouse=True)
def short_switch_interval():
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-4)  # the emulator thread answers promptly
    yield
    sys.setswitchinterval(old)


def make_bus(servos=None, **kw) -> VirtualBus:
    return VirtualBus(default_servos("snake_a") if servos is None else servos, **kw).start()


def make_backend(bus: VirtualBus, **kw) -> DynamixelBackend:
    kw.setdefault("latency_timer", LATENCY_MS)
    kw.setdefault("reprobe_period", 0.05)
    return from_options(NAMES, LO, HI, port=bus.port, snake="snake_a", **kw)


@pytest.fixture
def bus():
    b = make_bus()
    yield b
    b.stop()


@pytest.fixture
def backend(bus):
    be = make_backend(bus)
    be.open()
    be.torque(True)
    yield be
    be.close()


def poll(fn, pred, timeout=5.0, message="condition"):
    deadline = time.monotonic() + timeout
    while True:
        value = fn()
        if pred(value):
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"{message} not reached in {timeout} s, last {value!r}")


def reg(bus, dxl_id, name):
    return bus.register(dxl_id, name)


def wait_reg(bus, dxl_id, name, value, timeout=5.0):
    """Broadcasts and unacknowledged writes have no reply: the emulator thread applies
    them a moment after the call returns."""
    poll(lambda: bus.register(dxl_id, name), lambda v: v == value, timeout,
         f"ID {dxl_id} {name} == {value}")


def servo_diag(backend, dxl_id):
    return next(d for d in backend.diagnostics() if d.values.get("id") == dxl_id)


def bus_diag(backend):
    return backend.diagnostics()[0]


def ticks(q, dxl_id):
    table = ServoTable.from_file(default_table_path(), "snake_a", NAMES, LO, HI)
    return table.by_id(dxl_id).to_ticks(q)


# --- configure ------------------------------------------------------------------------


def test_configure_checks_and_sets_the_settings(bus):
    assert reg(bus, 3, "return_delay_time") == 250  # factory
    be = make_backend(bus)
    be.open()
    try:
        assert all(reg(bus, i, "return_delay_time") == 0 for i in range(1, 8))
        assert all(reg(bus, i, "status_return_level") == 2 for i in range(1, 8))
        assert "return delay time set from 250 to 0" in servo_diag(be, 3).values["notes"]
        assert be.bus.return_delay_s == 0.0
        assert all(reg(bus, i, "torque_enable") == 0 for i in range(1, 8))  # not yet
    finally:
        be.close()


def test_configure_without_setting_warns(bus):
    be = make_backend(bus, set_servo_settings=False)
    be.open()
    try:
        assert reg(bus, 3, "return_delay_time") == 250
        assert "wanted 0 (set_servo_settings false)" in servo_diag(be, 3).values["notes"]
        assert be.bus.return_delay_s == pytest.approx(0.0005)
    finally:
        be.close()


def test_missing_servo_fails_configure_naming_the_id():
    b = make_bus([s for s in default_servos("snake_a") if s[0] != 4])
    try:
        be = make_backend(b, ping_retries=2)
        with pytest.raises(BackendError, match=r"servo ID 4 \(snake_a_joint_3, AX-12A\) does "
                                               r"not answer PING \(2 tries"):
            be.open()
        assert not be.bus.is_open
    finally:
        b.stop()


def test_mx_at_factory_baud_is_missing_with_a_hint():
    b = make_bus(mx_factory_baud=True)
    try:
        with pytest.raises(BackendError, match=r"ID 1 .*ID 7 .*57600"):
            make_backend(b, ping_retries=1).open()
    finally:
        b.stop()


def test_wrong_model_is_refused():
    servos = default_servos("snake_a")
    servos[6] = (7, "AX-12A")
    b = make_bus(servos)
    try:
        with pytest.raises(BackendError, match=r"ID 7 \(snake_a_joint_6, MX-28\): model "
                                               r"number 12 \(AX-12A\), the table says MX-28"):
            make_backend(b).open()
    finally:
        b.stop()


def test_wheel_mode_and_narrow_angle_limits_are_refused(bus):
    bus.servo(2).poke("ccw_angle_limit", 0)
    bus.servo(2).poke("cw_angle_limit", 0)
    with pytest.raises(BackendError, match=r"ID 2 .* wheel mode"):
        make_backend(bus).open()
    bus.servo(2).poke("ccw_angle_limit", 819)  # +90 deg: the table wants +110
    with pytest.raises(BackendError, match=r"ID 2 .*ticks 137..887, outside the servo's "
                                           r"angle limits 0..819"):
        make_backend(bus).open()


def test_bad_table_or_port_is_refused(tmp_path):
    with pytest.raises(BackendError, match="needs a port"):
        from_options(NAMES, LO, HI, port="")
    path = tmp_path / "servos.yaml"
    path.write_text("snake_a:\n  snake_a_joint_0: {id: 1, model: MX-28}\n")
    with pytest.raises(BackendError, match=r"missing joint\(s\)"):
        from_options(NAMES, LO, HI, port="/dev/null", servos=str(path))
    with pytest.raises(BackendError, match="cannot open /nonexistent"):
        from_options(NAMES, LO, HI, port="/nonexistent/tty").open()


# --- activate, the loop ---------------------------------------------------------------


def test_activate_holds_the_present_positions(bus):
    bus.set_position(3, 700, goal_too=False)  # somewhere else than its goal
    be = make_backend(bus)
    be.open()
    try:
        be.torque(True)
        assert all(reg(bus, i, "torque_enable") == 1 for i in range(1, 8))
        assert reg(bus, 3, "goal_position") == 700  # hold where it is: no jump
        r = be.read()
        assert r.fresh.all()
        assert r.positions[2] == pytest.approx((700 - 512) * math.radians(300) / 1024)
    finally:
        be.close()


def test_activation_survives_one_damaged_reply(bus):
    """A servo whose reply is lost once while it is activated is asked again
    (``read_retries``), not dropped from the loop."""
    be = make_backend(bus)
    be.open()
    try:
        for dxl_id in (3, 5):
            bus.corrupt_next(1, dxl_id=dxl_id)
        be.torque(True)
        assert all(reg(bus, i, "torque_enable") == 1 for i in range(1, 8))
        assert be.read().fresh.all()
        assert servo_diag(be, 3).level == DIAG_OK and servo_diag(be, 5).level == DIAG_OK
    finally:
        be.close()


def test_goals_follow_by_one_sync_write(bus, backend):
    goal = np.array([0.5, -0.4, 0.3, 0.0, -1.0, 1.2, -0.6])
    before = bus.stats["packets"]
    backend.write(goal)
    backend.read()
    assert bus.stats["packets"] == before + 1 + 6  # one packet for the whole chain + reads
    for i in range(1, 8):
        assert reg(bus, i, "goal_position") == ticks(goal[i - 1], i)
        speed = reg(bus, i, "moving_speed")
        assert speed == (round(55 / 0.114) if i in (1, 7) else round(59 / 0.111))
        assert speed != 0
    # the servos move there, and the reads show it
    r = poll(backend.read, lambda r: np.all(np.abs(r.positions - goal) < 0.01),
             message="the joints at the goal")
    assert r.fresh.all()


def test_read_cycle_is_bulk_plus_single_reads(bus, backend):
    bus.set_position(7, 3000)
    before = bus.stats["packets"]
    t0 = time.monotonic()
    r = backend.read()
    t1 = time.monotonic()
    assert bus.stats["packets"] == before + 1 + 5  # BULK_READ (IDs 1, 7) + 5 AX READs
    assert t0 <= r.stamp <= t1
    assert r.positions[6] == pytest.approx((3000 - 2048) * 2 * math.pi / 4096)
    d = servo_diag(backend, 7)
    assert d.level == DIAG_OK and d.values["voltage_V"] == 12.0
    assert d.values["temperature_C"] == 30 and d.values["torque_limit"] == 1023


def test_goal_outside_the_limits_is_refused_unwritten(bus, backend):
    backend.write(np.zeros(7))
    before = [reg(bus, i, "goal_position") for i in range(1, 8)]
    bad = np.zeros(7)
    bad[4] = HI[4] + 0.01
    with pytest.raises(BackendError, match="snake_a_joint_4 .* outside its limits"):
        backend.write(bad)
    with pytest.raises(BackendError, match="non-finite"):
        backend.write(np.full(7, math.nan))
    assert [reg(bus, i, "goal_position") for i in range(1, 8)] == before


def test_narrower_table_limits_are_the_backends(bus, tmp_path):
    text = default_table_path().read_text().replace(
        "snake_a_joint_2: {id: 3, model: AX-12A, direction: 1, zero_offset_deg: 0.0, "
        "lower_deg: -110.0, upper_deg: 110.0}",
        "snake_a_joint_2: {id: 3, model: AX-12A, direction: -1, zero_offset_deg: 0.0, "
        "lower_deg: -90.0, upper_deg: 90.0}")
    path = tmp_path / "servos.yaml"
    path.write_text(text)
    be = make_backend(bus, servos=str(path))
    be.open()
    try:
        assert be.upper[2] == pytest.approx(math.pi / 2) and be.upper[1] == HI[1]
        be.torque(True)
        with pytest.raises(BackendError, match="outside its limits"):
            be.write(np.array([0, 0, 1.6, 0, 0, 0, 0]))
        be.write(np.array([0, 0, 0.5, 0, 0, 0, 0]))
        wait_reg(bus, 3, "goal_position", round(512 - 0.5 / math.radians(300) * 1024))
    finally:
        be.close()


def test_torque_off_every_servo(bus, backend):
    backend.torque(False)  # a broadcast, then each ID acknowledged
    assert all(reg(bus, i, "torque_enable") == 0 for i in range(1, 8))
    with pytest.raises(BackendError, match="torque is off"):
        backend.write(np.zeros(7))


# --- faults ---------------------------------------------------------------------------


def test_silent_servo_is_dropped_reprobed_and_restored(bus, backend):
    bus.set_silent(3)
    r = backend.read()  # the first cycle already shows it
    assert not r.fresh[2] and r.fresh.sum() == 6
    assert servo_diag(backend, 3).level == DIAG_WARN
    for _ in range(2):
        backend.read()
    d = servo_diag(backend, 3)
    assert d.level == DIAG_ERROR and "dropped from the loop" in d.message
    assert d.values["timeouts"] == "3" or d.values["timeouts"] == 3
    assert bus_diag(backend).level == DIAG_WARN and "IDs [3] dropped" in bus_diag(backend).message
    # the others carry on: read and written, without waiting for ID 3
    goal = np.full(7, 0.2)
    backend.write(goal)
    wait_reg(bus, 2, "goal_position", ticks(0.2, 2))
    # no re-probe PING in the measured cycle (on a slow machine wait_reg can outlast the
    # 50 ms reprobe_period)
    backend.servos[2].next_probe = time.monotonic() + 60.0
    packets, timeouts = bus.stats["packets"], backend.bus.stats["timeouts"]
    r = backend.read()
    assert r.fresh.sum() == 6 and not r.fresh[2]
    # one BULK_READ and four READs: ID 3 is not asked (no timeout to wait for)
    assert bus.stats["packets"] - packets == 5 and backend.bus.stats["timeouts"] == timeouts
    # it comes back: re-probed, verified, held where it is, the driver told to resync
    backend.servos[2].next_probe = 0.0
    bus.set_silent(3, False)
    bus.set_position(3, 600)
    r = poll(backend.read, lambda r: r.fresh.all(), message="ID 3 back in the loop")
    assert reg(bus, 3, "goal_position") == 600 and reg(bus, 3, "torque_enable") == 1
    mask = backend.take_resync()
    assert mask is not None and mask.tolist() == [False, False, True] + [False] * 4
    assert backend.take_resync() is None
    assert servo_diag(backend, 3).level == DIAG_OK


def test_silent_mx_does_not_silence_the_other(bus, backend):
    bus.set_silent(1)
    r = backend.read()
    assert r.fresh.tolist() == [False] + [True] * 6  # ID 7 read singly after the bulk
    bus.set_silent(1, False)


def test_corrupt_replies_are_retried_and_counted(bus, backend):
    bus.corrupt_next(1, dxl_id=4)
    r = backend.read()
    assert r.fresh.all()
    d = servo_diag(backend, 4)
    assert d.values["corrupt_replies"] == 1 and d.values["retries"] == 1
    assert d.level == DIAG_OK and "1 damaged" in d.message
    bus.corrupt_next(1, dxl_id=1)  # inside the bulk read: ID 7's packet still counts
    assert backend.read().fresh.all()
    assert servo_diag(backend, 1).values["corrupt_replies"] == 1
    for mode in ("noise", "bitflip", "truncate"):
        bus.corrupt_next(1, dxl_id=5, mode=mode)
        assert backend.read().fresh.all(), mode
    # more damage than retries: not fresh this cycle (never the old value as new)
    bus.corrupt_next(2, dxl_id=6)
    r = backend.read()
    assert not r.fresh[5] and r.fresh.sum() == 6
    assert servo_diag(backend, 6).values["missed_in_a_row"] == 1
    assert backend.read().fresh.all()


def test_overload_shutdown_and_rearm(bus, backend):
    backend.write(np.zeros(7))
    bus.inject_overload(1)
    backend.read()
    d = servo_diag(backend, 1)
    assert d.level == DIAG_ERROR and "overload shutdown" in d.message and "rearm" in d.message
    assert d.values["torque_limit"] == 0 and d.values["error"] == "overload"
    ok, msg = backend.rearm()  # the cause is still there: it trips again
    assert not ok and "ID 1" in msg and "again" in msg
    bus.inject_overload(1, False)
    bus.set_position(1, 2200, goal_too=False)  # it sagged while limp
    ok, msg = backend.rearm()
    assert ok and "re-armed ID 1" in msg, msg
    assert reg(bus, 1, "torque_limit") == 1023
    assert reg(bus, 1, "goal_position") == 2200  # holds where it is, no jump
    assert backend.take_resync().tolist() == [True] + [False] * 6
    backend.read()
    assert servo_diag(backend, 1).level == DIAG_OK
    assert backend.rearm() == (True, "no servo is shut down; nothing to re-arm")


def test_overheat_shutdown(bus, backend):
    bus.inject_overheat(5)
    backend.read()
    d = servo_diag(backend, 5)
    assert d.level == DIAG_ERROR and "overheating shutdown" in d.message
    assert d.values["temperature_C"] == 75
    bus.inject_overheat(5, False)
    assert backend.rearm()[0]


def test_voltage_out_of_range_warns(bus, backend):
    bus.set_voltage(5.2)
    backend.read()
    d = servo_diag(backend, 2)
    assert d.level == DIAG_WARN and "input voltage 5.2 V outside 6.0..14.0 V" in d.message
    assert d.values["voltage_V"] == 5.2
    bus.set_voltage(15.0)  # above the AX's 14 V, inside the MX's 16 V
    backend.read()
    assert servo_diag(backend, 2).level == DIAG_WARN and servo_diag(backend, 1).level == DIAG_OK
    bus.set_voltage(12.0)
    backend.read()
    assert servo_diag(backend, 2).level == DIAG_OK


def test_unplug_and_replug(tmp_path):
    link = str(tmp_path / "ttyDXL")
    b = make_bus(link=link)
    try:
        be = make_backend(b, reconnect_max_backoff=0.2)
        be.open()
        be.torque(True)
        be.write(np.full(7, 0.1))
        b.unplug()
        with pytest.raises(BackendError, match="unplugged"):
            be.read()
        assert bus_diag(be).level == DIAG_ERROR and "port lost" in bus_diag(be).message
        with pytest.raises(BackendError, match="lost"):
            be.write(np.zeros(7))
        # while away: it keeps trying, with a backoff, without crashing
        with pytest.raises(BackendError):
            be.read()
        b.power_cycle()  # and the servos lost their RAM meanwhile (torque off)
        b.set_position(4, 600)
        b.replug()

        def try_read():
            try:
                return be.read()
            except BackendError:
                return None
        poll(try_read, lambda r: r is not None and r.fresh.all(), message="reconnected")
        assert bus_diag(be).level == DIAG_OK and bus_diag(be).values["reconnects"] == 1
        # verified again and torque-safe: held where they are, torque as before
        assert b.register(4, "goal_position") == 600
        assert all(b.register(i, "torque_enable") == 1 for i in range(1, 8))
        assert be.take_resync().all()
        be.write(np.full(7, 0.1))
        wait_reg(b, 2, "goal_position", ticks(0.1, 2))
        be.close()
    finally:
        b.stop()


def test_status_return_level_one(bus):
    for i in range(1, 8):
        bus.servo(i).poke("status_return_level", 1)
    be = make_backend(bus, status_return_level=1)
    be.open()
    try:
        be.torque(True)  # unacknowledged writes
        for i in range(1, 8):
            wait_reg(bus, i, "torque_enable", 1)
        assert be.read().fresh.all()
    finally:
        be.close()


def test_busy_wait_polling():
    """busy_wait > 0: the port is polled before a reply is due; same results, timeouts
    still end (the poll gives way to select), an unplugged port is still seen.

    The bus models wire timing (a reply no earlier than its bytes' time on the wire, as on
    a real bus). Without it the emulator, a thread of this process, answers at once: a
    reply could be complete before the backend's thread, back from its write (which gives
    up the GIL), read the clock for the wire's start, and such a sample is negative and
    dropped by design (dxl_bus). On a loaded machine most of the ~150 transactions went
    that way (7 samples learned in one run: issue 10, case 11); with wire timing nearly
    all of them give one."""
    bus = make_bus(wire_timing=True)
    be = make_backend(bus, busy_wait=500.0)
    be.open()
    try:
        be.torque(True)
        for _ in range(20):
            assert be.read().fresh.all()
        assert len(be.bus._latency_seen) == 8  # the learned reply latency
        bus.set_silent(6)
        r = be.read()
        assert r.fresh.sum() == 6 and servo_diag(be, 6).values["timeouts"] == 1
        bus.set_silent(6, False)
        bus.unplug()
        with pytest.raises(BackendError, match="unplugged"):
            be.read()
    finally:
        be.close()
        bus.stop()


# --- the attachment board ---------------------------------------------------------------


def test_set_attachment_without_a_board(backend):
    ok, msg = backend.set_attachment(True)
    assert not ok and "attachment_port is empty" in msg


def test_set_attachment_through_the_board():
    from requbis_sim.attachment_board import AttachmentBoard

    b = make_bus()
    try:
        with AttachmentBoard() as board:
            be = make_backend(b, attachment_port=board.port)
            be.open()
            assert be.attached() is None  # nothing known before the first command
            ok, msg = be.set_attachment(True)
            assert ok and "rack deployed" in msg, msg
            assert abs(board.horn_deg - 90.0) < 5.0
            assert be.attached() is True
            ok, msg = be.set_attachment(False)
            assert ok and "retracted" in msg
            assert bus_diag(be).values["attachment"] == "retracted"
            assert be.attached() is False
            board.unplug()
            ok, msg = be.set_attachment(True)
            assert not ok and board.port in msg
            assert be.attached() is None  # the board did not answer: unknown
            be.close()
    finally:
        b.stop()


# --- the bus layer ----------------------------------------------------------------------


def test_bus_skips_echo_noise_and_stale_packets():
    """The parser on a pipe: our instruction echoed (half-duplex adapters), noise, a late
    reply of another ID, a damaged packet, then the answer."""
    import os

    bus = DxlBus("pipe", latency_timer_ms=2)
    r, w = os.pipe()
    try:
        bus._fd = r
        request = packet(3, ct.INST_READ, bytes((36, 2)))
        bus._echo = request
        damaged = bytearray(status_packet(3, 0, b"\x10\x10"))
        damaged[-1] ^= 0xFF
        answer = status_packet(3, 0x20, b"\x00\x02")
        os.write(w, request + b"\x00\x13\xff" + status_packet(5, 0, b"\x01\x01")
                 + bytes(damaged) + answer)
        got = bus.receive([(3, 2)], time.monotonic() + 1.0)[3]
        assert got.params == b"\x00\x02" and got.error == 0x20
        assert bus.stats["echoes"] == 1 and bus.stats["stale_packets"] == 1
        # nothing more: a timeout after the deadline, not a hang
        t0 = time.monotonic()
        result = bus.receive([(3, 2)], time.monotonic() + 0.05)[3]
        assert type(result).__name__ == "DxlTimeout" and time.monotonic() - t0 < 1.0
    finally:
        bus._fd = None
        os.close(r)
        os.close(w)


def test_bus_wire_limits():
    """The bench's limits from the protocol's packet sizes (bench_bus module doc)."""
    from requbis_ros import bench_bus as bb

    # SYNC_WRITE 8 + 7 * 5 = 43 rides with the first READ (8 + 6 + 10); bulk 13 + 2 * 16
    assert bb.transactions() == [43 + 24, 24, 24, 24, 24, 45]
    assert bb.wire_limit() == pytest.approx(1000.0 / 6)  # six 1 ms timer periods
    assert bb.wire_limit(model="fixed") == pytest.approx(1.0 / (208e-5 + 6e-3))
    assert bb.wire_limit(latency=0.0) == pytest.approx(1.0 / 208e-5)  # bare UART
    # at 57600 bps the first READ (67 bytes, 11.6 ms) spans 12 periods of 1 ms
    assert bb.cycle_time([67], baud=57600) == pytest.approx(0.012)
    assert bb.naive_wire_limit() == pytest.approx(1000.0 / 14)


def test_reply_read_after_the_deadline_is_no_timeout():
    """A reply already in the port when a descheduled host looks after its deadline is
    taken (one look, not a wait); nothing there is a timeout at once."""
    from requbis_ros.backends.dxl_bus import DxlTimeout
    from requbis_sim.pty_port import close_fds, open_raw_pty

    master, slave, path = open_raw_pty()
    bus = DxlBus(path, latency_timer_ms=1)
    try:
        bus.open()
        bus.send(packet(3, ct.INST_READ, bytes((36, 2))), 8, 1)
        import os

        os.write(master, status_packet(3, 0, b"\x00\x02"))
        time.sleep(0.01)  # the reply is in the port; the host comes back late
        got = bus.receive([(3, 2)], time.monotonic() - 1.0)[3]
        assert not isinstance(got, Exception) and got.params == b"\x00\x02"
        bus.send(packet(3, ct.INST_READ, bytes((36, 2))), 8, 1)
        t0 = time.monotonic()
        got = bus.receive([(3, 2)], time.monotonic() - 1.0)[3]
        assert isinstance(got, DxlTimeout) and time.monotonic() - t0 < 0.05
    finally:
        bus.close()
        close_fds(master, slave)
