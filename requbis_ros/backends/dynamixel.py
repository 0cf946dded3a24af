"""The driver's dynamixel backend: one snake's AX-12A / MX-28 chain on Protocol 1.0.

No ROS import (the driver node maps it onto its lifecycle, topics and services). The bus
transactions are :class:`~requbis_ros.backends.dxl_bus.DxlBus`'s; the units and the table
checks are :mod:`~requbis_ros.backends.servo_table`'s.

Lifecycle (driver node state -> here):

- configure = :meth:`DynamixelBackend.open`: open the port; PING every ID (``ping_retries``
  tries) and read its model number (12 AX-12A, 29 MX-28; anything else is refused);
  read its EEPROM settings; the return delay time (addr 5) and the status return level
  (addr 16) are compared with the wanted values and written when they differ if
  ``set_servo_settings`` (else a warning). A servo in wheel mode or whose CW/CCW angle
  limits (addr 6/8) do not contain the table's limits is refused. A missing servo fails
  configure with a message naming its ID, joint and model.
- activate = :meth:`read` + ``torque(True)``: read every present position, write it as the
  goal (with the moving speed), then torque on (addr 24) ID by ID.
- deactivate / shutdown / error exits = ``torque(False)``: a broadcast torque off, then
  each ID on its own (best effort).

The control cycle (:meth:`read` then :meth:`write`, once a driver tick):

- ``write``: one SYNC_WRITE of goal position + moving speed (addr 30, 4 bytes a servo) for
  every servo in the loop. The moving speed is the joint's ``max_velocity`` (never 0,
  which would mean "no speed control"); the setpoints at the driver's rate shape the motion.
- ``read``: a READ of each AX-12A (which has no BULK_READ), then one BULK_READ of the
  MX-28s, 10 bytes from addr 34: torque limit, present position, speed, load, voltage,
  temperature. The error byte of every status packet is decoded. A damaged reply is read
  again (``read_retries``) and counted; a servo silent in the bulk read silences the ones
  after it, which are then read singly.

Stale values: a :class:`JointReading` marks in ``fresh`` which joints were read in this
cycle; the driver publishes only those. Its ``stamp`` is the middle of the read phase.

Faults (each one shows in :meth:`diagnostics`, none raises out of the loop but a lost port):

- silence: a servo that misses ``drop_after`` cycles in a row is dropped from the loop (the
  others carry on) and PINGed every ``reprobe_period`` s; when it answers it is verified
  again (model, settings), its goal is set to its present position and its torque restored,
  and :meth:`take_resync` tells the driver to hold there.
- damaged replies: retried and counted (``corrupt``, ``retries``).
- overload / overheat shutdown: the servo zeroes its torque limit (addr 34) and latches the
  error bits; the servo is reported (ERROR) and :meth:`rearm` writes its goal = present,
  then the torque limit back (its EEPROM max torque), and checks it held.
- input voltage: the error bit or a present voltage outside the servo's limits (addr 12/13)
  is a WARN.
- the port disappearing: every operation raises BackendError while it is away; the port
  is reopened with a backoff (0.1 s doubling to ``reconnect_max_backoff``) and the servos
  verified again (a missing one is then dropped, not fatal); goals are set to the present
  positions and the torque state restored before the loop resumes (:meth:`take_resync`).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from requbis_ros.backends import dxl_protocol as ct
from requbis_ros.backends.base import (
    ATTACHMENT_TIMEOUT,
    DIAG_ERROR,
    DIAG_OK,
    DIAG_STALE,
    DIAG_WARN,
    BackendError,
    DiagStatus,
    JointReading,
    ServoBackend,
)
from requbis_ros.backends.dxl_bus import (
    DxlBus,
    DxlCorrupt,
    DxlError,
    DxlPortError,
    DxlTimeout,
    Status,
    packet,
)
from requbis_ros.backends.dxl_protocol import build_packet
from requbis_ros.backends.servo_table import ServoConfig, ServoTable, TableError

READ_ADDR = ct.ADDR_TORQUE_LIMIT  # 34: torque limit, position, speed, load, voltage, temp
READ_LEN = ct.ADDR_PRESENT_TEMPERATURE + 1 - READ_ADDR  # 10 bytes
EEPROM_ADDR = ct.ADDR_ID  # 3 .. 18: ID .. shutdown
EEPROM_LEN = ct.ADDR_SHUTDOWN + 1 - EEPROM_ADDR
SHUTDOWN_BITS = ct.ERR_OVERLOAD | ct.ERR_OVERHEATING
TEMPERATURE_WARN_MARGIN = 5  # C below the servo's limit: WARN


@dataclass
class _Servo:
    """Run-time state of one servo."""

    cfg: ServoConfig
    index: int  # joint index
    in_loop: bool = True
    shutdown: bool = False
    misses: int = 0  # consecutive cycles without a valid reply
    timeouts: int = 0
    corrupt: int = 0
    retries: int = 0
    drops: int = 0
    rearms: int = 0
    error: int = 0  # error byte of the last status packet
    errors_seen: int = 0  # OR of every error byte since configure
    torque_limit: int | None = None
    position: int | None = None
    speed: int = 0
    load: int = 0
    voltage: float | None = None  # V
    temperature: int | None = None  # C
    last_reply: float | None = None  # monotonic
    dropped_at: float | None = None
    next_probe: float = 0.0
    max_torque: int = 1023  # EEPROM 14: what re-arm writes back
    min_voltage: float = 6.0
    max_voltage: float = 14.0
    temperature_limit: int = 70
    return_delay: int = 0
    status_return_level: int = 2
    goal: int | None = None
    voltage_bad: bool = False
    notes: list[str] = field(default_factory=list)  # configure findings (warnings)

    @property
    def label(self) -> str:
        return f"ID {self.cfg.id} ({self.cfg.joint}, {self.cfg.model_name})"


class DynamixelBackend(ServoBackend):
    """One snake's servos on a Protocol 1.0 bus (see the module doc)."""

    torque_off_at_exit = True

    def __init__(self, joint_names: Sequence[str], lower, upper, table: ServoTable, *,
                 port: str, baud_rate: int = 1_000_000, latency_timer: float = 16.0,
                 return_delay_time: int = 0, status_return_level: int = 2,
                 set_servo_settings: bool = True, ping_retries: int = 3,
                 read_retries: int = 1, drop_after: int = 3, reprobe_period: float = 1.0,
                 reconnect_max_backoff: float = 2.0, busy_wait: float = 0.0,
                 attachment_port: str = "",
                 attachment_timeout: float = ATTACHMENT_TIMEOUT, bus: DxlBus | None = None,
                 attachment_factory=None) -> None:
        super().__init__(joint_names, lower, upper)
        if table.joints != self.joint_names:
            raise BackendError(f"servo table joints {table.joints} are not the driver's "
                               f"{self.joint_names}")
        if not port and bus is None:
            raise BackendError("backend 'dynamixel' needs a port (parameter port, e.g. "
                               "/dev/ttyUSB0)")
        if status_return_level not in (1, 2):
            raise BackendError(f"status_return_level must be 1 or 2 (0 answers PING only: "
                               f"no reads), got {status_return_level}")
        if not 0 <= return_delay_time <= 254:
            raise BackendError(f"return_delay_time must be 0..254 (2 us a unit), got "
                               f"{return_delay_time}")
        if drop_after < 1 or ping_retries < 1 or read_retries < 0:
            raise BackendError("drop_after and ping_retries must be >= 1, read_retries >= 0")
        self.table = table
        # the table narrows the model's limits (checked inside them by ServoTable)
        self.lower = table.lower
        self.upper = table.upper
        self.bus = bus or DxlBus(port, baud_rate, latency_timer, busy_wait_s=busy_wait * 1e-6)
        self.port = self.bus.port
        self.baud_rate = self.bus.baudrate
        self.want_return_delay = int(return_delay_time)
        self.want_status_level = int(status_return_level)
        self.set_servo_settings = bool(set_servo_settings)
        self.ping_retries = int(ping_retries)
        self.read_retries = int(read_retries)
        self.drop_after = int(drop_after)
        self.reprobe_period = float(reprobe_period)
        self.reconnect_max_backoff = float(reconnect_max_backoff)
        self.servos = [_Servo(cfg, i) for i, cfg in enumerate(table)]
        self._read_pkt = [packet(cfg.id, ct.INST_READ, bytes((READ_ADDR, READ_LEN)))
                          for cfg in table]
        self._speed_bytes = [cfg.speed_units(cfg.max_velocity).to_bytes(2, "little")
                             for cfg in table]
        # ServoConfig.to_ticks's arithmetic, unrolled for the control loop (write)
        self._tick_conv = [(cfg.id, cfg.model.centre, cfg.direction, cfg.zero_offset,
                            1.0 / cfg.rad_per_tick, cfg.model.position_max) for cfg in table]
        self._lower_list = [float(x) for x in self.lower]
        self._upper_list = [float(x) for x in self.upper]
        self._lock = threading.RLock()
        self._opened = False
        self._torque_on = False
        self._port_lost: str | None = None  # why, while the port is away
        self._lost_at = 0.0
        self._backoff = 0.1
        self._next_reconnect = 0.0
        self._reconnects = 0
        self._reconnect_attempts = 0
        self._resync = np.zeros(len(self.servos), dtype=bool)
        self._events: list[tuple[int, str]] = []
        self._cycle_times: list[float] = []
        self._last_cycle_end: float | None = None
        self._cycle_period: float | None = None
        self._positions = np.zeros(len(self.servos))
        self._velocities = np.zeros(len(self.servos))
        self._efforts = np.zeros(len(self.servos))
        # attachment board
        self.attachment_port = attachment_port
        self.attachment_timeout = float(attachment_timeout)
        self._attachment_factory = attachment_factory
        self._attachment = None
        self._attachment_lock = threading.Lock()
        self._attachment_state = "unknown"

    # --- lifecycle --------------------------------------------------------------------------
    def open(self) -> None:
        """Configure: open the port and verify every servo (BackendError if one fails)."""
        with self._lock:
            try:
                self._configure(initial=True)
            except BackendError:
                self.bus.close()
                raise
            self._opened = True
            self._port_lost = None

    def close(self) -> None:
        with self._lock:
            self.bus.close()
            self._opened = False
            self._torque_on = False
        with self._attachment_lock:
            if self._attachment is not None:
                self._attachment.close()
                self._attachment = None

    def _configure(self, initial: bool) -> None:
        try:
            self.bus.open()
        except DxlPortError as e:
            raise BackendError(str(e)) from None
        # the factory return delay (500 us) until the servos' own is known
        self.bus.return_delay_s = 0.000508
        missing = []
        for s in self.servos:
            try:
                self._verify(s)
            except DxlPortError as e:
                raise BackendError(str(e)) from None
            except (_Missing, DxlTimeout, DxlCorrupt) as e:
                why = str(e) if isinstance(e, _Missing) else f"servo {s.label}: {e}"
                if initial:
                    missing.append(why)
                else:
                    self._drop(s, time.monotonic(), why)
        if missing:
            raise BackendError(
                f"{'; '.join(missing)} on {self.port} at {self.baud_rate} bps: check power, "
                "wiring, the ID and the baud rate (an MX-28 leaves the factory at 57600 bps: "
                "set register 4 to 1 for 1 Mbps)")
        delays = [s.return_delay for s in self.servos if s.in_loop]
        self.bus.return_delay_s = 2e-6 * max(delays, default=0)

    def _retry(self, fn, tries: int):
        last: DxlError | None = None
        for _ in range(tries):
            try:
                return fn()
            except (DxlTimeout, DxlCorrupt) as e:
                last = e
        raise last

    def _verify(self, s: _Servo) -> None:
        """PING, model number, EEPROM settings of one servo; _Missing or BackendError."""
        bus, cfg = self.bus, s.cfg
        try:
            self._retry(lambda: bus.ping(cfg.id), self.ping_retries)
        except (DxlTimeout, DxlCorrupt) as e:
            raise _Missing(f"servo {s.label} does not answer PING ({self.ping_retries} "
                           f"tries, last: {e})") from None
        try:
            st = self._retry(lambda: bus.read(cfg.id, ct.ADDR_MODEL_NUMBER, 2), 3)
            number = int.from_bytes(st.params, "little")
            if number != cfg.model.model_number:
                known = {12: "AX-12A", 29: "MX-28", 30: "MX-28 with Protocol 2.0 firmware"}
                raise BackendError(
                    f"servo {s.label}: model number {number} "
                    f"({known.get(number, 'unknown')}), the table says {cfg.model_name} "
                    f"({cfg.model.model_number})")
            st = self._retry(lambda: bus.read(cfg.id, EEPROM_ADDR, EEPROM_LEN), 3)
        except (DxlTimeout, DxlCorrupt) as e:
            raise _Missing(f"servo {s.label} answers PING but not READ ({e}): status "
                           "return level 0?") from None
        ee = st.params

        def eeprom(addr: int, size: int = 1) -> int:
            return int.from_bytes(ee[addr - EEPROM_ADDR:addr - EEPROM_ADDR + size], "little")

        s.notes = []
        s.return_delay = eeprom(ct.ADDR_RETURN_DELAY_TIME)
        s.status_return_level = eeprom(ct.ADDR_STATUS_RETURN_LEVEL)
        s.temperature_limit = eeprom(ct.ADDR_TEMPERATURE_LIMIT)
        s.min_voltage = eeprom(ct.ADDR_MIN_VOLTAGE_LIMIT) / 10.0
        s.max_voltage = eeprom(ct.ADDR_MAX_VOLTAGE_LIMIT) / 10.0
        s.max_torque = eeprom(ct.ADDR_MAX_TORQUE, 2) or 1023
        cw, ccw = eeprom(ct.ADDR_CW_ANGLE_LIMIT, 2), eeprom(ct.ADDR_CCW_ANGLE_LIMIT, 2)
        if cw == 0 and ccw == 0:
            raise BackendError(f"servo {s.label} is in wheel mode (CW and CCW angle limits, "
                               "addresses 6 and 8, are 0): set them to 0 and the maximum")
        lo, hi = cfg.limit_ticks()
        if lo < cw or hi > ccw:
            raise BackendError(
                f"servo {s.label}: the table's limits are ticks {lo}..{hi}, outside the "
                f"servo's angle limits {cw}..{ccw} (EEPROM 6/8): widen them or narrow the "
                "table")
        for name, addr, have, want in (
                ("return delay time", ct.ADDR_RETURN_DELAY_TIME, s.return_delay,
                 self.want_return_delay),
                ("status return level", ct.ADDR_STATUS_RETURN_LEVEL, s.status_return_level,
                 self.want_status_level)):
            if have == want:
                continue
            if not self.set_servo_settings:
                if addr == ct.ADDR_STATUS_RETURN_LEVEL and have < 1:
                    raise BackendError(f"servo {s.label}: status return level {have} "
                                       "answers no READ; set it to 1 or 2")
                s.notes.append(f"{name} is {have}, wanted {want} (set_servo_settings false)")
                continue
            reply = s.status_return_level >= 2
            st = bus.write(cfg.id, addr, bytes((want,)), reply=reply)
            if st is not None and st.error:
                raise BackendError(f"servo {s.label}: writing {name} {want} failed: "
                                   f"{ct.describe_error(st.error)}")
            if addr == ct.ADDR_RETURN_DELAY_TIME:
                s.return_delay = want
            else:
                s.status_return_level = want
            s.notes.append(f"{name} set from {have} to {want}")
        s.in_loop = True
        s.misses = 0
        s.dropped_at = None

    # --- helpers ----------------------------------------------------------------------------
    def _write_one(self, s: _Servo, addr: int, data: bytes) -> int:
        """WRITE to one servo; its error byte (0 without a status packet)."""
        st = self.bus.write(s.cfg.id, addr, data, reply=s.status_return_level >= 2)
        if st is not None:
            self._note_error(s, st.error)
            return st.error
        return 0

    def _note_error(self, s: _Servo, error: int) -> None:
        s.error = error
        s.errors_seen |= error

    def _event(self, level: int, text: str) -> None:
        self._events.append((level, text))
        del self._events[:-100]

    def _drop(self, s: _Servo, now: float, why: str) -> None:
        if s.in_loop:
            s.drops += 1
            self._event(DIAG_ERROR, f"servo {s.label} dropped from the loop: {why}; "
                                    f"re-probing every {self.reprobe_period:g} s")
        s.in_loop = False
        s.dropped_at = now if s.dropped_at is None else s.dropped_at
        s.next_probe = now + self.reprobe_period
        s.notes = [why]

    def _decode(self, s: _Servo, st: Status) -> None:
        p = st.params
        s.torque_limit = p[0] | p[1] << 8
        s.position = p[2] | p[3] << 8
        s.speed = p[4] | p[5] << 8
        s.load = p[6] | p[7] << 8
        s.voltage = p[8] / 10.0
        s.temperature = p[9]
        s.last_reply = st.t
        s.misses = 0
        self._note_error(s, st.error)
        # torque limit 0: the servo shut itself down (the driver never writes 0)
        shutdown = s.torque_limit == 0
        if shutdown and not s.shutdown:
            why = ct.describe_error(st.error & SHUTDOWN_BITS) or "torque limit 0"
            self._event(DIAG_ERROR, f"servo {s.label} shut down ({why}): torque limit 0; "
                                    "remove the cause, then call the rearm service")
        s.shutdown = shutdown
        bad = bool(st.error & ct.ERR_VOLTAGE) or not (
            s.min_voltage <= s.voltage <= s.max_voltage)
        if bad != s.voltage_bad:
            self._event(DIAG_WARN if bad else DIAG_OK,
                        f"servo {s.label}: input voltage {s.voltage:.1f} V "
                        + ("outside" if bad else "back within")
                        + f" {s.min_voltage:.1f}..{s.max_voltage:.1f} V")
        s.voltage_bad = bad
        i, cfg = s.index, s.cfg
        self._positions[i] = cfg.to_rad(s.position)
        self._velocities[i] = cfg.speed_to_rad_s(s.speed)
        self._efforts[i] = cfg.load_to_effort(s.load)

    def _port_failed(self, e: DxlPortError) -> BackendError:
        now = time.monotonic()
        if self._port_lost is None:
            self._lost_at = now
            self._backoff = 0.1
            self._event(DIAG_ERROR, f"{e}: torque state unknown until it is back; "
                                    "reconnecting with a backoff")
        self._port_lost = str(e)
        self._next_reconnect = now + self._backoff
        self.bus.close()
        return BackendError(f"{e}; reconnecting")

    def _check_port(self) -> None:
        """Raise BackendError while the port is away; reconnect when the backoff allows."""
        if not self._opened:
            raise BackendError("the dynamixel backend is not configured (open() first)")
        if self._port_lost is None:
            return
        now = time.monotonic()
        if now >= self._next_reconnect:
            self._reconnect_attempts += 1
            try:
                self._configure(initial=False)
            except BackendError as e:
                self.bus.close()
                self._backoff = min(self._backoff * 2.0, self.reconnect_max_backoff)
                self._next_reconnect = time.monotonic() + self._backoff
                self._port_lost = f"reconnect failed: {e}"
            else:
                self._port_lost = None
                self._reconnects += 1
                self._event(DIAG_OK, f"port {self.port} back after {now - self._lost_at:.1f} s "
                                     f"({self._reconnect_attempts} attempts so far); servos "
                                     "verified, holding their present positions")
                try:
                    self._restore(self.servos)
                except DxlPortError as e:
                    raise self._port_failed(e) from None
                return
        raise BackendError(f"port {self.port} lost ({self._port_lost}); next reconnect "
                           f"attempt in {max(0.0, self._next_reconnect - now):.1f} s")

    def _restore(self, servos: list[_Servo]) -> None:
        """After a servo (or the port) came back, and at activation: goal = present, the
        torque as it was. Each exchange is tried ``read_retries`` + 1 times, as the loop
        re-reads a damaged reply: one lost status packet does not drop a servo (it did, at
        activation, in a streamed bench run whose emulator was starved for a moment)."""
        tries = self.read_retries + 1
        for s in servos:
            if not s.in_loop:
                continue
            try:
                st = self._retry(lambda: self.bus.read(s.cfg.id, READ_ADDR, READ_LEN), tries)
            except (DxlTimeout, DxlCorrupt) as e:
                self._drop(s, time.monotonic(), f"did not answer after coming back: {e}")
                continue
            self._decode(s, st)
            data = s.position.to_bytes(2, "little") + s.cfg.speed_units(
                s.cfg.max_velocity).to_bytes(2, "little")
            try:  # both writes set a value: sending one again is harmless
                self._retry(lambda: self._write_one(s, ct.ADDR_GOAL_POSITION, data), tries)
                s.goal = s.position
                if self._torque_on:
                    self._retry(lambda: self._write_one(s, ct.ADDR_TORQUE_ENABLE, b"\x01"),
                                tries)
            except (DxlTimeout, DxlCorrupt) as e:
                self._drop(s, time.monotonic(), f"did not take its goal after coming back: {e}")
                continue
            self._resync[s.index] = True

    # --- the loop ---------------------------------------------------------------------------
    def read(self) -> JointReading:
        with self._lock:
            self._check_port()
            try:
                return self._read_cycle()
            except DxlPortError as e:
                raise self._port_failed(e) from None

    def _read_one(self, s: _Servo, first: Status | DxlError | None = None,
                  overlap=None) -> Status | DxlError:
        """READ of one servo, re-read on damage (``read_retries``). ``first``: the result of
        an earlier attempt (the bulk read's) if there was one. ``overlap``: called while the
        first request is on the bus."""
        result = first
        tries = self.read_retries + 1 if first is None else self.read_retries
        if isinstance(first, DxlCorrupt):
            s.corrupt += 1
        for _ in range(tries):
            if result is not None:
                s.retries += 1
            deadline = self.bus.request(self._read_pkt[s.index], READ_LEN)
            if overlap is not None:
                overlap()
                overlap = None
            result = self.bus.response(s.cfg.id, READ_LEN, deadline)
            if not isinstance(result, DxlCorrupt):
                return result
            s.corrupt += 1
        return result

    def _read_cycle(self) -> JointReading:
        t0 = time.monotonic()
        self._reprobe(t0)
        looped = [s for s in self.servos if s.in_loop]
        bulk = [s for s in looped if s.cfg.model.supports_bulk_read]
        if len(bulk) < 2:
            bulk = []  # one MX: a READ costs the same
        results: dict[int, Status | DxlError] = {}
        undecoded: list[_Servo] = []
        fresh = np.zeros(len(self.servos), dtype=bool)

        def decode_pending():
            # runs while the next instruction and its reply are on the wire
            while undecoded:
                s = undecoded.pop()
                self._decode(s, results[s.cfg.id])
                fresh[s.index] = True

        def read_singly(items):
            for s, first in items:
                r = self._read_one(s, first, decode_pending)
                results[s.cfg.id] = r
                if isinstance(r, Status):
                    undecoded.append(s)

        # The single READs (AX-12A) first, the MX-28s' BULK_READ last: a SYNC_WRITE sent
        # just before this cycle then shares its FTDI latency-timer period with a short
        # READ (0.43 + 0.24 ms at 1 Mbps) rather than with the bulk read (0.43 + 0.45 ms),
        # so each of the cycle's transactions fits one 1 ms period (bench_bus doc).
        read_singly([(s, None) for s in looped if s not in bulk])
        later: list[tuple[_Servo, Status | DxlError | None]] = []
        if bulk:
            requests = [(s.cfg.id, READ_ADDR, READ_LEN) for s in bulk]
            deadline = self.bus.bulk_request(requests)
            decode_pending()
            got = self.bus.bulk_response(requests, deadline)
            silenced = False
            for s in bulk:
                r = got[s.cfg.id]
                if isinstance(r, Status):
                    results[s.cfg.id] = r
                    undecoded.append(s)
                elif isinstance(r, DxlCorrupt):
                    later.append((s, r))  # re-read singly
                elif silenced:
                    later.append((s, None))  # silenced by the one before: read singly
                else:
                    results[s.cfg.id] = r  # its own silence
                    silenced = True
        read_singly(later)
        decode_pending()
        t1 = time.monotonic()
        for s in looped:
            r = results[s.cfg.id]
            if isinstance(r, Status):
                continue
            s.misses += 1
            if isinstance(r, DxlTimeout):
                s.timeouts += 1
            if s.misses >= self.drop_after:
                self._drop(s, t1, f"no valid reply in {s.misses} cycles (last: {r})")
        if self._last_cycle_end is not None:
            period = t1 - self._last_cycle_end
            self._cycle_period = period if self._cycle_period is None else (
                0.9 * self._cycle_period + 0.1 * period)
        self._last_cycle_end = t1
        self._cycle_times.append(t1 - t0)
        if len(self._cycle_times) > 100:
            del self._cycle_times[:-50]
        return JointReading(self._positions.copy(), self._velocities.copy(),
                            self._efforts.copy(), stamp=(t0 + t1) / 2.0, fresh=fresh)

    def _reprobe(self, now: float) -> None:
        """PING one dropped servo whose probe time has come; restore it if it answers."""
        due = [s for s in self.servos if not s.in_loop and now >= s.next_probe]
        if not due:
            return
        s = min(due, key=lambda x: x.next_probe)
        s.next_probe = now + self.reprobe_period
        dropped_at = s.dropped_at
        try:
            self.bus.ping(s.cfg.id)
        except (DxlTimeout, DxlCorrupt):
            return
        try:
            self._verify(s)
        except (_Missing, DxlTimeout, DxlCorrupt) as e:
            self._drop(s, now, str(e))
            return
        except BackendError as e:  # it answers, but is not the servo of the table
            self._drop(s, now, f"came back wrong: {e}")
            return
        self._restore([s])
        if s.in_loop:
            text = f"back in the loop after {now - (dropped_at or now):.1f} s"
            s.notes.append(text)
            self._event(DIAG_OK, f"servo {s.label} {text}, holding its present position")

    def write(self, positions) -> None:
        q = self._fast_goal(positions)
        if q is None:
            q = self.check_goal(positions).tolist()  # raises with the reason
        with self._lock:
            self._check_port()
            if not self._torque_on:
                raise BackendError("torque is off; enable it before writing goals")
            params = bytearray((ct.ADDR_GOAL_POSITION, 4))
            for s, (dxl_id, centre, direction, zero, inv_rpt, top) in zip(self.servos,
                                                                          self._tick_conv):
                if not s.in_loop or self._resync[s.index]:
                    # a servo that came back keeps goal = present (set by _restore) until
                    # the driver has taken the resync and holds it there: a goal computed
                    # before that (e.g. a reconnect inside this call) would be stale
                    continue
                goal = round(centre + (direction * q[s.index] + zero) * inv_rpt)
                if not 0 <= goal <= top:  # cannot happen inside the table's limits
                    raise BackendError(f"{s.label}: goal tick {goal} outside 0..{top}")
                params.append(dxl_id)
                params += goal.to_bytes(2, "little")
                params += self._speed_bytes[s.index]
                s.goal = goal
            if len(params) == 2:
                return
            try:
                self.bus.send(build_packet(ct.BROADCAST_ID, ct.INST_SYNC_WRITE, params))
            except DxlPortError as e:
                raise self._port_failed(e) from None

    def _fast_goal(self, positions) -> list[float] | None:
        """The goal as Python floats if it is plainly valid (right length, every value
        within its limits; a NaN fails the comparisons), else None (check_goal tells why).
        The control loop's path: numpy's checks cost more than the bus write on a slow CPU."""
        try:
            q = [float(x) for x in positions]
        except (TypeError, ValueError):
            return None
        if len(q) != len(self._lower_list):
            return None
        for x, lo, hi in zip(q, self._lower_list, self._upper_list):
            if not lo <= x <= hi:
                return None
        return q

    def torque(self, enable: bool) -> None:
        with self._lock:
            if enable:
                self._check_port()
                try:
                    self._torque_on = True
                    self._restore(self.servos)
                except DxlPortError as e:
                    raise self._port_failed(e) from None
                self._resync[:] = False  # the driver reads the present positions itself
                return
            self._torque_on = False
            if not self._opened or self._port_lost is not None or not self.bus.is_open:
                raise BackendError(f"torque off not sent: port {self.port} is not open")
            failed = []
            try:
                self.bus.write(ct.BROADCAST_ID, ct.ADDR_TORQUE_ENABLE, b"\x00")
                for s in self.servos:
                    if not s.in_loop:
                        failed.append(f"ID {s.cfg.id} (not answering; broadcast only)")
                        continue
                    try:
                        self._write_one(s, ct.ADDR_TORQUE_ENABLE, b"\x00")
                    except DxlError as e:
                        failed.append(f"ID {s.cfg.id} ({e})")
            except DxlPortError as e:
                raise self._port_failed(e) from None
            if failed:
                raise BackendError("torque off not confirmed by " + ", ".join(failed))

    # --- hooks ------------------------------------------------------------------------------
    def take_resync(self) -> np.ndarray | None:
        with self._lock:
            if not self._resync.any():
                return None
            mask = self._resync.copy()
            self._resync[:] = False
            return mask

    def take_events(self) -> list[tuple[int, str]]:
        with self._lock:
            out, self._events = self._events, []
            return out

    def rearm(self) -> tuple[bool, str]:
        """Write the torque limit back to every servo that shut itself down."""
        with self._lock:
            try:
                self._check_port()
            except BackendError as e:
                return False, str(e)
            tripped = [s for s in self.servos
                       if s.in_loop and (s.shutdown or s.torque_limit == 0)]
            if not tripped:
                return True, "no servo is shut down; nothing to re-arm"
            done, failed = [], []
            try:
                for s in tripped:
                    try:
                        st = self.bus.read(s.cfg.id, READ_ADDR, READ_LEN)
                        self._decode(s, st)
                        data = s.position.to_bytes(2, "little")
                        self._write_one(s, ct.ADDR_GOAL_POSITION, data)
                        s.goal = s.position
                        self._write_one(s, ct.ADDR_TORQUE_LIMIT,
                                        s.max_torque.to_bytes(2, "little"))
                        st = self.bus.read(s.cfg.id, READ_ADDR, READ_LEN)
                        self._decode(s, st)
                    except (DxlTimeout, DxlCorrupt) as e:
                        failed.append(f"{s.label}: {e}")
                        continue
                    if s.torque_limit == 0:
                        s.shutdown = True
                        failed.append(f"{s.label} shut down again at once "
                                      f"({ct.describe_error(s.error) or 'torque limit 0'}): "
                                      "remove the cause first")
                    else:
                        s.shutdown = False
                        s.rearms += 1
                        self._resync[s.index] = True
                        done.append(s.label)
            except DxlPortError as e:
                raise self._port_failed(e) from None
            parts = []
            if done:
                parts.append(f"re-armed {', '.join(done)} (torque limit written back; "
                             "holding the present position)")
            if failed:
                parts.append("failed: " + "; ".join(failed))
            return not failed, ". ".join(parts)

    def set_attachment(self, engage: bool) -> tuple[bool, str]:
        if not self.attachment_port:
            return False, ("no attachment board: the parameter attachment_port is empty "
                           "(set it to the board's serial port, e.g. /dev/ttyACM0)")
        from requbis_ros.attachment_client import AttachmentClient, AttachmentError

        with self._attachment_lock:
            try:
                if self._attachment is None:
                    factory = self._attachment_factory or AttachmentClient
                    self._attachment = factory(self.attachment_port,
                                               move_timeout=self.attachment_timeout)
                if not self._attachment.is_open:
                    self._attachment.open()
                st = self._attachment.set_engaged(engage)
            except AttachmentError as e:
                self._attachment_state = f"error: {e}"
                return False, str(e)
            self._attachment_state = "deployed" if engage else "retracted"
            return True, (f"rack {self._attachment_state} on {self.attachment_port}: "
                          f"{st.describe()}")

    def attached(self) -> bool | None:
        """The rack's last known state on the board: deployed = attached (the board cannot
        see the other snake); None before the first set_attachment or after an error."""
        return {"deployed": True, "retracted": False}.get(self._attachment_state)

    # --- diagnostics ------------------------------------------------------------------------
    def diagnostics(self) -> list[DiagStatus]:
        with self._lock:
            return [self._bus_status()] + [self._servo_status(s) for s in self.servos]

    def _bus_status(self) -> DiagStatus:
        now = time.monotonic()
        values = {"port": self.port, "baud_rate": self.baud_rate,
                  "latency_timer_ms": self.bus.latency_timer_ms,
                  "connected": self._port_lost is None and self._opened,
                  "torque": "on" if self._torque_on else "off",
                  "servos_in_loop": sum(s.in_loop for s in self.servos),
                  "reconnects": self._reconnects,
                  "reconnect_attempts": self._reconnect_attempts}
        if self._cycle_period:
            values["loop_hz"] = round(1.0 / self._cycle_period, 1)
        if self._cycle_times:
            values["read_ms"] = round(1e3 * float(np.median(self._cycle_times)), 2)
        values.update({f"bus_{k}": v for k, v in self.bus.stats.items()})
        if self.attachment_port:
            values["attachment_port"] = self.attachment_port
            values["attachment"] = self._attachment_state
        if not self._opened:
            level, msg = DIAG_STALE, "not configured"
        elif self._port_lost is not None:
            level = DIAG_ERROR
            msg = (f"port lost {now - self._lost_at:.1f} s ago ({self._port_lost}); next "
                   f"reconnect in {max(0.0, self._next_reconnect - now):.1f} s")
        else:
            out = [s.cfg.id for s in self.servos if not s.in_loop]
            level = DIAG_WARN if out else DIAG_OK
            msg = f"{len(self.servos) - len(out)}/{len(self.servos)} servos in the loop" + (
                f", IDs {out} dropped" if out else "")
        return DiagStatus(level, "bus", msg, f"dynamixel:{self.port}", values)

    def _servo_status(self, s: _Servo) -> DiagStatus:
        now = time.monotonic()
        cfg = s.cfg
        v: dict = {"id": cfg.id, "model": cfg.model_name, "joint": cfg.joint,
                   "in_loop": s.in_loop, "shutdown": s.shutdown,
                   "error_bits": f"0x{s.error:02X}",
                   "error": ct.describe_error(s.error) or "none",
                   "errors_seen": ct.describe_error(s.errors_seen) or "none",
                   "timeouts": s.timeouts, "corrupt_replies": s.corrupt, "retries": s.retries,
                   "missed_in_a_row": s.misses, "drops": s.drops, "rearms": s.rearms}
        if s.voltage is not None:
            v["voltage_V"] = s.voltage
            v["voltage_limits_V"] = f"{s.min_voltage:.1f}..{s.max_voltage:.1f}"
        if s.temperature is not None:
            v["temperature_C"] = s.temperature
            v["temperature_limit_C"] = s.temperature_limit
        if s.position is not None:
            v["load_percent"] = cfg.load_percent(s.load)
            v["position_ticks"] = s.position
            v["position_rad"] = round(cfg.to_rad(s.position), 4)
        if s.goal is not None:
            v["goal_ticks"] = s.goal
        if s.torque_limit is not None:
            v["torque_limit"] = s.torque_limit
        if s.last_reply is not None:
            v["last_reply_age_s"] = round(now - s.last_reply, 3)
        if s.notes:
            v["notes"] = "; ".join(s.notes)
        problems: list[tuple[int, str]] = []
        if not self._opened:
            problems.append((DIAG_STALE, "not configured"))
        elif self._port_lost is not None:
            problems.append((DIAG_STALE, "port lost: no data"))
        if not s.in_loop:
            since = now - (s.dropped_at or now)
            problems.append((DIAG_ERROR, f"not answering for {since:.1f} s: dropped from "
                                         f"the loop, re-probed every {self.reprobe_period:g} s"))
        elif s.misses:
            problems.append((DIAG_WARN, f"no valid reply in the last {s.misses} cycle(s)"))
        if s.shutdown:
            why = ct.describe_error(s.error & SHUTDOWN_BITS) or "shutdown"
            problems.append((DIAG_ERROR, f"{why} shutdown: torque limit 0, the servo is limp; "
                                         "remove the cause, then call the rearm service"))
        if s.error & ct.ERR_OVERHEATING and not s.shutdown:
            problems.append((DIAG_ERROR, "overheating"))
        if s.error & ct.ERR_OVERLOAD and not s.shutdown:
            problems.append((DIAG_ERROR, "overload"))
        if s.voltage is not None and (s.error & ct.ERR_VOLTAGE or not (
                s.min_voltage <= s.voltage <= s.max_voltage)):
            problems.append((DIAG_WARN, f"input voltage {s.voltage:.1f} V outside "
                                        f"{s.min_voltage:.1f}..{s.max_voltage:.1f} V"))
        if (s.temperature is not None and not s.error & ct.ERR_OVERHEATING
                and s.temperature >= s.temperature_limit - TEMPERATURE_WARN_MARGIN):
            problems.append((DIAG_WARN, f"temperature {s.temperature} C near the limit "
                                        f"{s.temperature_limit} C"))
        other = s.error & (ct.ERR_ANGLE_LIMIT | ct.ERR_RANGE | ct.ERR_CHECKSUM
                           | ct.ERR_INSTRUCTION)
        if other:
            problems.append((DIAG_WARN, f"error bits {ct.describe_error(other)}"))
        if problems:
            level = max(p[0] for p in problems)
            msg = "; ".join(p[1] for p in problems)
        else:
            level, msg = DIAG_OK, "ok"
        if (s.corrupt or s.timeouts) and level == DIAG_OK:
            msg = f"ok ({s.corrupt} damaged and {s.timeouts} missed replies so far)"
        return DiagStatus(level, f"servo {cfg.id} {cfg.joint}", msg,
                          f"dynamixel:{self.port}:{cfg.id}", v)


