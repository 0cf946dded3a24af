"""Tests of the virtual Dynamixel bus (requbis_sim.virtual_bus), no ROS needed.

The client is dynamixel-sdk 4.1.0 itself (PortHandler on the pty slave, Protocol 1.0
PacketHandler), so these tests also pin down the SDK behaviour the real driver relies on:

* ``LATENCY_TIMER`` is a module global of ``dynamixel_sdk.port_handler`` read by
  ``PortHandler.setPacketTimeout``. The tests set it to 400 (802 ms timeouts instead of
  34 ms): a timed-out transaction leaves its late reply to be taken as the answer to the next
  one (a real SDK hazard), so on a loaded 2-core machine a margin matters more than speed
  (at 25, 52 ms, eight tests in a row timed out in a fresh-clone run while a colcon build
  and a quadruped's model checks shared the cores; at 100, 202 ms, a write's reply came
  later than that beside two busy processes and the next read took it, with no data, and
  the SDK raised IndexError); only the ~12 deliberate timeouts pay.
* ``GroupBulkRead`` raises TypeError with Protocol 1.0 (it passes one argument too many to
  ``bulkReadTx``): the tests use a direct ``bulkReadTx`` + ``readRx`` helper and a
  two-line subclass, ``GroupBulkReadP1``, that the driver can copy.
* The SDK busy-polls the port holding the GIL: the in-process emulator thread needs a
  short ``sys.setswitchinterval`` to answer promptly.

No fixed sleeps: waits poll with deadlines; motion rates use the emulator's ManualClock
or compare against the measured time.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import termios
import time
from pathlib import Path

import dynamixel_sdk as dxl
import dynamixel_sdk.port_handler as sdk_port_handler
import pytest
import serial
from dynamixel_sdk import (
    COMM_RX_CORRUPT,
    COMM_RX_TIMEOUT,
    COMM_SUCCESS,
    GroupBulkRead,
    GroupSyncWrite,
    PacketHandler,
    PortHandler,
)

from requbis_ros.backends import dxl_protocol as ct
from requbis_ros.backends.dxl_protocol import build_packet as instruction_packet
from requbis_ros.backends.dxl_protocol import status_packet
from requbis_sim.virtual_bus import (
    ControlClient,
    ManualClock,
    PacketParser,
    VirtualBus,
    default_servos,
)

REPO = Path(__file__).resolve().parents[1]
PORT_ERRORS = (OSError, termios.error, serial.SerialException)


# --- fixtures and helpers ----------------------------------------------------------------


@pytest.fixture(autouse=True)
def fast_sdk(monkeypatch):
    monkeypatch.setattr(sdk_port_handler, "LATENCY_TIMER", 400)
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-4)
    yield
    sys.setswitchinterval(old)


def make_bus(servos=None, **kw) -> VirtualBus:
    kw.setdefault("return_delay", 0)
    return VirtualBus(default_servos("snake_a") if servos is None else servos, **kw).start()


@pytest.fixture
def bus():
    b = make_bus()
    yield b
    b.stop()


def open_client(port_name):
    port = PortHandler(port_name)
    assert port.openPort()
    assert port.setBaudRate(1_000_000)
    return port, PacketHandler(1.0)


@pytest.fixture
def client(bus):
    port, pk = open_client(bus.port)
    yield port, pk
    try:
        port.closePort()
    except PORT_ERRORS:
        pass


def poll(fn, pred, timeout=3.0):
    deadline = time.monotonic() + timeout
    while True:
        value = fn()
        if pred(value):
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"condition not reached in {timeout} s, last value {value!r}")
        time.sleep(0.001)


def read2(pk, port, dxl_id, addr):
    value, result, error = pk.read2ByteTxRx(port, dxl_id, addr)
    assert result == COMM_SUCCESS, pk.getTxRxResult(result)
    return value, error


def bulk_read(pk, port, requests):
    """Protocol 1.0 bulk read without GroupBulkRead: {id: (data, result, error)}.

    ``requests``: [(id, address, length)]. The servos answer in list order; reading stops
    at the first one that does not answer (the ones after it cannot answer either).
    """
    param = []
    for dxl_id, address, length in requests:
        param += [length, dxl_id, address]
    assert pk.bulkReadTx(port, param, len(param)) == COMM_SUCCESS
    out = {}
    for dxl_id, _, length in requests:
        out[dxl_id] = pk.readRx(port, dxl_id, length)
        if out[dxl_id][1] != COMM_SUCCESS:
            break
    return out


class GroupBulkReadP1(GroupBulkRead):
    """GroupBulkRead fixed for Protocol 1.0 (4.1.0 passes an extra argument to bulkReadTx)."""

    def txPacket(self):
        if not self.data_dict:
            return dxl.COMM_NOT_AVAILABLE
        if self.is_param_changed or not self.param:
            self.makeParam()
        return self.ph.bulkReadTx(self.port, self.param, len(self.data_dict) * 3)


def raw_exchange(port, pk, packet: bytes, expect_len: int = 6):
    """Send raw bytes, read one status packet with the SDK's rxPacket."""
    port.clearPort()
    port.writePort(packet)
    port.setPacketTimeout(expect_len)
    return pk.rxPacket(port)


# --- control table and parser (no pty) ---------------------------------------------------


