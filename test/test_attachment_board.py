"""Attachment board emulator (requbis_sim/attachment_board.py) and host client
(requbis_ros/attachment_client.py), no ROS.

* The emulator's BoardCore against the firmware's C logic (protocol.c + board.c built for the
  host): seeded random sessions (valid and invalid requests, retransmissions, corrupt and
  truncated frames, garbage, timeouts, jams) must give byte-identical replies and pulses.
* Deterministic tick-level checks of motion timing (SG-90: 0.1 s per 60 deg), jams, duplicates
  and NACKs.
* Real-time: the client against the emulator on a pseudo-terminal, with fault injection.
  Polling with deadlines, no fixed sleeps.
"""

import ctypes
import dataclasses
import math
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import serial

from requbis_ros.attachment_client import (
    AttachmentBusy,
    AttachmentClient,
    AttachmentError,
    AttachmentJammed,
    AttachmentNack,
    AttachmentPortError,
    AttachmentTimeout,
)
from requbis_ros.core import attachment_protocol as ap
from requbis_ros.core.attachment_protocol import Cmd, Err, Event, Mode
from requbis_sim.attachment_board import AttachmentBoard, BoardConfig, BoardCore, BoardSim, Sg90

REPO = Path(__file__).resolve().parents[1]
FIRMWARE = REPO / 'firmware'
CONFIG_H = FIRMWARE / 'attachment' / 'config.h'
TICK_S = 0.02


# ---- the firmware's C logic, built for the host ---------------------------------------------