class _Missing(Exception):
    """A servo that does not answer during configure / re-probe."""


def from_options(joint_names, lower, upper, **options) -> DynamixelBackend:
    """The backend from the driver's parameters (see the driver node's docstring).

    Options: ``snake`` (section of the servo table), ``servos`` (table file, "" = the
    package's config/servos.yaml), ``port``, ``baud_rate``, ``latency_timer`` (ms),
    ``return_delay_time``, ``status_return_level``, ``set_servo_settings``,
    ``ping_retries``, ``read_retries``, ``drop_after``, ``reprobe_period`` (s),
    ``reconnect_max_backoff`` (s), ``busy_wait`` (us, see :class:`DxlBus`),
    ``attachment_port``, ``attachment_timeout`` (s).
    """
    from requbis_ros.backends.servo_table import default_table_path
    from requbis_ros.core import model

    port = str(options.get("port", "") or "")
    if not port:
        raise BackendError("backend 'dynamixel' needs a port (parameter port, e.g. "
                           "/dev/ttyUSB0)")
    snake = str(options.get("snake", "snake_a"))
    path = str(options.get("servos", "") or "") or str(default_table_path())
    try:
        table = ServoTable.from_file(Path(path), snake, joint_names, lower, upper,
                                     model.velocity_limits(), model.effort_limits())
    except TableError as e:
        raise BackendError(str(e)) from None

    def num(name, default, kind=float):
        value = options.get(name, default)
        try:
            out = kind(value)
        except (TypeError, ValueError):
            raise BackendError(f"parameter {name} must be a number, got {value!r}") from None
        if isinstance(out, float) and not math.isfinite(out):
            raise BackendError(f"parameter {name} must be finite, got {value!r}")
        return out

    return DynamixelBackend(
        joint_names, lower, upper, table, port=port,
        baud_rate=num("baud_rate", 1_000_000, int),
        latency_timer=num("latency_timer", 16.0),
        return_delay_time=num("return_delay_time", 0, int),
        status_return_level=num("status_return_level", 2, int),
        set_servo_settings=bool(options.get("set_servo_settings", True)),
        ping_retries=num("ping_retries", 3, int),
        read_retries=num("read_retries", 1, int),
        drop_after=num("drop_after", 3, int),
        reprobe_period=num("reprobe_period", 1.0),
        reconnect_max_backoff=num("reconnect_max_backoff", 2.0),
        busy_wait=num("busy_wait", 0.0),
        attachment_port=str(options.get("attachment_port", "") or ""),
        attachment_timeout=num("attachment_timeout", ATTACHMENT_TIMEOUT),
    )