def test_control_tables():
    assert ct.AX12A.model_number == 12 and ct.MX28.model_number == 29
    assert ct.model_by_name("ax12a") is ct.AX12A and ct.model_by_name(29) is ct.MX28
    for m in (ct.AX12A, ct.MX28):
        assert m.item("goal_position").address == 30 and m.item("moving_speed").address == 32
        assert m.item("torque_limit").area == "RAM" and m.item("max_torque").area == "EEPROM"
        assert m.item("present_position").access == "R"
        assert m.item_at(31).name == "goal_position"
        assert m.item("return_delay_time").default == 250
        assert m.item("shutdown").default == 0x24
    assert ct.AX12A.item("baud_rate").default == 1 and ct.MX28.item("baud_rate").default == 34
    assert ct.AX12A.item("goal_position").hi == 1023 and ct.MX28.item("goal_position").hi == 4095
    assert ct.AX12A.item_at(26).name == "cw_compliance_margin"
    assert ct.MX28.item_at(28).name == "p_gain"
    assert ct.AX12A.item_at(10) is None  # reserved
    assert ct.baud_rate_bps(1) == 1_000_000 and ct.baud_register_for(57600) == 34
    assert not ct.baud_matches(34, 1_000_000) and ct.baud_matches(34, 57600)
    assert ct.MX28.item("multi_turn_offset").in_range((-100) & 0xFFFF)
    assert [m.name for _, m in ct.snake_models(range(8, 15))] == (
        ["MX-28"] + ["AX-12A"] * 5 + ["MX-28"])
    assert ct.describe_error(0x24) == "overheating|overload"


def test_framing_is_the_emanuals():
    # the Protocol 1.0 e-manual's examples: PING ID 1, READ of ID 1's temperature (1 byte at
    # 0x2B) and its answer (32 C); the driver and the emulator both frame with these
    assert instruction_packet(1, ct.INST_PING) == bytes.fromhex("ffff010201fb")
    assert instruction_packet(1, ct.INST_READ, [0x2B, 1]) == bytes.fromhex("ffff0104022b01cc")
    assert status_packet(1, 0, b"\x20") == bytes.fromhex("ffff01030020db")
    assert status_packet(1, 0x80 | ct.ERR_RANGE) == bytes.fromhex("ffff010208f4")


def test_parser_is_strict():
    p = PacketParser()
    good = instruction_packet(1, ct.INST_PING)
    # noise, a lone 0xFF, three 0xFFs, a LEN < 2, then a good packet split in two
    pkts = p.feed(b"\x00\x12\xff" + b"\xff\xff\xff" + b"\x01\x01" + good[:3])
    assert pkts == [] and p.pending
    pkts = p.feed(good[3:])
    assert [(x.dxl_id, x.instruction, x.checksum_ok) for x in pkts] == [(1, 1, True)]
    bad = bytearray(instruction_packet(2, ct.INST_READ, [36, 2]))
    bad[-1] ^= 0x01
    (pkt,) = p.feed(bytes(bad))
    assert not pkt.checksum_ok and pkt.dxl_id == 2


def test_feed_without_pty():
    b = VirtualBus([(1, "MX-28"), (2, "AX-12A")], return_delay=0)
    assert b.feed(instruction_packet(1, ct.INST_PING)) == status_packet(1, 0)
    assert b.feed(instruction_packet(2, ct.INST_READ, [0, 2])) == status_packet(2, 0, [12, 0])
    assert b.feed(instruction_packet(3, ct.INST_PING)) == b""
    # bad checksum: the addressed servo answers with the checksum error bit
    bad = bytearray(instruction_packet(1, ct.INST_READ, [36, 2]))
    bad[-1] ^= 0x55
    assert b.feed(bytes(bad)) == status_packet(1, ct.ERR_CHECKSUM)
    quiet = VirtualBus([(1, "MX-28")], checksum_error_reply=False)
    assert quiet.feed(bytes(bad)) == b""
    # two servos with one ID answer at once: garbage on the wire
    twins = VirtualBus([(3, "AX-12A"), (3, "MX-28")])
    reply = twins.feed(instruction_packet(3, ct.INST_READ, [0, 2]))
    assert reply not in (status_packet(3, 0, [12, 0]), status_packet(3, 0, [29, 0]))
    assert reply[-1] != (~sum(reply[2:-1])) & 0xFF


def test_example_config():
    from requbis_sim import virtual_bus as vb

    cfg = vb._load_config(str(REPO / "config" / "virtual_bus.yaml"))
    assert vb._servos_from_config(cfg, "both") == default_servos("both")
    assert vb._servos_from_config(cfg, "snake_b") == default_servos("snake_b")
    assert vb._link_from_config(cfg, "snake_a") == "/tmp/ttyREQUBIS_A"
    assert vb._link_from_config(cfg, "both") is None
    assert vb._parse_servos("1:mx,2:ax") == [(1, ct.MX28), (2, ct.AX12A)]


def test_initial_values_and_power_cycle():
    b = VirtualBus([(1, "MX-28")], init={"torque_enable": 1, "max_torque": 800,
                                          "return_delay_time": 0})
    s = b.servo(1)
    assert s.get("torque_enable") == 1 and s.get("torque_limit") == 800
    assert s.get("return_delay_time") == 0 and s.get("baud_rate") == 1
    b.inject_overload(1)
    assert s.get("torque_limit") == 0 and s.shut_down
    b.power_cycle(1)  # RAM back to power-up values, the injected cause removed
    assert s.get("torque_enable") == 0 and s.get("torque_limit") == 800 and not s.shut_down
    assert s.get("return_delay_time") == 0  # EEPROM kept