def _build_host_lib(out_dir: Path) -> Path:
    missing = [tool for tool in ('gcc', 'make') if shutil.which(tool) is None]
    if missing:
        pytest.skip(f'{" and ".join(missing)} not installed: cannot build the firmware C code '
                    f'for the host cross-check (apt-get install gcc make)')
    result = subprocess.run(['make', '-C', str(FIRMWARE), 'host', f'BUILD={out_dir}'],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    return out_dir / 'libattachment_host.so'


@pytest.fixture(scope='module')
def host_lib(tmp_path_factory):
    lib = ctypes.CDLL(str(_build_host_lib(tmp_path_factory.mktemp('fw_host'))))
    lib.host_init.argtypes = [ctypes.c_uint8]
    lib.host_rx.argtypes = [ctypes.c_char_p, ctypes.c_size_t, ctypes.c_uint32, ctypes.c_char_p,
                            ctypes.c_size_t]
    lib.host_rx.restype = ctypes.c_size_t
    lib.host_poll.argtypes = [ctypes.c_uint32, ctypes.c_char_p, ctypes.c_size_t]
    lib.host_poll.restype = ctypes.c_size_t
    lib.host_tick.argtypes = [ctypes.c_uint16]
    lib.host_pulse_us.restype = ctypes.c_uint16
    lib.host_output_on.restype = ctypes.c_int
    lib.host_rx_error.argtypes = [ctypes.c_uint8]
    lib.host_config.argtypes = [ctypes.c_char_p]
    lib.host_config.restype = ctypes.c_long
    lib.host_parser_buf.argtypes = [ctypes.c_char_p]
    lib.host_parser_buf.restype = ctypes.c_uint8
    return lib


class CBoard:
    """The C board (one global instance in the library)."""

    def __init__(self, lib, reset_flags=0x01):
        self.lib = lib
        self.buf = ctypes.create_string_buffer(8192)
        self.pbuf = ctypes.create_string_buffer(64)
        lib.host_init(reset_flags)

    def receive(self, data, now_ms):
        n = self.lib.host_rx(bytes(data), len(data), now_ms & 0xFFFFFFFF, self.buf, 8192)
        return self.buf.raw[:n]

    def poll(self, now_ms):
        n = self.lib.host_poll(now_ms & 0xFFFFFFFF, self.buf, 8192)
        return self.buf.raw[:n]

    def parser_buf(self):
        n = self.lib.host_parser_buf(self.pbuf)
        return self.pbuf.raw[:n]

    def tick(self, raw):
        self.lib.host_tick(raw)

    def pulse_us(self):
        return self.lib.host_pulse_us()

    def output_on(self):
        return bool(self.lib.host_output_on())


CONFIG_NAMES = {
    'travel_min_dd': 'ATT_TRAVEL_MIN_DD', 'travel_max_dd': 'ATT_TRAVEL_MAX_DD',
    'retract_dd': 'ATT_RETRACT_DD', 'deploy_dd': 'ATT_DEPLOY_DD',
    'pulse_us_at_min': 'ATT_PULSE_US_AT_MIN', 'pulse_us_at_max': 'ATT_PULSE_US_AT_MAX',
    'pulse_us_min': 'ATT_PULSE_US_MIN', 'pulse_us_max': 'ATT_PULSE_US_MAX',
    'tick_ms': 'ATT_TICK_MS', 'ramp_dps': 'ATT_RAMP_DPS', 'feedback': 'ATT_FEEDBACK',
    'fb_raw_at_min': 'ATT_FB_RAW_AT_MIN', 'fb_raw_at_max': 'ATT_FB_RAW_AT_MAX',
    'fb_raw_valid_min': 'ATT_FB_RAW_VALID_MIN', 'fb_raw_valid_max': 'ATT_FB_RAW_VALID_MAX',
    'tol_dd': 'ATT_TOL_DD', 'settle_timeout_ticks': 'ATT_SETTLE_TIMEOUT_TICKS',
    'settle_open_ticks': 'ATT_SETTLE_OPEN_TICKS', 'watchdog': 'ATT_WATCHDOG',
}


def test_emulator_config_matches_firmware_config(host_lib):
    cfg = BoardConfig()
    for field_name, c_name in CONFIG_NAMES.items():
        assert host_lib.host_config(c_name.encode()) == int(getattr(cfg, field_name)), c_name
    assert host_lib.host_config(b'ATT_RAMP_STEP_DD') == cfg.ramp_step_dd
    version = tuple(host_lib.host_config(f'ATT_FW_{p}'.encode())
                    for p in ('MAJOR', 'MINOR', 'PATCH'))
    assert version == cfg.fw_version
    # and config.h's text (the Makefile passes FEEDBACK/WATCHDOG on the command line)
    text = CONFIG_H.read_text()
    for field_name, c_name in CONFIG_NAMES.items():
        m = re.search(rf'#define {c_name} (\d+)', text)
        if m:
            assert int(m.group(1)) == int(getattr(cfg, field_name)), c_name


# ---- differential test: C firmware logic vs Python emulator ---------------------------------


class Session:
    """Drives the C and the Python board with the same bytes, times and feedback readings and
    checks that they answer byte for byte alike."""

    def __init__(self, lib, rng):
        self.rng = rng
        self.cfg = BoardConfig()
        self.c = CBoard(lib)
        self.py = BoardCore(self.cfg)
        self.servo = Sg90(self.cfg)
        self.now = rng.randrange(0, 2**32)  # the millisecond clock may be about to wrap
        self.next_tick = self.now + 20
        self.seq = 0
        self.sent: list[bytes] = []
        self.replies = 0

    def _compare(self, c_out, py_out, what):
        py_bytes = b''.join(py_out)
        assert c_out == py_bytes, f'{what}: C {c_out.hex()} != Python {py_bytes.hex()}'
        assert self.c.parser_buf() == bytes(self.py.parser.buf), what
        self.replies += len(py_out)

    def rx(self, data):
        self._compare(self.c.receive(data, self.now), self.py.receive(data, self.now),
                      f'rx {bytes(data).hex()} at {self.now}')

    def advance(self, dt):
        end = self.now + dt
        while self.next_tick <= end:
            self.now = self.next_tick
            self._compare(self.c.poll(self.now), self.py.poll(self.now), 'poll')
            on = self.py.output_on
            assert self.c.output_on() == on
            assert self.c.pulse_us() == self.py.pulse_us()
            self.servo.step(self.py.pulse_us() if on else None, TICK_S)
            raw = self.servo.raw()
            self.c.tick(raw)
            self.py.tick(raw)
            self.next_tick += 20
        self.now = end
        self._compare(self.c.poll(self.now), self.py.poll(self.now), 'poll')

    def request(self):
        rng = self.rng
        kind = rng.choice(['ping', 'status', 'diag', 'deploy', 'retract', 'angle', 'angle',
                           'stop', 'bad_angle', 'bad_mode', 'bad_flags', 'unknown',
                           'bad_len', 'preempt'])
        self.seq = (self.seq + 1) & 0xFF
        payload = b''
        cmd = {'ping': Cmd.PING, 'status': Cmd.GET_STATUS, 'diag': Cmd.GET_DIAG,
               'stop': Cmd.STOP}.get(kind, Cmd.SET_RACK)
        if kind == 'deploy':
            payload = ap.set_rack_payload(Mode.DEPLOY)
        elif kind == 'retract':
            payload = ap.set_rack_payload(Mode.RETRACT)
        elif kind == 'angle':
            payload = ap.set_rack_payload(Mode.ANGLE, rng.randrange(0, 901))
        elif kind == 'preempt':
            payload = ap.set_rack_payload(rng.randrange(3), rng.randrange(0, 901), preempt=True)
        elif kind == 'bad_angle':
            payload = ap.set_rack_payload(Mode.ANGLE, rng.choice([-1, 901, -32768, 32767]))
        elif kind == 'bad_mode':
            payload = ap.set_rack_payload(rng.randrange(3, 256), 0)
        elif kind == 'bad_flags':
            payload = bytes([1, rng.randrange(2, 256), 0, 0])
        elif kind == 'unknown':
            cmd = rng.choice([0x00, 0x06, 0x42, 0x7F, 0x80, 0x81, 0xFF])
        elif kind == 'bad_len':
            cmd = rng.choice(list(Cmd))
            size = rng.randrange(0, ap.MAX_PAYLOAD + 1)
            if size == (ap.SET_RACK_LEN if cmd == Cmd.SET_RACK else 0):
                size += 1
            payload = bytes(rng.randrange(256) for _ in range(size))
        frame = ap.encode_frame(self.seq, cmd, payload)
        self.sent.append(frame)
        return frame

    def step(self):
        rng = self.rng
        r = rng.random()
        if r < 0.30:
            self.advance(rng.choice([1, 5, 19, 20, 35, 60, 200]))
        elif r < 0.62:
            frame = self.request()
            if rng.random() < 0.15:  # split across two reads, sometimes too slowly
                cut = rng.randrange(1, len(frame))
                self.rx(frame[:cut])
                self.advance(rng.choice([1, 10, 49, 50, 80]))
                self.rx(frame[cut:])
            else:
                self.rx(frame)
        elif r < 0.72 and self.sent:  # retransmission of a recent request
            self.rx(rng.choice(self.sent[-3:]))
        elif r < 0.78:  # corrupted request
            frame = bytearray(self.request())
            frame[rng.randrange(2, len(frame))] ^= 1 << rng.randrange(8)
            self.rx(bytes(frame))
        elif r < 0.84:  # garbage
            self.rx(bytes(rng.choice([ap.SYNC0, ap.SYNC1, rng.randrange(256), rng.randrange(12)])
                          for _ in range(rng.randrange(1, 30))))
        elif r < 0.89:  # truncated request, the rest never comes
            frame = self.request()
            self.rx(frame[:rng.randrange(1, len(frame))])
        elif r < 0.91:  # header with an impossible length
            self.rx(bytes([ap.SYNC0, ap.SYNC1, rng.randrange(ap.MAX_PAYLOAD + 1, 256)]))
        elif r < 0.95:  # the rack jams somewhere, or comes free
            if rng.random() < 0.5:
                self.servo.obstacle_dd = rng.uniform(0, 900)
            else:
                self.servo.obstacle_dd = None
        elif r < 0.97:  # feedback wire comes off / back
            self.servo.feedback_wired = not self.servo.feedback_wired
        else:  # a UART error reported by the hardware layer
            err = rng.choice([Err.RX_OVERFLOW, Err.RX_FRAMING])
            self.c.lib.host_rx_error(err)
            self.py.rx_error(err)


@pytest.mark.parametrize('seed', range(12))
def test_emulator_matches_firmware_byte_for_byte(host_lib, seed):
    session = Session(host_lib, random.Random(seed))
    for _ in range(400):
        session.step()
    for cmd in (Cmd.GET_STATUS, Cmd.GET_DIAG):
        session.seq = (session.seq + 1) & 0xFF
        session.rx(ap.encode_frame(session.seq, cmd))
    assert session.replies > 150  # the session really exercised the protocol


# ---- deterministic motion timing (tick level) -----------------------------------------------


def _accept(sim: BoardSim, cmd, payload=b'', seq=1, now=0):
    replies = sim.core.receive(ap.encode_frame(seq, cmd, payload), now)
    assert len(replies) == 1
    (event, frame), = ap.FrameParser().feed(replies[0], 0)
    return ap.decode_reply(frame)


def _run_until_idle(sim: BoardSim, max_ticks=500):
    for _ in range(max_ticks):
        sim.tick()
        if not sim.core.status().moving:
            return
    raise AssertionError('still moving')


@pytest.mark.parametrize('ramp_dps', [150, 300, 600, 1200, 9000])
def test_horn_travel_time_follows_ramp_and_sg90_speed(ramp_dps):
    """Full stroke (90 deg) takes max(90/ramp, 0.1 s per 60 deg) plus at most two ticks (the
    servo sees a new pulse one period later; tick quantization)."""
    sim = BoardSim(BoardConfig(ramp_dps=ramp_dps), servo_speed_dps=600.0)
    sim.tick()
    expected_s = max(90.0 / ramp_dps, 90.0 / 600.0)
    for mode, goal in ((Mode.DEPLOY, 900), (Mode.RETRACT, 0)):
        last = sim.servo.angle_dd
        ack = _accept(sim, Cmd.SET_RACK, ap.set_rack_payload(mode), seq=int(mode) + 1)
        assert isinstance(ack, ap.Ack)
        max_step = 0.0
        for _ in range(200):
            sim.tick()
            max_step = max(max_step, abs(sim.servo.angle_dd - last))
            last = sim.servo.angle_dd
            if not sim.core.status().moving:
                break
        motion = sim.motions[-1]
        assert motion.result == 'done' and sim.servo.angle_dd == goal
        travel = motion.horn_travel_s()
        assert expected_s <= travel <= expected_s + 2 * TICK_S + 1e-9, (travel, expected_s)
        # never faster than the SG-90: 600 deg/s = 12 deg per 20 ms tick
        assert max_step <= 120.0 + 1e-9
        # with feedback, done is reported within a tick of the horn's arrival
        assert motion.end_tick - motion.horn_arrival_tick <= 1


def test_default_stroke_timing_and_pulse_range():
    sim = BoardSim()
    cfg = sim.cfg
    assert cfg.ramp_dps == 300 and cfg.deploy_dd == 900
    sim.tick()
    _accept(sim, Cmd.SET_RACK, ap.set_rack_payload(Mode.DEPLOY))
    pulses = []
    while True:
        sim.tick()
        pulses.append(sim.core.pulse_us())
        if not sim.core.status().moving:
            break
    motion = sim.motions[-1]
    assert motion.end_tick - motion.start_tick == 16  # 15 ramp ticks (0.3 s) + 1 to arrive
    assert pulses[-1] == cfg.pulse_us_at_max == 2000
    assert all(cfg.pulse_us_min <= p <= cfg.pulse_us_max for p in pulses)
    assert all(b - a <= 67 for a, b in zip(pulses, pulses[1:]))  # 6 deg per tick
    st = sim.core.status()
    assert st.at_target and st.measured_dd == 900 and st.position_dd == 900


def test_open_loop_build_finishes_after_settle_time():
    sim = BoardSim(BoardConfig(feedback=False))
    sim.tick()
    ack = _accept(sim, Cmd.SET_RACK, ap.set_rack_payload(Mode.DEPLOY))
    assert not ap.Status.unpack(ack.data).has_feedback
    _run_until_idle(sim)
    motion = sim.motions[-1]
    assert motion.end_tick - motion.start_tick == 15 + sim.cfg.settle_open_ticks
    st = sim.core.status()
    assert st.at_target and st.measured_deg is None


def test_missing_feedback_wire_falls_back_to_open_loop():
    sim = BoardSim(feedback_wired=False)
    sim.tick()
    _accept(sim, Cmd.SET_RACK, ap.set_rack_payload(Mode.DEPLOY))
    _run_until_idle(sim)
    st = sim.core.status()
    assert st.at_target and not st.has_feedback and not st.fault


def test_jam_is_detected_and_servo_released():
    sim = BoardSim()
    sim.tick()
    sim.servo.obstacle_dd = 300.0  # rack hits the other module at 30 deg
    _accept(sim, Cmd.SET_RACK, ap.set_rack_payload(Mode.DEPLOY))
    _run_until_idle(sim)
    motion = sim.motions[-1]
    assert motion.result == 'jammed'
    assert motion.end_tick - motion.start_tick == 15 + sim.cfg.settle_timeout_ticks
    st = sim.core.status()
    assert st.faulted and st.fault == Err.JAMMED and st.last_error == Err.JAMMED
    assert not st.output_on and not st.at_target
    assert abs(st.measured_dd - 300) <= 5
    # retracting (away from the obstacle) clears the fault, resuming from the measured angle
    ack = _accept(sim, Cmd.SET_RACK, ap.set_rack_payload(Mode.RETRACT), seq=2)
    st = ap.Status.unpack(ack.data)
    assert not st.faulted and st.output_on and abs(st.position_dd - 300) <= 5
    _run_until_idle(sim)
    assert sim.motions[-1].result == 'done' and sim.servo.angle_dd == 0


# ---- protocol behaviour at the core ---------------------------------------------------------


def _reply(core: BoardCore, seq, cmd, payload=b'', now=0):
    replies = core.receive(ap.encode_frame(seq, cmd, payload), now)
    assert len(replies) == 1, replies
    (_, frame), = ap.FrameParser().feed(replies[0], 0)
    return ap.decode_reply(frame), replies[0]


def test_duplicate_state_changing_request_is_reacked_not_reexecuted():
    core = BoardCore()
    core.tick(240)
    deploy = ap.set_rack_payload(Mode.DEPLOY)
    first, raw1 = _reply(core, 10, Cmd.SET_RACK, deploy)
    for _ in range(3):
        core.tick(240)
    again, raw2 = _reply(core, 10, Cmd.SET_RACK, deploy)
    assert raw2 == raw1  # the very same reply, not a fresh status
    assert core.executed == 1 and core.duplicates == 1 and core.handled[Cmd.SET_RACK] == 1
    # same seq, different request: executed (here refused: busy)
    nack, _ = _reply(core, 10, Cmd.SET_RACK, ap.set_rack_payload(Mode.RETRACT))
    assert nack == ap.Nack(10, Cmd.SET_RACK, Err.BUSY)
    # read-only commands are always answered fresh
    s1, _ = _reply(core, 11, Cmd.GET_STATUS)
    core.tick(240)
    s2, _ = _reply(core, 11, Cmd.GET_STATUS)
    assert s1.data != s2.data
    # a PING opens a new session: the cache is forgotten
    _reply(core, 12, Cmd.STOP)
    _reply(core, 13, Cmd.PING)
    _reply(core, 12, Cmd.STOP)
    assert core.handled[Cmd.STOP] == 2


@pytest.mark.parametrize('cmd, payload, error', [
    (Cmd.PING, b'\x00', Err.BAD_LENGTH),
    (Cmd.GET_STATUS, b'\x00\x00', Err.BAD_LENGTH),
    (Cmd.SET_RACK, b'\x01\x00\x00', Err.BAD_LENGTH),
    (Cmd.STOP, b'\x01', Err.BAD_LENGTH),
    (0x42, b'', Err.UNKNOWN_CMD),
    (ap.Reply.ACK, b'\x01', Err.UNKNOWN_CMD),
    (Cmd.SET_RACK, ap.set_rack_payload(Mode.ANGLE, 901), Err.OUT_OF_RANGE),
    (Cmd.SET_RACK, ap.set_rack_payload(Mode.ANGLE, -1), Err.OUT_OF_RANGE),
    (Cmd.SET_RACK, ap.set_rack_payload(3), Err.BAD_ARG),
    (Cmd.SET_RACK, bytes([1, 0x02, 0, 0]), Err.BAD_ARG),
])
def test_nack_cases(cmd, payload, error):
    core = BoardCore()
    reply, _ = _reply(core, 5, cmd, payload)
    assert reply == ap.Nack(5, cmd, error)
    assert core.status().last_error == error
    assert core.state == 0 and not core.output_on  # nothing moved


def test_nack_bad_crc_and_busy_and_preempt():
    core = BoardCore()
    core.tick(240)
    frame = bytearray(ap.encode_frame(7, Cmd.SET_RACK, ap.set_rack_payload(Mode.DEPLOY)))
    frame[6] ^= 0x10
    replies = core.receive(bytes(frame), 0)
    (_, f), = ap.FrameParser().feed(replies[0], 0)
    assert ap.decode_reply(f) == ap.Nack(7, Cmd.SET_RACK, Err.BAD_CRC)
    assert not core.output_on and core.rx_errors == 1
    ack, _ = _reply(core, 8, Cmd.SET_RACK, ap.set_rack_payload(Mode.DEPLOY))
    assert isinstance(ack, ap.Ack) and ap.Status.unpack(ack.data).moving
    # same target while moving: fine (idempotent); another target: busy unless preempting
    ack, _ = _reply(core, 9, Cmd.SET_RACK, ap.set_rack_payload(Mode.ANGLE, 900))
    assert isinstance(ack, ap.Ack)
    nack, _ = _reply(core, 10, Cmd.SET_RACK, ap.set_rack_payload(Mode.RETRACT))
    assert nack == ap.Nack(10, Cmd.SET_RACK, Err.BUSY)
    ack, _ = _reply(core, 11, Cmd.SET_RACK, ap.set_rack_payload(Mode.RETRACT, preempt=True))
    assert isinstance(ack, ap.Ack) and ap.Status.unpack(ack.data).target_dd == 0


def test_core_resyncs_after_garbage_and_expires_half_frames():
    core = BoardCore()
    ping = ap.encode_frame(1, Cmd.PING)
    replies = core.receive(b'\x00\xa5\xa5\x5a\x0c\xff\x5a' + ping, 0)
    assert len(replies) == 1 and replies[0][3] == 1  # answered seq 1
    assert core.rx_errors == 1 and core.last_error == Err.BAD_LENGTH
    # a half frame, then silence: dropped after RX_TIMEOUT_MS; a fake header swallowing a
    # real request: the request is still answered once the header times out
    assert core.receive(ap.encode_frame(2, Cmd.GET_STATUS)[:4], 1000) == []
    assert core.poll(1000 + ap.RX_TIMEOUT_MS - 1) == []
    assert core.poll(1000 + ap.RX_TIMEOUT_MS) == []
    assert core.last_error == Err.RX_TIMEOUT
    assert core.receive(b'\xa5\x5a\x0b' + ping, 2000) == []
    replies = core.poll(2000 + ap.RX_TIMEOUT_MS)
    assert len(replies) == 1 and replies[0][4] == ap.Reply.ACK


# ---- real time: client <-> emulator on a pty ------------------------------------------------


@pytest.fixture
def board():
    with AttachmentBoard() as b:
        yield b


@pytest.fixture
def client(board):
    c = AttachmentClient(board.port, reply_timeout=0.1, retries=3, move_timeout=3.0)
    yield c
    c.close()


def test_client_ping_status_and_deploy_retract(board, client):
    info = client.open()
    assert info.proto == ap.PROTO_VERSION and info.version == '1.0.0'
    assert info.travel_max_dd == 900 and info.ramp_dps == 300 and info.caps & ap.Cap.FEEDBACK
    st = client.status()
    assert not st.moving and not st.output_on and st.position_dd == 0
    t0 = time.monotonic()
    st = client.deploy()
    elapsed = time.monotonic() - t0
    assert st.at_target and st.target_deg == 90.0 and st.measured_dd == 900
    assert board.horn_deg == 90.0
    assert 0.28 <= elapsed < 2.0  # 90 deg at 300 deg/s, plus polling
    assert board.motions[-1].end_tick - board.motions[-1].start_tick == 16
    st = client.retract()
    assert st.at_target and st.position_dd == 0 and board.horn_deg == 0.0
    assert board.handled(Cmd.SET_RACK) == 2
    assert client.stats['retries'] == 0 and client.stats['timeouts'] == 0


def test_emulated_sg90_stroke_time_in_real_time():
    # ramp faster than the servo: the SG-90's own speed (0.1 s per 60 deg) limits the stroke
    with AttachmentBoard(BoardConfig(ramp_dps=3000), servo_speed_dps=600.0) as fast:
        c = AttachmentClient(fast.port)
        try:
            c.deploy()
            motion = fast.motions[-1]
            assert 0.15 <= motion.horn_travel_s() <= 0.15 + 2 * TICK_S
            assert fast.horn_deg == 90.0
        finally:
            c.close()


def test_client_retries_dropped_reply_without_reexecuting(board, client):
    client.open()
    board.drop_replies(1)
    st = client.deploy(wait=False)
    assert st.target_dd == 900
    assert client.stats['retries'] == 1
    assert board.handled(Cmd.SET_RACK) == 1 and board.duplicates == 1
    assert board.fault_counts['dropped'] == 1
    client.wait_idle()
    assert len(board.motions) == 1


@pytest.mark.parametrize('truncate', [False, True])
def test_client_recovers_from_corrupt_reply(board, client, truncate):
    client.open()
    board.corrupt_replies(1, truncate=truncate)
    st = client.retract()
    assert st.at_target
    assert client.stats['retries'] == 1 and client.stats['corrupt'] >= 1
    assert board.handled(Cmd.SET_RACK) == 1 and board.duplicates == 1


def test_client_times_out_when_board_stays_silent(board, client):
    client.open()
    board.drop_replies(10)
    t0 = time.monotonic()
    with pytest.raises(AttachmentTimeout, match=r'no valid reply to SET_RACK .* 4 attempts'):
        client.deploy()
    assert time.monotonic() - t0 < 2.0
    assert board.handled(Cmd.SET_RACK) == 1 and board.duplicates == 3  # moved once only
    board.clear_faults()
    assert board.wait_for(lambda b: not b.status().moving, 3.0)
    assert client.status().at_target


def test_client_raises_on_jammed_rack(board, client):
    client.open()
    board.jam(at_deg=40.0)
    with pytest.raises(AttachmentJammed, match='jammed') as info:
        client.deploy()
    st = info.value.status
    assert st.fault == Err.JAMMED and not st.output_on
    assert abs(st.measured_deg - 40.0) < 1.0
    assert abs(board.horn_deg - 40.0) < 1e-6
    # the rack never reached the target: status keeps reporting the fault
    assert client.status().faulted
    board.unjam()
    assert client.retract().at_target


def test_client_raises_on_fully_stuck_rack(board, client):
    client.open()
    board.jam()
    with pytest.raises(AttachmentJammed):
        client.set_angle(45.0)
    assert board.horn_deg == 0.0


def test_client_nacks(board, client):
    client.open()
    with pytest.raises(AttachmentNack, match='OUT_OF_RANGE') as info:
        client.set_angle(95.0)
    assert info.value.error == Err.OUT_OF_RANGE and info.value.cmd == Cmd.SET_RACK
    client.deploy(wait=False)
    with pytest.raises(AttachmentBusy, match='BUSY'):
        client.retract(wait=False)
    st = client.retract(preempt=True)
    assert st.at_target and st.position_dd == 0
    assert client.set_engaged(True).at_target


def test_client_port_errors_unplug_and_replug(tmp_path):
    link = str(tmp_path / 'attachment')
    with AttachmentBoard(link=link) as b:
        c = AttachmentClient(link)
        try:
            c.deploy()
            b.unplug()
            with pytest.raises(AttachmentPortError, match='unplugged|cannot open'):
                c.status()
            with pytest.raises(AttachmentPortError):
                c.status()
            b.replug()
            st = c.status()  # reopens the port
            assert st.at_target and st.position_dd == 900  # the board kept its state
        finally:
            c.close()
    with pytest.raises(AttachmentPortError, match='cannot open'):
        AttachmentClient(str(tmp_path / 'nothing')).open()


def test_client_resyncs_on_garbage_before_a_reply(board, client):
    client.open()
    board.garbage_before_replies(b'\x00\xff\xa5\x5a\x03 noise \xa5\x5a\x0b\xa5', n=2)
    assert client.status().position_dd == 0
    assert client.deploy(wait=False).target_dd == 900
    assert board.handled(Cmd.SET_RACK) == 1


def test_board_resyncs_after_garbage_on_raw_port(board):
    with serial.Serial(board.port, ap.BAUD, timeout=0.01) as ser:
        # a fake header (LEN 11) swallows the start of the PING: NACK BAD_CRC for the fake
        # frame, then the rescan finds the PING
        ser.write(b'\xa5\x5a\x0b\x13\x37 garbage \xa5\x5a' + ap.encode_frame(0x21, Cmd.PING))
        parser = ap.FrameParser()
        deadline = time.monotonic() + 2.0
        replies = []
        while time.monotonic() < deadline and not any(r.seq == 0x21 for r in replies):
            replies += [ap.decode_reply(f) for e, f in parser.feed(ser.read(64), 0)
                        if e == Event.FRAME]
        assert replies[0] == ap.Nack(0x13, 0x37, Err.BAD_CRC)
        ping = [r for r in replies if r.seq == 0x21]
        assert ping and isinstance(ping[0], ap.Ack) and ping[0].cmd == Cmd.PING
        assert ap.PingInfo.unpack(ping[0].data).proto == ap.PROTO_VERSION
        # half a frame, then silence: the board drops it after RX_TIMEOUT_MS and answers the
        # next request
        ser.write(ap.encode_frame(0x22, Cmd.GET_STATUS)[:4])
        assert board.wait_for(lambda b: b.status().last_error == Err.RX_TIMEOUT, 2.0)
        ser.write(ap.encode_frame(0x23, Cmd.GET_STATUS))
        replies = []
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and not replies:
            replies = [ap.decode_reply(f) for e, f in parser.feed(ser.read(64), 0)
                       if e == Event.FRAME]
        assert replies and replies[0].seq == 0x23


def test_client_errors_are_attachment_errors():
    for exc in (AttachmentBusy, AttachmentJammed, AttachmentNack, AttachmentPortError,
                AttachmentTimeout):
        assert issubclass(exc, AttachmentError)


def test_client_open_times_out_on_silent_port():
    master, slave = os.openpty()
    try:
        c = AttachmentClient(os.ttyname(slave), reply_timeout=0.05, retries=0, boot_timeout=0.3)
        with pytest.raises(AttachmentTimeout, match='does not answer PING'):
            c.open()
        assert not c.is_open
    finally:
        os.close(master)
        os.close(slave)


def test_console_script_main(tmp_path):
    link = tmp_path / 'att'
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get('PYTHONPATH', ''))
    proc = subprocess.Popen([sys.executable, '-m', 'requbis_sim.attachment_board',
                             '--link', str(link), '--ramp-dps', '600'],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        tty_path = proc.stdout.readline().strip()
        assert tty_path.startswith('/dev/'), proc.stderr.read()
        assert os.path.realpath(link) == tty_path
        c = AttachmentClient(str(link))
        try:
            assert c.open().ramp_dps == 600
            assert c.deploy().at_target
        finally:
            c.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    assert not link.exists()


def test_motion_helpers():
    cfg = dataclasses.replace(BoardConfig(), ramp_dps=600)
    sim = BoardSim(cfg)
    sim.tick()
    _accept(sim, Cmd.SET_RACK, ap.set_rack_payload(Mode.ANGLE, 450))
    _run_until_idle(sim)
    m = sim.motions[-1]
    assert m.result == 'done' and math.isclose(sim.servo.angle_dd, 450.0)
    assert m.duration_s() == (m.end_tick - m.start_tick) * TICK_S