def test_wheel_mode_manual_clock():
    clock = ManualClock()
    b = VirtualBus([(2, "AX-12A")], clock=clock)
    s = b.servo(2)
    assert s.write(ct.ADDR_CW_ANGLE_LIMIT, bytes([0, 0, 0, 0])) == 0 and s.wheel_mode
    assert s.write(ct.ADDR_MOVING_SPEED, (1024 + 300).to_bytes(2, "little")) == 0  # CW
    s.write(ct.ADDR_TORQUE_ENABLE, b"\x01")
    clock.advance(1.0)
    steps = 300 * 0.111 * 6 * 1024 / 300
    assert s.value("present_position") == round((512 - steps) % 1024)
    assert s.value("present_speed") == 1024 + 300 and s.value("moving") == 1


# --- SDK client against the pty ----------------------------------------------------------


def test_ping_models(client):
    port, pk = client
    models = {i: pk.ping(port, i) for i in range(1, 8)}
    assert {i: m[0] for i, m in models.items()} == {1: 29, 2: 12, 3: 12, 4: 12, 5: 12, 6: 12,
                                                   7: 29}
    assert all(m[1] == COMM_SUCCESS and m[2] == 0 for m in models.values())
    assert pk.ping(port, 8)[1] == COMM_RX_TIMEOUT  # snake_b is not on this bus


def test_both_snakes_by_default():
    b = VirtualBus(return_delay=0).start()
    try:
        port, pk = open_client(b.port)
        assert [pk.ping(port, i)[0] for i in (1, 7, 8, 9, 14)] == [29, 29, 29, 12, 29]
        port.closePort()
    finally:
        b.stop()


def test_read_write_goal(client):
    port, pk = client
    assert pk.write2ByteTxRx(port, 2, ct.ADDR_GOAL_POSITION, 600) == (COMM_SUCCESS, 0)
    assert read2(pk, port, 2, ct.ADDR_GOAL_POSITION) == (600, 0)
    assert pk.write2ByteTxRx(port, 1, ct.ADDR_GOAL_POSITION, 3000) == (COMM_SUCCESS, 0)
    assert read2(pk, port, 1, ct.ADDR_GOAL_POSITION) == (3000, 0)
    # the MX's 12-bit goal is out of the AX's range
    assert pk.write2ByteTxRx(port, 2, ct.ADDR_GOAL_POSITION, 3000) == (COMM_SUCCESS, ct.ERR_RANGE)
    assert read2(pk, port, 2, ct.ADDR_GOAL_POSITION) == (600, 0)
    # no torque: it does not move
    assert read2(pk, port, 2, ct.ADDR_PRESENT_POSITION) == (512, 0)
    assert pk.read1ByteTxRx(port, 2, ct.ADDR_MOVING) == (0, COMM_SUCCESS, 0)


def test_motion_follows_moving_speed_manual_clock():
    clock = ManualClock(100.0)
    b = make_bus(clock=clock)
    try:
        port, pk = open_client(b.port)
        # AX ID 2: speed 100 = 11.1 rpm = 227.3 steps/s (1024 steps / 300 deg)
        pk.write2ByteTxRx(port, 2, ct.ADDR_MOVING_SPEED, 100)
        pk.write2ByteTxRx(port, 2, ct.ADDR_GOAL_POSITION, 812)
        clock.advance(1.0)
        assert read2(pk, port, 2, ct.ADDR_PRESENT_POSITION)[0] == 512  # torque off
        pk.write1ByteTxRx(port, 2, ct.ADDR_TORQUE_ENABLE, 1)
        clock.advance(0.5)
        expected = 512 + 0.5 * 100 * 0.111 * 6 * 1024 / 300
        assert abs(read2(pk, port, 2, ct.ADDR_PRESENT_POSITION)[0] - expected) <= 1
        assert read2(pk, port, 2, ct.ADDR_PRESENT_SPEED)[0] == 100  # CCW: no direction bit
        assert pk.read1ByteTxRx(port, 2, ct.ADDR_MOVING)[0] == 1
        clock.advance(5.0)
        assert read2(pk, port, 2, ct.ADDR_PRESENT_POSITION)[0] == 812
        assert read2(pk, port, 2, ct.ADDR_PRESENT_SPEED)[0] == 0
        assert pk.read1ByteTxRx(port, 2, ct.ADDR_MOVING)[0] == 0
        # MX ID 1, speed 0 = no-load speed 55 rpm = 3755 steps/s, moving CW (down)
        pk.write1ByteTxRx(port, 1, ct.ADDR_TORQUE_ENABLE, 1)
        pk.write2ByteTxRx(port, 1, ct.ADDR_GOAL_POSITION, 1048)
        clock.advance(0.1)
        expected = 2048 - 0.1 * 55 * 6 * 4096 / 360
        assert abs(read2(pk, port, 1, ct.ADDR_PRESENT_POSITION)[0] - expected) <= 1
        assert read2(pk, port, 1, ct.ADDR_PRESENT_SPEED)[0] == round(55 / 0.114) | 0x400
        # torque off stops it where it is
        pk.write1ByteTxRx(port, 1, ct.ADDR_TORQUE_ENABLE, 0)
        here = read2(pk, port, 1, ct.ADDR_PRESENT_POSITION)[0]
        clock.advance(1.0)
        assert read2(pk, port, 1, ct.ADDR_PRESENT_POSITION)[0] == here
        port.closePort()
    finally:
        b.stop()


def test_motion_rate_real_clock(client):
    port, pk = client
    # AX ID 3 at speed 200: 22.2 rpm = 454.7 steps/s
    pk.write2ByteTxRx(port, 3, ct.ADDR_MOVING_SPEED, 200)
    pk.write1ByteTxRx(port, 3, ct.ADDR_TORQUE_ENABLE, 1)
    pk.write2ByteTxRx(port, 3, ct.ADDR_GOAL_POSITION, 1000)

    def sample():  # (time of the read, position, uncertainty of that time)
        t0 = time.monotonic()
        p = read2(pk, port, 3, ct.ADDR_PRESENT_POSITION)[0]
        t1 = time.monotonic()
        return (t0 + t1) / 2, p, t1 - t0

    t0, p0, _ = poll(sample, lambda s: s[2] < 0.005)
    t1, p1, _ = poll(sample, lambda s: s[0] - t0 > 0.3 and s[2] < 0.005)
    rate = (p1 - p0) / (t1 - t0)
    assert rate == pytest.approx(200 * 0.111 * 6 * 1024 / 300, rel=0.1)
    poll(lambda: pk.read1ByteTxRx(port, 3, ct.ADDR_MOVING)[0], lambda m: m == 0)
    assert read2(pk, port, 3, ct.ADDR_PRESENT_POSITION)[0] == 1000


def test_sync_write_goal_and_speed(bus, client):
    port, pk = client
    gsw = GroupSyncWrite(port, pk, ct.ADDR_GOAL_POSITION, 4)
    goals = {i: (2048 + 10 * i if i in (1, 7) else 512 + 10 * i) for i in range(1, 8)}
    for i, goal in goals.items():
        speed = 100 + i
        assert gsw.addParam(i, [goal & 0xFF, goal >> 8, speed & 0xFF, speed >> 8])
    assert gsw.txPacket() == COMM_SUCCESS  # broadcast: no status packet
    for i, goal in goals.items():
        assert read2(pk, port, i, ct.ADDR_GOAL_POSITION) == (goal, 0)
        assert read2(pk, port, i, ct.ADDR_MOVING_SPEED) == (100 + i, 0)
    assert bus.register(4, "goal_position") == goals[4]


def test_bulk_read_mx(client):
    port, pk = client
    pk.write2ByteTxRx(port, 7, ct.ADDR_GOAL_POSITION, 2100)
    res = bulk_read(pk, port, [(1, ct.ADDR_PRESENT_POSITION, 6), (7, ct.ADDR_GOAL_POSITION, 2)])
    assert res[1][1] == COMM_SUCCESS and res[7][1] == COMM_SUCCESS
    assert res[1][0][:2] == [0x00, 0x08]  # 2048
    assert res[7][0] == [2100 & 0xFF, 2100 >> 8]
    # the SDK's own GroupBulkRead breaks on Protocol 1.0; the subclass works
    broken = GroupBulkRead(port, pk)
    broken.addParam(1, ct.ADDR_PRESENT_POSITION, 2)
    with pytest.raises(TypeError):
        broken.txRxPacket()
    port.is_using = False
    gbr = GroupBulkReadP1(port, pk)
    assert gbr.addParam(1, ct.ADDR_PRESENT_POSITION, 6)
    assert gbr.addParam(7, ct.ADDR_PRESENT_POSITION, 6)
    assert gbr.txRxPacket() == COMM_SUCCESS
    assert gbr.getData(1, ct.ADDR_PRESENT_POSITION, 2) == 2048
    assert gbr.getData(7, ct.ADDR_PRESENT_SPEED, 2) == 0


def test_ax_does_not_answer_bulk_read(client):
    port, pk = client
    res = bulk_read(pk, port, [(2, ct.ADDR_PRESENT_POSITION, 2)])
    assert res[2][1] == COMM_RX_TIMEOUT
    # an AX in the list breaks the chain: the MX after it waits for ID 2's status forever
    res = bulk_read(pk, port, [(1, 36, 2), (2, 36, 2), (7, 36, 2)])
    assert res[1][1] == COMM_SUCCESS and res[2][1] == COMM_RX_TIMEOUT
    res = bulk_read(pk, port, [(7, 36, 2)])  # the bus is fine afterwards
    assert res[7][1] == COMM_SUCCESS


def test_status_return_level_and_return_delay(bus, client):
    port, pk = client
    # level 1: READ answered, WRITE executed without a status packet
    assert pk.write1ByteTxOnly(port, 3, ct.ADDR_STATUS_RETURN_LEVEL, 1) == COMM_SUCCESS
    assert pk.write2ByteTxRx(port, 3, ct.ADDR_GOAL_POSITION, 700)[0] == COMM_RX_TIMEOUT
    assert read2(pk, port, 3, ct.ADDR_GOAL_POSITION) == (700, 0)
    # level 0: only PING
    assert pk.write1ByteTxOnly(port, 3, ct.ADDR_STATUS_RETURN_LEVEL, 0) == COMM_SUCCESS
    assert pk.read2ByteTxRx(port, 3, ct.ADDR_GOAL_POSITION)[1] == COMM_RX_TIMEOUT
    _, result, _ = pk.txRxPacket(port, [0, 0, 3, 2, ct.INST_PING, 0])
    assert result == COMM_SUCCESS
    # return delay 250 (500 us) against 0: never faster than the delay, and the fastest
    # round trip of 15 is faster without it (by 0.25 ms, not the 0.5, once, beside two
    # fresh-clone test runs: the prompt one's fastest is not the wire's). The reads
    # alternate, and this process (the emulator's threads and the client) runs at
    # SCHED_FIFO where the user may, as the bus bench runs them: beside two busy
    # processes and the suite's real-time nodes the fastest of each took 3.9 ms once
    from requbis_ros.bench import instrument_priority

    pk.write1ByteTxRx(port, 4, ct.ADDR_RETURN_DELAY_TIME, 250)
    times = {4: [], 5: []}
    with instrument_priority(55):
        for _ in range(15):
            for dxl_id, got in times.items():
                t0 = time.perf_counter()
                data, result, _ = pk.readTxRx(port, dxl_id, ct.ADDR_PRESENT_POSITION, 2)
                if result == COMM_SUCCESS and len(data) == 2:  # not a late reply taken for
                    got.append(time.perf_counter() - t0)  # this one (the SDK's hazard)
    for dxl_id, got in times.items():
        assert len(got) >= 10, f"{15 - len(got)} of 15 reads of ID {dxl_id} failed"
    delayed, prompt = min(times[4]), min(times[5])
    assert delayed >= 0.0005 and prompt < delayed, (delayed, prompt)


def test_instruction_errors(client):
    port, pk = client
    # angle limit: joint range 205..819 (+-90 deg), then a goal outside it
    assert pk.write2ByteTxRx(port, 2, ct.ADDR_CW_ANGLE_LIMIT, 205) == (COMM_SUCCESS, 0)
    assert pk.write2ByteTxRx(port, 2, ct.ADDR_CCW_ANGLE_LIMIT, 819) == (COMM_SUCCESS, 0)
    assert pk.write2ByteTxRx(port, 2, ct.ADDR_GOAL_POSITION, 900) == (COMM_SUCCESS,
                                                                      ct.ERR_ANGLE_LIMIT)
    assert read2(pk, port, 2, ct.ADDR_GOAL_POSITION) == (512, 0)  # not applied
    assert pk.write2ByteTxRx(port, 2, ct.ADDR_GOAL_POSITION, 800) == (COMM_SUCCESS, 0)
    # range: speed above 1023 in joint mode, read-only and reserved addresses
    assert pk.write2ByteTxRx(port, 2, ct.ADDR_MOVING_SPEED, 1500)[1] == ct.ERR_RANGE
    assert pk.write2ByteTxRx(port, 2, ct.ADDR_PRESENT_POSITION, 100)[1] == ct.ERR_RANGE
    assert pk.write1ByteTxRx(port, 2, 10, 1)[1] == ct.ERR_RANGE
    assert pk.write1ByteTxRx(port, 2, ct.ADDR_STATUS_RETURN_LEVEL, 3)[1] == ct.ERR_RANGE
    # lock: EEPROM refused, RAM fine
    assert pk.write1ByteTxRx(port, 5, ct.ADDR_LOCK, 1) == (COMM_SUCCESS, 0)
    assert pk.write1ByteTxRx(port, 5, ct.ADDR_RETURN_DELAY_TIME, 10)[1] == ct.ERR_RANGE
    assert pk.write1ByteTxRx(port, 5, ct.ADDR_LED, 1) == (COMM_SUCCESS, 0)
    # unknown instruction
    rx, result, error = pk.txRxPacket(port, [0, 0, 2, 2, 0x07, 0])
    assert result == COMM_SUCCESS and error == ct.ERR_INSTRUCTION
    # ACTION without REG_WRITE
    assert pk.txRxPacket(port, [0, 0, 2, 2, ct.INST_ACTION, 0])[2] == ct.ERR_INSTRUCTION
    # bad checksum
    bad = bytearray(instruction_packet(1, ct.INST_READ, [36, 2]))
    bad[-1] ^= 0x0F
    rx, result = raw_exchange(port, pk, bytes(bad))
    assert result == COMM_SUCCESS and rx[2] == 1 and rx[4] == ct.ERR_CHECKSUM


def test_reg_write_and_action(client):
    port, pk = client
    for i in (2, 3):
        assert pk.regWriteTxRx(port, i, ct.ADDR_GOAL_POSITION, 2, [0x58, 0x02]) == (
            COMM_SUCCESS, 0)
        assert pk.read1ByteTxRx(port, i, ct.ADDR_REGISTERED)[0] == 1
    assert read2(pk, port, 2, ct.ADDR_GOAL_POSITION)[0] == 512
    assert pk.action(port, ct.BROADCAST_ID) == COMM_SUCCESS
    assert [read2(pk, port, i, ct.ADDR_GOAL_POSITION)[0] for i in (2, 3)] == [600, 600]
    assert pk.read1ByteTxRx(port, 2, ct.ADDR_REGISTERED)[0] == 0


def test_factory_reset_and_baud():
    b = make_bus([(5, "AX-12A"), (6, "MX-28")])
    try:
        port, pk = open_client(b.port)
        assert pk.factoryReset(port, 5) == (COMM_SUCCESS, 0)  # answers with its old ID
        assert pk.ping(port, 5)[1] == COMM_RX_TIMEOUT
        assert pk.ping(port, 1)[0] == 12
        assert pk.read1ByteTxRx(port, 1, ct.ADDR_RETURN_DELAY_TIME)[0] == 250
        # the MX's factory baud is 57600: after a reset it no longer hears a 1 Mbps bus
        assert pk.factoryReset(port, 6) == (COMM_SUCCESS, 0)
        assert pk.ping(port, 1)[0] == 12  # only the AX answers ID 1
        b.set_timing(baudrate=57600)  # now only the MX hears the bus
        assert pk.ping(port, 1)[0] == 29
        port.closePort()
    finally:
        b.stop()


def test_silent_servo(bus, client):
    port, pk = client
    bus.set_silent(3)
    assert pk.ping(port, 3)[1] == COMM_RX_TIMEOUT
    assert pk.write2ByteTxRx(port, 3, ct.ADDR_GOAL_POSITION, 700)[0] == COMM_RX_TIMEOUT
    assert pk.ping(port, 4)[0] == 12
    bus.set_silent(3, False)
    assert pk.ping(port, 3)[0] == 12
    assert read2(pk, port, 3, ct.ADDR_GOAL_POSITION)[0] == 512  # it did not hear the write
    bus.set_silent(3, execute=True)  # mute: executes, never answers
    assert pk.write2ByteTxRx(port, 3, ct.ADDR_GOAL_POSITION, 700)[0] == COMM_RX_TIMEOUT
    assert bus.register(3, "goal_position") == 700


def test_corrupt_replies(bus, client, monkeypatch):
    # A corrupt reply is reported as corrupt only if its bytes arrive before the SDK's packet
    # timeout (2 x its latency timer + 2 ms, 34 ms by default); this in-process emulator's
    # thread can be later than that on a busy machine, and the SDK then says timeout (seen
    # with the timer at 16 ms and, 4 times in 40 reads in one CI run, at 100 ms). A 1 s
    # timer (2 s timeout) leaves a timeout only where no reply was sent ("drop").
    import dynamixel_sdk.port_handler as ph
    monkeypatch.setattr(ph, "LATENCY_TIMER", 1000)
    port, pk = client
    bus.corrupt_next(1, dxl_id=2)
    assert pk.read2ByteTxRx(port, 1, 36)[1] == COMM_SUCCESS  # another ID: untouched
    assert pk.read2ByteTxRx(port, 2, 36)[1] == COMM_RX_CORRUPT
    assert pk.read2ByteTxRx(port, 2, 36)[1] == COMM_SUCCESS
    bus.corrupt_next(1, mode="truncate")
    assert pk.read2ByteTxRx(port, 2, 36)[1] == COMM_RX_CORRUPT
    bus.corrupt_next(1, mode="noise")  # garbage before the packet: the SDK resyncs
    assert pk.read2ByteTxRx(port, 2, 36) == (512, COMM_SUCCESS, 0)
    bus.corrupt_next(1, mode="drop")
    assert pk.read2ByteTxRx(port, 2, 36)[1] == COMM_RX_TIMEOUT
    corrupted = bus.stats["corrupted"]
    bus.set_corruption_rate(0.5, mode="checksum", seed=1)
    results = [pk.read2ByteTxRx(port, 1 + k % 7, 36)[1] for k in range(40)]
    bad = results.count(COMM_RX_CORRUPT)
    why = f"results {results}, bus stats {bus.stats}, timing {bus.timing_stats()}"
    assert bad == bus.stats["corrupted"] - corrupted, why  # each corrupted reply seen so
    assert 8 <= bad <= 32 and bad + results.count(COMM_SUCCESS) == 40, why
    bus.set_corruption_rate(0.0)
    assert all(pk.read2ByteTxRx(port, i, 36)[1] == COMM_SUCCESS for i in range(1, 8))


def test_overload_shutdown_and_rearm(bus, client):
    port, pk = client
    pk.write1ByteTxRx(port, 1, ct.ADDR_TORQUE_ENABLE, 1)
    bus.inject_overload(1)
    value, error = read2(pk, port, 1, ct.ADDR_TORQUE_LIMIT)
    assert value == 0 and error & ct.ERR_OVERLOAD
    assert read2(pk, port, 1, ct.ADDR_PRESENT_LOAD)[0] == 1023
    assert pk.read1ByteTxRx(port, 1, ct.ADDR_TORQUE_ENABLE)[0] == 1  # kept; output is 0 %
    # no motion while shut down
    pk.write2ByteTxRx(port, 1, ct.ADDR_GOAL_POSITION, 3000)
    assert read2(pk, port, 1, ct.ADDR_PRESENT_SPEED)[0] == 0
    # re-arming while the cause lasts trips again at once
    pk.write2ByteTxRx(port, 1, ct.ADDR_TORQUE_LIMIT, 1023)
    assert read2(pk, port, 1, ct.ADDR_TORQUE_LIMIT)[0] == 0
    # cause removed: the error stays latched until torque limit is written
    bus.inject_overload(1, False)
    assert read2(pk, port, 1, ct.ADDR_TORQUE_LIMIT) == (0, ct.ERR_OVERLOAD)
    assert pk.write2ByteTxRx(port, 1, ct.ADDR_TORQUE_LIMIT, 1023) == (COMM_SUCCESS, 0)
    assert read2(pk, port, 1, ct.ADDR_TORQUE_LIMIT) == (1023, 0)
    poll(lambda: read2(pk, port, 1, ct.ADDR_PRESENT_POSITION)[0], lambda p: p > 2100)


def test_overheat_and_voltage(bus, client):
    port, pk = client
    bus.inject_overheat(6)
    value, error = read2(pk, port, 6, ct.ADDR_TORQUE_LIMIT)
    assert value == 0 and error == ct.ERR_OVERHEATING
    assert pk.read1ByteTxRx(port, 6, ct.ADDR_PRESENT_TEMPERATURE)[0] == 75  # limit 70 + 5
    bus.inject_overheat(6, False)
    assert pk.write2ByteTxRx(port, 6, ct.ADDR_TORQUE_LIMIT, 1023) == (COMM_SUCCESS, 0)
    # voltage: not in the default shutdown mask (0x24): reported, no shutdown
    bus.set_voltage(5.5)  # below min voltage limit 60 (6.0 V)
    assert pk.ping(port, 2)[2] == ct.ERR_VOLTAGE
    assert pk.read1ByteTxRx(port, 2, ct.ADDR_PRESENT_VOLTAGE) == (55, COMM_SUCCESS,
                                                                   ct.ERR_VOLTAGE)
    assert read2(pk, port, 2, ct.ADDR_TORQUE_LIMIT) == (1023, ct.ERR_VOLTAGE)
    bus.set_voltage(15.0)  # above the AX's 14.0 V, inside the MX's 16.0 V
    assert pk.ping(port, 2)[2] == ct.ERR_VOLTAGE and pk.ping(port, 1)[2] == 0
    # with the voltage bit in the shutdown mask it shuts down
    pk.write1ByteTxRx(port, 2, ct.ADDR_SHUTDOWN, 0x25)
    assert read2(pk, port, 2, ct.ADDR_TORQUE_LIMIT)[0] == 0
    bus.set_voltage(12.0)
    assert pk.write2ByteTxRx(port, 2, ct.ADDR_TORQUE_LIMIT, 1023) == (COMM_SUCCESS, 0)


def test_unplug_and_replug(tmp_path):
    link = str(tmp_path / "ttyREQUBIS_A")
    b = make_bus(link=link)
    try:
        assert os.path.islink(link) and os.readlink(link) == b.slave_path
        port, pk = open_client(link)
        pk.write2ByteTxRx(port, 2, ct.ADDR_GOAL_POSITION, 640)
        b.unplug()
        assert not b.plugged and not os.path.exists(link)
        with pytest.raises(PORT_ERRORS):
            pk.ping(port, 2)
        assert port.is_using  # the SDK trap: the port stays "busy" after the error
        with pytest.raises(PORT_ERRORS):
            port.ser.read(1)
        try:
            port.closePort()
        except PORT_ERRORS:
            pass
        assert b.replug() == link
        assert os.path.islink(link) and os.readlink(link) == b.slave_path
        port, pk = open_client(link)
        assert pk.ping(port, 2)[0] == 12
        assert read2(pk, port, 2, ct.ADDR_GOAL_POSITION)[0] == 640  # servos kept their state
        port.closePort()
    finally:
        b.stop()
    assert not os.path.exists(link)


def test_control_commands(bus):
    assert bus.command({"cmd": "ping"}) == {"ok": True}
    assert bus.command({"cmd": "silence", "id": 2})["ok"] and bus.servo(2).silent
    assert bus.command({"cmd": "silence", "id": 2, "on": False})["ok"]
    assert bus.command({"cmd": "overload", "id": 1})["ok"]
    st = bus.command({"cmd": "status"})
    assert st["servos"][0]["error"] & ct.ERR_OVERLOAD and st["port"] == bus.port
    assert bus.command({"cmd": "read", "id": 1, "address": 0, "length": 2})["data"] == [29, 0]
    assert bus.command({"cmd": "nope"})["ok"] is False
    assert bus.command({"cmd": "silence", "id": 99})["ok"] is False
    assert bus.command({"cmd": "clear"})["ok"] and not bus.servo(1).overload


# --- the executable ----------------------------------------------------------------------


def start_executable(tmp_path, *extra, realtime=False):
    """The emulator in a process; ``realtime``: at the bench's SCHED_FIFO priority where the
    user may (an adapter is hardware, which no other process delays)."""
    from requbis_ros.bench_bus import _emulator_priority

    link, sock = str(tmp_path / "tty"), str(tmp_path / "ctl.sock")
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen(
        [sys.executable, "-m", "requbis_sim.virtual_bus", "--snake", "snake_a", "--link", link,
         "--control", sock, "--return-delay", "0", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=str(REPO),
        preexec_fn=_emulator_priority if realtime else None)
    lines = []
    deadline = time.monotonic() + 20
    while not any(line.startswith("virtual_bus: control") for line in lines):
        line = proc.stdout.readline()
        if not line or time.monotonic() > deadline:
            proc.kill()
            raise AssertionError(f"virtual_bus did not start: {lines} {proc.stderr.read()}")
        lines.append(line.strip())
    return proc, link, sock, lines


def stop_executable(proc):
    proc.send_signal(signal.SIGINT)
    try:
        return proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()


def test_control_socket_answers_a_command_that_fails(bus, tmp_path, monkeypatch):
    """A command that raises (e.g. an OSError of the pty on replug) is answered with the
    error, and the connection serves the next command: the client thread used to die
    without a reply ("control socket closed")."""
    sock = str(tmp_path / "ctl.sock")
    bus.serve_control(sock)

    def broken():
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(bus, "replug", broken)
    with ControlClient(sock) as c:
        reply = c.send("replug")
        assert reply == {"ok": False, "error": "OSError: [Errno 5] Input/output error"}
        assert c.send("ping") == {"ok": True}


def test_executable_control_socket(tmp_path):
    proc, link, sock, lines = start_executable(tmp_path)
    try:
        assert any(line.startswith("virtual_bus: port /dev/pts/") for line in lines)
        port, pk = open_client(link)
        assert [pk.ping(port, i)[0] for i in range(1, 8)] == [29, 12, 12, 12, 12, 12, 29]
        with ControlClient(sock) as c:
            assert c.send("silence", id=3) == {"ok": True}
            assert pk.ping(port, 3)[1] == COMM_RX_TIMEOUT
            assert c.send("silence", id=3, on=False)["ok"]
            assert pk.ping(port, 3)[0] == 12
            assert c.send("unplug")["ok"]
            with pytest.raises(PORT_ERRORS):
                pk.ping(port, 1)
            assert c.send("replug")["port"] == link
        out = subprocess.run(
            [sys.executable, "-m", "requbis_sim.virtual_bus", "--control", sock, "--send",
             json.dumps({"cmd": "status"})], capture_output=True, text=True, timeout=20,
            cwd=str(REPO), env=dict(os.environ, PYTHONPATH=str(REPO)))
        assert out.returncode == 0 and json.loads(out.stdout)["plugged"] is True
        port, pk = open_client(link)
        assert pk.ping(port, 7)[0] == 29
        port.closePort()
    finally:
        assert stop_executable(proc) == 0
    assert not os.path.exists(link) and not os.path.exists(sock)


def test_wire_timing(tmp_path, monkeypatch):
    """Round trip of a READ of 6 bytes: 8 + 12 bytes at 10 us + return delay 0 + latency.

    The emulator never answers early, so the fastest round trip is at least the theory;
    the upper bounds use the fastest of 40 (a loaded 2-core machine delays some replies
    by whole scheduler slices: the report in the PR has the medians on an idle machine).
    """
    # 2 s: a reply is never given up on (at 40, 82 ms, a loaded machine timed one out in a
    # full run at load 8); the bounds below are on the fastest round trip, not the slowest
    # the emulator and this client at SCHED_FIFO where the user may, as the bus bench runs
    # them: a fresh-clone run beside two busy processes (and the suite's real-time nodes)
    # once made the fastest of 40 round trips 3.8 ms for a model of 1.2 ms
    from requbis_ros.bench import instrument_priority

    monkeypatch.setattr(sdk_port_handler, "LATENCY_TIMER", 1000)
    proc, link, sock, _ = start_executable(tmp_path, "--wire-timing", "--usb-latency-ms", "1",
                                          "--usb-latency-model", "fixed", realtime=True)
    try:
        port, pk = open_client(link)

        def fastest_rtt(n=40):
            times = []
            for _ in range(n):
                t0 = time.perf_counter()
                _, result, _ = pk.readTxRx(port, 1, ct.ADDR_PRESENT_POSITION, 6)
                times.append(time.perf_counter() - t0)
                assert result == COMM_SUCCESS
            return min(times)

        theory = 20 * 10e-6
        with instrument_priority(55):
            with_latency = fastest_rtt()
            with ControlClient(sock) as c:
                c.send("timing", usb_latency_ms=0.0)
                without = fastest_rtt()
                c.send("timing", usb_latency_ms=16.0)
                # the fastest of 20: of 5 the fastest took 28 ms in a run beside two busy
                # processes (every 16 ms sleep woke a scheduler slice or more late)
                slow = fastest_rtt(20)
        assert theory <= without < theory + 0.0008
        assert theory + 0.001 <= with_latency < theory + 0.001 + 0.0008
        # above: under twice the latency (a sleep of 16 ms woke 16 ms late in every one of
        # 20 round trips beside two busy processes and a test run)
        assert theory + 0.016 <= slow < theory + 0.016 + 0.024
        port.closePort()
    finally:
        stop_executable(proc)


def test_latency_timer_model():
    """timer model: a reply reaches the host at the first tick of the FTDI latency timer's
    grid after its last byte (never earlier, at most one period later); fixed: one whole
    period after the last byte."""
    bus = VirtualBus(default_servos("snake_a"), wire_timing=True, usb_latency=0.001)
    assert bus.usb_latency_model == "timer"
    origin = bus._timer_origin
    for offset in (0.0, 1e-6, 0.0004, 0.000999, 0.0031):
        t = origin + 5.0 + offset
        due = bus.delivery_time(t)
        assert t <= due < t + 0.001 + 1e-9
        ticks = (due - origin) / 0.001
        assert abs(ticks - round(ticks)) < 1e-6
    bus.set_timing(usb_latency_model="fixed")
    assert bus.delivery_time(origin + 1.0004) == pytest.approx(origin + 1.0014)
    with pytest.raises(ValueError):
        bus.set_timing(usb_latency_model="instant")
    assert bus.command({"cmd": "timing", "usb_latency_model": "nope"})["ok"] is False


def test_latency_timer_model_against_the_executable(tmp_path, monkeypatch):
    """Against the executable, requests at random phases: with the timer model a reply
    comes at the timer's next tick, so some round trips are far shorter than the period
    (never shorter than the bytes); with the fixed model none is shorter than the period
    plus the bytes. Idle, 30 phases would leave a chance of 2^-30 that none falls in the
    first half."""
    import random

    monkeypatch.setattr(sdk_port_handler, "LATENCY_TIMER", 40)
    period = 0.008
    proc, link, sock, _ = start_executable(tmp_path, "--wire-timing", "--usb-latency-ms", "8")
    try:
        port, pk = open_client(link)
        rng = random.Random(5)

        def round_trips(n=30, until=None):
            out = []
            for _ in range(n):
                time.sleep(rng.uniform(0.0, period))  # a random phase against the timer
                t0 = time.perf_counter()
                _, result, _ = pk.readTxRx(port, 1, ct.ADDR_PRESENT_POSITION, 6)
                out.append(time.perf_counter() - t0)
                assert result == COMM_SUCCESS
                if until is not None and out[-1] < until:
                    break
            return out

        theory = 20 * 10e-6
        # up to 200 phases, to the first short one: beside two busy processes and a test
        # run, all of 30 took 14 ms or more (every wake-up of the emulator late)
        timer = round_trips(200, until=period / 2)
        with ControlClient(sock) as c:
            c.send("timing", usb_latency_model="fixed")
            fixed = round_trips(10)
        assert min(timer) >= theory and min(timer) < period / 2, sorted(timer)[:3]
        assert min(fixed) >= period + theory, min(fixed)
        port.closePort()
    finally:
        stop_executable(proc)
