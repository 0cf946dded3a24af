"""Virtual Dynamixel bus: a Protocol 1.0 AX-12A / MX-28 emulator on a pseudo-terminal.

A client (dynamixel-sdk's ``PortHandler``, pyserial, the ReQuBiS driver) opens the pty's
slave path, or a stable symlink to it, as its serial port and talks Protocol 1.0 to
emulated servos as it would to the real chain, without hardware.

What is emulated
----------------
* Packets: strict parsing of ``0xFF 0xFF ID LEN INSTR PARAMS CHECKSUM`` (resync on the
  header, a third 0xFF is skipped, LEN < 2 is dropped, an incomplete packet is discarded
  after ``packet_timeout`` without new bytes), broadcast ID 0xFE.
* Instructions: PING, READ, WRITE, REG_WRITE, ACTION, RESET (factory reset: ID back to 1,
  baud back to the factory value, as the real servo), SYNC_WRITE (both models), BULK_READ
  (MX only; the AX ignores it). Bulk read answers follow the Protocol 1.0 rule: the first
  listed servo answers after its return delay, each next one after the previous one's
  status packet; a servo that does not answer (AX-12A, silent, absent, status return level
  0) breaks the chain and the servos listed after it stay silent too, as on a real bus.
* Status packets honour the status return level (addr 16: PING is always answered, READ
  from level 1, everything from level 2; broadcast instructions never, except a broadcast
  PING when exactly one servo is reachable) and the return delay time (addr 5, 2 us a unit).
* Error byte: instruction (0x40) for an unknown instruction, malformed parameters, ACTION
  without REG_WRITE or SYNC_WRITE/BULK_READ sent to a single ID; checksum (0x10) for a bad
  checksum (``checksum_error_reply``, default True: the addressed servo answers with 0x10,
  with the status return level applied to the instruction byte as received; False: the
  packet is dropped silently); range (0x08) for a write out of an item's range, to a
  read-only or reserved address, to EEPROM while Lock (47) is 1, or a READ past the end of
  the table (the missing bytes read 0); angle limit (0x02) for a goal outside CW..CCW
  (the goal is not applied); overload (0x20), overheating (0x04, temperature above
  addr 11) and input voltage (0x01, outside addr 12..13) while the injected condition
  lasts. Instruction-related bits are reported in the reply to that instruction only.
* Shutdown: when an error bit that is set in the shutdown mask (addr 18, default 0x24)
  occurs, the servo sets Torque Limit (34) to 0 and its output drops to 0 % (Torque Enable
  keeps its value, as the e-manual describes); the bits stay latched in every status
  packet until Torque Limit is written non-zero again. If the cause is still there, the
  servo trips again at once.
* Motion: present position moves toward the goal at the moving speed (addr 32, 0.111 rpm
  AX / 0.114 rpm MX, 0 = the no-load speed 59 / 55 rpm, capped at the no-load speed) while
  Torque Enable is 1 and Torque Limit > 0 (and an injected external load does not exceed
  the torque limit); present speed and moving follow, present load is the injected
  external load (or full load while an overload is injected). Wheel mode (both angle
  limits 0) turns at the moving speed (bit 10 = CW). Time-based integration at every
  access on a monotonic clock (injectable, e.g. :class:`ManualClock`), no busy loop.
  Multi-turn mode of the MX, compliance and PID are not modelled.
* Baud: a servo only hears the bus if its baud register (addr 4) matches the bus rate
  within 3 %: an MX-28 left at its factory 34 (57600) is silent at 1 Mbps. The default
  servo set has every baud register at 1 (1 Mbps); ``mx_factory_baud=True`` keeps 34.
* Wire timing (``wire_timing=True``): the instruction occupies the bus for its bytes'
  time (10 bits a byte) after the previous traffic, the servo executes it at its last
  byte, answers after its return delay, each status packet takes its bytes' time, and the
  host receives the replies by the USB adapter's latency model (``usb_latency_model``):

  - ``timer`` (the default): an FTDI chip (FT232R, FT232H, ...) sends its receive
    buffer to the host when its latency timer expires, and "every time data is sent back
    to the PC the timer is reset" (FTDI AN232B-04, "Small amounts of data"); an idle chip
    sends its two status bytes at every expiry, so the sends fall on a free-running grid
    of period ``usb_latency``. A reply is delivered at the first grid tick after its last
    byte: 0 .. ``usb_latency`` after it, never earlier. The replies of one instruction
    (a BULK_READ's) are written together at the tick after the last one's end; the chip
    would send bytes complete before an earlier tick at that tick, which gives the host
    part of what it waits for sooner, never all of it. (A buffer of 62+ bytes would be
    sent at once; replies here are at most 32 bytes, so that case is not modelled.)
  - ``fixed``: always ``usb_latency`` after the last byte, the worst case of ``timer``.

  The host-to-device direction adds no modelled latency: the emulator's own wake-up after
  the host's write (some 50..100 us on a VM) stands in for the USB OUT transfer. A
  broadcast SYNC_WRITE (never answered) is executed at its last byte on the wire or, if
  the next instruction is read before that, just before it: the emulator goes back to
  reading at once, so the next instruction's arrival time is not delayed by the Python
  cost of executing the SYNC_WRITE (that instruction still starts on the wire only after
  the SYNC_WRITE's bytes).
  Sub-millisecond waits are perf_counter busy-waits, with the thread's timer slack at
  1 us. Without wire timing only the return delay is applied.

Faults (Python API of :class:`VirtualBus`, and the JSON-lines control socket of the
executable, see :meth:`VirtualBus.command`): silent servo, corrupt replies (the next N
or a rate), overload, overheat, temperature, voltage, external load, power cycle, and
unplug / replug of the whole adapter (the pty master is closed, so the client's port
fails with ``OSError`` / ``termios.error`` / ``SerialException``; replug opens a new pty
and re-points the symlink).

The executable (console script ``virtual_bus``; also ``python -m requbis_sim.virtual_bus``)::

    virtual_bus [--snake snake_a|snake_b|both] [--link /tmp/ttyREQUBIS_A]
                [--control /tmp/requbis_vbus.sock] [--baudrate 1000000]
                [--wire-timing] [--usb-latency-ms 1.0] [--usb-latency-model timer|fixed]
                [--return-delay 250]
                [--servos 1:mx,2:ax,...] [--config config/virtual_bus.yaml] [-v]
    virtual_bus --control /tmp/requbis_vbus.sock --send '{"cmd": "unplug"}'

In-process users running the SDK client in another thread of the same interpreter
should lower ``sys.setswitchinterval`` (e.g. 1e-4): the SDK busy-polls the port holding
the GIL, which otherwise delays the emulator thread by up to 5 ms a packet.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import random
import select
import signal
import socket
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass

from requbis_ros.backends import dxl_protocol as ct
from requbis_ros.backends.dxl_protocol import checksum, status_packet
from requbis_sim.pty_port import close_fds, open_raw_pty, point_link, remove_link

BITS_PER_BYTE = 10  # start + 8 data + stop
CORRUPT_MODES = ("checksum", "bitflip", "truncate", "noise", "drop")
LATENCY_MODELS = ("timer", "fixed")


def _check_latency_model(name: str) -> str:
    if name not in LATENCY_MODELS:
        raise ValueError(f"usb_latency_model must be one of {LATENCY_MODELS}, not {name!r}")
    return name


# --- packets -----------------------------------------------------------------------------


@dataclass
class Packet:
    dxl_id: int
    instruction: int
    params: bytes
    checksum_ok: bool
    raw: bytes


class PacketParser:
    """Incremental strict parser of instruction packets."""

    def __init__(self) -> None:
        self.buf = bytearray()
        self.discarded = 0  # bytes thrown away while resyncing

    def reset(self) -> None:
        self.discarded += len(self.buf)
        self.buf.clear()

    @property
    def pending(self) -> bool:
        return bool(self.buf)

    def feed(self, data: bytes) -> list[Packet]:
        self.buf.extend(data)
        out = []
        buf = self.buf
        while True:
            # find the header
            while buf and not (len(buf) >= 2 and buf[0] == 0xFF and buf[1] == 0xFF):
                if len(buf) == 1 and buf[0] == 0xFF:
                    break  # maybe the first half of a header
                del buf[0]
                self.discarded += 1
            if len(buf) < 4:
                break
            if buf[2] == 0xFF:  # 0xFF 0xFF 0xFF: the first one was noise
                del buf[0]
                self.discarded += 1
                continue
            length = buf[3]
            if length < 2:
                del buf[0]
                self.discarded += 1
                continue
            total = length + 4
            if len(buf) < total:
                break
            raw = bytes(buf[:total])
            del buf[:total]
            ok = raw[-1] == checksum(raw[2:-1])
            out.append(Packet(raw[2], raw[4], raw[5:-1], ok, raw))
        return out


# --- clocks and waits ----------------------------------------------------------------------


class ManualClock:
    """A clock that moves only when told to (deterministic motion tests)."""

    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt


SPIN_MARGIN = 0.0002  # s: sleep until this close to a deadline, then busy-wait


def wait_until(deadline: float, stop: threading.Event | None = None,
               spin: float = SPIN_MARGIN) -> None:
    """Wait until ``time.perf_counter() >= deadline``: sleep while far, then busy-wait.

    ``time.sleep`` overshoots by about 50..100 us on Linux (timer slack), so the last
    ``spin`` seconds are a perf_counter busy-wait.
    """
    while True:
        remaining = deadline - time.perf_counter()
        if remaining <= 0 or (stop is not None and stop.is_set()):
            return
        if remaining > spin:
            time.sleep(remaining - spin)


# --- one servo ---------------------------------------------------------------------------


class VirtualServo:
    """One emulated servo: its control table, physics and injected conditions."""

    AMBIENT_C = 30.0

    def __init__(self, dxl_id: int, model: ct.ModelSpec | str | int, *,
                 clock=time.monotonic, init: dict | None = None,
                 position: float | None = None, goal_enables_torque: bool = False) -> None:
        self.model = model if isinstance(model, ct.ModelSpec) else ct.model_by_name(model)
        self.clock = clock
        self.goal_enables_torque = goal_enables_torque
        self.table = self.model.defaults()
        self._has_tick = self.model.has("realtime_tick")
        self._put("id", dxl_id)
        self._pos = float(self.model.centre if position is None else position)
        # physical conditions and faults (not in the control table)
        self.voltage = 12.0  # V
        self.temperature = self.AMBIENT_C  # C
        self.external_load = 0  # signed, 0.1 % of max torque, + = CCW
        self.overload = False
        self.silent = False  # neither hears nor answers
        self.mute = False  # hears and executes, never answers (broken TX line)
        # initial values {name or address: raw}: EEPROM before power-up, RAM after it
        init = dict(init or {})
        ram = {k: v for k, v in init.items() if self._item(k).area == "RAM"}
        for key, value in init.items():
            if key not in ram:
                self.poke(key, value)
        self.power_on()
        for key, value in ram.items():
            self.poke(key, value)
        self._refresh(0.0, False)

    # raw table access ------------------------------------------------------------------
    def _put(self, name: str, value: int) -> None:
        it = self.model.item(name)
        self.table[it.address:it.address + it.size] = (value & it.max_raw).to_bytes(
            it.size, "little")

    def get(self, name: str) -> int:
        """Raw value of an item (no physics update: see :meth:`value`)."""
        it = self.model.item(name)
        return int.from_bytes(self.table[it.address:it.address + it.size], "little")

    def value(self, name: str) -> int:
        """Raw value of an item after bringing the physics up to date."""
        self.update()
        return self.get(name)

    def _item(self, key: str | int) -> ct.Item:
        it = self.model.item_at(key) if isinstance(key, int) else self.model.item(key)
        if it is None:
            raise KeyError(f"{self.model.name} has no item at address {key}")
        return it

    def poke(self, key: str | int, value: int) -> None:
        """Set an item directly (no validation, no side effects): for setup and tests."""
        it = self._item(key)
        self._put(it.name, value)
        if it.name == "present_position":
            self._pos = float(value)

    @property
    def id(self) -> int:
        return self.table[ct.ADDR_ID]

    @property
    def position(self) -> float:
        """Exact (float) position in raw steps, after an update."""
        self.update()
        return self._pos

    def set_position(self, raw: float, goal_too: bool = True) -> None:
        """Teleport the horn (e.g. a start pose); the goal follows unless told not to."""
        self.update()
        self._pos = float(min(max(raw, 0), self.model.position_max))
        if goal_too:
            self._put("goal_position", round(self._pos))
        self._refresh(0.0, False)

    # power -----------------------------------------------------------------------------
    def power_on(self) -> None:
        """RAM to its power-up values, as after switching the servo on (EEPROM kept)."""
        eeprom_end = ct.ADDR_TORQUE_ENABLE
        defaults = self.model.defaults()
        self.table[eeprom_end:] = defaults[eeprom_end:]
        self._put("torque_limit", self.get("max_torque"))
        self._put("goal_position", round(self._pos))
        self._pending: tuple[int, bytes] | None = None
        self._latched = 0
        self._t = self.clock()
        self._t_power = self._t
        self._refresh(0.0, False)

    def factory_reset(self) -> None:
        """The RESET instruction: the whole table to factory values (ID 1, factory baud)."""
        self.table[:] = self.model.defaults()
        self.power_on()

    # modes -----------------------------------------------------------------------------
    @property
    def wheel_mode(self) -> bool:
        return self.get("cw_angle_limit") == 0 and self.get("ccw_angle_limit") == 0

    def _active(self) -> bool:
        limit = self.get("torque_limit")
        return (self.get("torque_enable") == 1 and limit > 0
                and abs(self.external_load) <= limit)

    def _speed_rpm(self, register: int) -> float:
        m = self.model
        if register == 0:
            return m.no_load_speed_rpm
        return min(register * m.speed_unit_rpm, m.no_load_speed_rpm)

    # physics ---------------------------------------------------------------------------
    def update(self, now: float | None = None) -> None:
        """Integrate the motion up to ``now`` and refresh the present-value registers."""
        now = self.clock() if now is None else now
        dt = max(0.0, now - self._t)
        self._t = max(self._t, now)
        m = self.model
        speed_steps = 0.0
        direction_cw = False
        if self._active():
            if self.wheel_mode:
                reg = self.get("moving_speed")
                magnitude = reg & 0x3FF
                if magnitude:
                    direction_cw = bool(reg & ct.DIRECTION_BIT)
                    speed_steps = m.steps_per_second(self._speed_rpm(magnitude))
                    step = speed_steps * dt * (-1.0 if direction_cw else 1.0)
                    self._pos = (self._pos + step) % m.position_resolution
            else:
                goal = float(self.get("goal_position"))
                if self._pos != goal:
                    speed_steps = m.steps_per_second(self._speed_rpm(self.get("moving_speed")))
                    direction_cw = goal < self._pos
                    step = speed_steps * dt
                    if abs(goal - self._pos) <= step:
                        self._pos = goal  # arrived during this interval
                        speed_steps = 0.0
                    else:
                        self._pos += -step if direction_cw else step
        self._refresh(speed_steps, direction_cw)
        self._check_shutdown(0)

    def _refresh(self, speed_steps: float, direction_cw: bool) -> None:
        m = self.model
        self._put("present_position", min(max(round(self._pos), 0), m.position_max))
        if speed_steps > 0:
            rpm = speed_steps * m.position_range_deg / (6.0 * m.position_resolution)
            reg = min(round(rpm / m.speed_unit_rpm), 1023) | (
                ct.DIRECTION_BIT if direction_cw else 0)
            self._put("present_speed", reg)
            self._put("moving", 1)
        else:
            self._put("present_speed", 0)
            self._put("moving", 0)
        if self.overload:
            load = 1023 | (ct.DIRECTION_BIT if self.external_load < 0 else 0)
        elif self.get("torque_enable"):
            mag = min(abs(int(self.external_load)), 1023)
            load = mag | (ct.DIRECTION_BIT if self.external_load < 0 else 0)
        else:
            load = 0
        self._put("present_load", load)
        self._put("present_voltage", min(max(round(self.voltage * 10.0), 0), 255))
        self._put("present_temperature", min(max(round(self.temperature), 0), 255))
        if self._has_tick:
            self._put("realtime_tick", int((self._t - self._t_power) * 1000.0) % 32768)

    # errors ----------------------------------------------------------------------------
    def conditions(self) -> int:
        """Live condition bits: input voltage, overheating, overload."""
        err = 0
        v = round(self.voltage * 10.0)
        if not (self.get("min_voltage_limit") <= v <= self.get("max_voltage_limit")):
            err |= ct.ERR_VOLTAGE
        if self.temperature > self.get("temperature_limit"):
            err |= ct.ERR_OVERHEATING
        if self.overload:
            err |= ct.ERR_OVERLOAD
        return err

    def _check_shutdown(self, instruction_bits: int) -> None:
        trip = (self.conditions() | instruction_bits) & self.get("shutdown")
        if trip:
            self._latched |= trip
            if self.get("torque_limit"):
                self._put("torque_limit", 0)

    @property
    def shut_down(self) -> bool:
        """True while a shutdown is latched (torque limit forced to 0)."""
        return bool(self._latched)

    def error_byte(self, instruction_bits: int = 0) -> int:
        """The status packet error byte: instruction bits + live conditions + latched."""
        return (instruction_bits | self.conditions() | self._latched) & 0x7F

    # instructions ----------------------------------------------------------------------
    def read(self, address: int, length: int) -> tuple[bytes, int]:
        """READ: (data, error bits of the instruction)."""
        self.update()
        err = 0
        if length < 1 or length > 253:
            err |= ct.ERR_RANGE
            length = min(max(length, 0), 253)
        end = address + length
        if end > self.model.table_size:
            err |= ct.ERR_RANGE
        data = bytes(self.table[address:end]).ljust(length, b"\x00")
        return data, err

    def check_write(self, address: int, data: bytes) -> tuple[int, dict[str, int]]:
        """Validate a WRITE: (error bits, {item name: new raw value}) without applying it."""
        m = self.model
        if not data:
            return ct.ERR_INSTRUCTION, {}
        if address + len(data) > m.table_size:
            return ct.ERR_RANGE, {}
        image = bytearray(self.table)
        image[address:address + len(data)] = data
        touched: dict[str, ct.Item] = {}
        for a in range(address, address + len(data)):
            it = m.item_at(a)
            if it is None or not it.writable:
                return ct.ERR_RANGE, {}
            if it.area == "EEPROM" and self.get("lock"):
                return ct.ERR_RANGE, {}
            touched[it.name] = it
        new = {name: int.from_bytes(image[it.address:it.address + it.size], "little")
               for name, it in touched.items()}
        cw = new.get("cw_angle_limit", self.get("cw_angle_limit"))
        ccw = new.get("ccw_angle_limit", self.get("ccw_angle_limit"))
        wheel = cw == 0 and ccw == 0
        for name, raw in new.items():
            it = touched[name]
            if not it.in_range(raw):
                return ct.ERR_RANGE, {}
            if name == "moving_speed" and not wheel and raw > 1023:
                return ct.ERR_RANGE, {}
        err = 0
        if "goal_position" in new and not wheel and not (cw <= new["goal_position"] <= ccw):
            err |= ct.ERR_ANGLE_LIMIT
            del new["goal_position"]
        return err, new

    def write(self, address: int, data: bytes) -> int:
        """WRITE: apply (all or nothing, but an out-of-limit goal alone is skipped)."""
        self.update()
        err, new = self.check_write(address, bytes(data))
        self._apply(new)
        self._check_shutdown(err)
        return err

    def _apply(self, new: dict[str, int]) -> None:
        for name, raw in new.items():
            if name == "lock" and self.get("lock") == 1:
                continue  # sticky until power-off
            self._put(name, raw)
            if name == "torque_limit" and raw > 0:
                self._latched = 0  # re-arm after a shutdown
            if name == "goal_position" and self.goal_enables_torque:
                self._put("torque_enable", 1)
        if new:
            self.update()

    def reg_write(self, address: int, data: bytes) -> int:
        self.update()
        err, new = self.check_write(address, bytes(data))
        if not err & (ct.ERR_RANGE | ct.ERR_INSTRUCTION):
            self._pending = (address, bytes(data))
            self._put("registered", 1)
        return err

    def action(self) -> int:
        if self._pending is None:
            return ct.ERR_INSTRUCTION
        address, data = self._pending
        self._pending = None
        self._put("registered", 0)
        return self.write(address, data)

    def summary(self) -> dict:
        self.update()
        return {
            "id": self.id, "model": self.model.name,
            "position": self.get("present_position"), "goal": self.get("goal_position"),
            "speed": self.get("present_speed"), "moving": self.get("moving"),
            "torque_enable": self.get("torque_enable"), "torque_limit": self.get("torque_limit"),
            "error": self.error_byte(), "error_text": ct.describe_error(self.error_byte()),
            "voltage": self.voltage, "temperature": self.temperature,
            "overload": self.overload, "external_load": self.external_load,
            "silent": self.silent, "mute": self.mute,
        }


# --- the bus -----------------------------------------------------------------------------


def default_servos(snake: str = "both") -> list[tuple[int, ct.ModelSpec]]:
    """(id, model) of snake_a (1..7), snake_b (8..14) or both: MX-28 at both ends."""
    if snake == "both":
        return default_servos("snake_a") + default_servos("snake_b")
    if snake not in ct.SNAKE_IDS:
        raise ValueError(f"snake must be snake_a, snake_b or both, not {snake!r}")
    return ct.snake_models(ct.SNAKE_IDS[snake])


class VirtualBus:
    """A Protocol 1.0 bus of emulated servos behind a pseudo-terminal.

    ``servos``: list of ``(id, model)`` (model: ModelSpec, 'AX-12A', 'MX-28', 12 or 29) or
    :class:`VirtualServo`; default both snakes (IDs 1..14). ``init``: initial register
    values for every servo ({name or address: value}); by default the baud register is
    set to match ``baudrate`` (``mx_factory_baud=True`` leaves the MX at 34 = 57600).
    """

    def __init__(self, servos=None, *, baudrate: int = 1_000_000, wire_timing: bool = False,
                 usb_latency: float = 0.001, usb_latency_model: str = "timer",
                 link: str | None = None,
                 checksum_error_reply: bool = True, packet_timeout: float = 0.01,
                 clock=time.monotonic, seed: int = 0, init: dict | None = None,
                 return_delay: int | None = None, mx_factory_baud: bool = False,
                 goal_enables_torque: bool = False) -> None:
        self.baudrate = int(baudrate)
        self.wire_timing = wire_timing
        self.usb_latency = float(usb_latency)
        self.usb_latency_model = _check_latency_model(usb_latency_model)
        self._timer_origin = time.perf_counter()  # the FTDI latency timer's grid
        self.link = link
        self.checksum_error_reply = checksum_error_reply
        self.packet_timeout = packet_timeout
        self.clock = clock
        self._rng = random.Random(seed)
        self._lock = threading.RLock()
        self.servos: list[VirtualServo] = []
        base_init = dict(init or {})
        if return_delay is not None:
            base_init["return_delay_time"] = int(return_delay)
        for entry in (default_servos() if servos is None else servos):
            if isinstance(entry, VirtualServo):
                self.servos.append(entry)
                continue
            dxl_id, model = entry
            spec = model if isinstance(model, ct.ModelSpec) else ct.model_by_name(model)
            servo_init = {}
            if not (mx_factory_baud and spec is ct.MX28):
                servo_init["baud_rate"] = ct.baud_register_for(self.baudrate)
            servo_init.update(base_init)
            self.servos.append(VirtualServo(dxl_id, spec, clock=clock, init=servo_init,
                                            goal_enables_torque=goal_enables_torque))
        # reply corruption
        self._corrupt_next: list[tuple[int | None, str]] = []  # (id or None, mode)
        self.corruption_rate = 0.0
        self.corruption_mode = "bitflip"
        # pty and thread
        self._master: int | None = None
        self._slave: int | None = None
        self.slave_path: str | None = None
        self._parser = PacketParser()
        self._last_rx = 0.0
        self._bus_free = 0.0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._wake_r = self._wake_w = -1  # self-pipe, created by start()
        self._requests: deque = deque()
        self._deferred: list[tuple[Packet, float]] = []  # (reply-less packet, its wire end)
        self.timing_log: deque = deque(maxlen=10000)  # (t_rx, t_due, t_written, n_in, n_out)
        self.stats = {"packets": 0, "replies": 0, "bad_checksum": 0, "corrupted": 0,
                      "dropped_bytes": 0, "unknown_instruction": 0}
        self._control: _ControlServer | None = None

    # lifecycle ---------------------------------------------------------------------------
    def start(self) -> VirtualBus:
        """Open the pty (and the symlink) and serve from a daemon thread."""
        if self._thread is not None:
            return self
        if self._wake_r < 0:
            self._wake_r, self._wake_w = os.pipe()
        self._open_pty()
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="virtual_bus", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving, close the pty, remove the symlink and the control socket."""
        self._stop.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._control is not None:
            self._control.close()
            self._control = None
        self._close_pty()
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
        self._wake_r = self._wake_w = -1

    def __enter__(self) -> VirtualBus:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def port(self) -> str | None:
        """What a client opens: the symlink if one was asked for, else the slave path."""
        return self.link if self.link else self.slave_path

    @property
    def plugged(self) -> bool:
        return self._master is not None

    @property
    def byte_time(self) -> float:
        return BITS_PER_BYTE / self.baudrate

    def _open_pty(self) -> None:
        self._master, self._slave, self.slave_path = open_raw_pty()
        self._parser.reset()
        if self.link:
            point_link(self.link, self.slave_path)

    def _close_pty(self) -> None:
        close_fds(self._master, self._slave)
        self._master = self._slave = None
        remove_link(self.link)

    def timing_stats(self) -> dict:
        """How late the emulator wrote its replies against the modelled time (us)."""
        log = list(self.timing_log)  # one C call under the GIL: the serving thread appends
        # meanwhile, and iterating the deque itself raised "deque mutated during iteration"
        late = sorted((written - due) * 1e6 for _, due, written, _, _ in log)
        if not late:
            return {"replies": 0}
        return {"replies": len(late), "late_median_us": round(late[len(late) // 2], 1),
                "late_p99_us": round(late[min(len(late) - 1, int(0.99 * len(late)))], 1),
                "late_max_us": round(late[-1], 1)}

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    def _in_serve_thread(self, fn) -> None:
        """Run ``fn`` in the serve thread (which owns the fds) and wait for it."""
        if self._thread is None or threading.current_thread() is self._thread:
            fn()
            return
        done = threading.Event()
        self._requests.append((fn, done))
        self._wake()
        if not done.wait(timeout=5.0):
            raise TimeoutError("virtual bus thread did not answer")

    # servo access ------------------------------------------------------------------------
    @property
    def lock(self) -> threading.RLock:
        """Hold it to use :class:`VirtualServo` objects directly while the bus serves."""
        return self._lock

    def register(self, dxl_id: int, name: str) -> int:
        """A servo's register value, physics brought up to date (thread safe)."""
        with self._lock:
            return self.servo(dxl_id).value(name)

    def servo(self, dxl_id: int) -> VirtualServo:
        for s in self.servos:
            if s.id == dxl_id:
                return s
        raise KeyError(f"no servo with ID {dxl_id} on the bus")

    def _targets(self, dxl_id: int | None) -> list[VirtualServo]:
        return list(self.servos) if dxl_id is None else [self.servo(dxl_id)]

    def hears(self, s: VirtualServo) -> bool:
        """A servo receives the bus if it is not silent and its baud matches."""
        return not s.silent and ct.baud_matches(s.get("baud_rate"), self.baudrate)

    # fault injection ---------------------------------------------------------------------
    def set_silent(self, dxl_id: int, silent: bool = True, execute: bool = False) -> None:
        """Make a servo unreachable (cut cable: neither hears nor answers) or, with
        ``execute=True``, mute (it executes what it hears but never answers)."""
        with self._lock:
            s = self.servo(dxl_id)
            s.update()
            s.silent = silent and not execute
            s.mute = silent and execute

    def corrupt_next(self, count: int = 1, dxl_id: int | None = None,
                     mode: str = "checksum") -> None:
        """Corrupt the next ``count`` status packets (of ``dxl_id``, or of any servo).

        Modes: 'checksum' (wrong checksum: the SDK reports COMM_RX_CORRUPT), 'bitflip'
        (one random bit of a random byte after the header), 'truncate' (last byte lost),
        'noise' (random non-0xFF bytes before the packet; a good client resyncs), 'drop'
        (the packet is lost).
        """
        if mode not in CORRUPT_MODES:
            raise ValueError(f"mode must be one of {CORRUPT_MODES}")
        with self._lock:
            self._corrupt_next.extend([(dxl_id, mode)] * int(count))

    def set_corruption_rate(self, rate: float, mode: str = "bitflip",
                            seed: int | None = None) -> None:
        """Corrupt each status packet with probability ``rate`` (seeded: deterministic)."""
        if mode not in CORRUPT_MODES:
            raise ValueError(f"mode must be one of {CORRUPT_MODES}")
        with self._lock:
            self.corruption_rate = float(rate)
            self.corruption_mode = mode
            if seed is not None:
                self._rng.seed(seed)

    def inject_overload(self, dxl_id: int, on: bool = True) -> None:
        with self._lock:
            s = self.servo(dxl_id)
            s.update()
            s.overload = on
            s.update()

    def inject_overheat(self, dxl_id: int, on: bool = True) -> None:
        """Temperature 5 C above the servo's limit (addr 11), or back to ambient."""
        with self._lock:
            s = self.servo(dxl_id)
            s.update()
            s.temperature = s.get("temperature_limit") + 5.0 if on else s.AMBIENT_C
            s.update()

    def set_temperature(self, dxl_id: int, celsius: float) -> None:
        with self._lock:
            s = self.servo(dxl_id)
            s.update()
            s.temperature = float(celsius)
            s.update()

    def set_voltage(self, volts: float, dxl_id: int | None = None) -> None:
        """Supply voltage of one servo or (``dxl_id`` None) of all."""
        with self._lock:
            for s in self._targets(dxl_id):
                s.update()
                s.voltage = float(volts)
                s.update()

    def set_external_load(self, dxl_id: int, load: int) -> None:
        """Load on the horn, 0.1 % of max torque, + = CCW; above the torque limit it stalls."""
        with self._lock:
            s = self.servo(dxl_id)
            s.update()
            s.external_load = int(load)
            s.update()

    def set_position(self, dxl_id: int, raw: float, goal_too: bool = True) -> None:
        with self._lock:
            self.servo(dxl_id).set_position(raw, goal_too)

    def power_cycle(self, dxl_id: int | None = None) -> None:
        """Switch servos off and on: RAM back to power-up values, faults cleared."""
        with self._lock:
            for s in self._targets(dxl_id):
                s.update()
                s.overload = False
                s.temperature = s.AMBIENT_C
                s.power_on()

    def clear_faults(self) -> None:
        """Remove every injected condition (latched shutdowns stay until re-armed)."""
        with self._lock:
            self._corrupt_next.clear()
            self.corruption_rate = 0.0
            for s in self.servos:
                s.update()
                s.silent = s.mute = s.overload = False
                s.voltage, s.temperature, s.external_load = 12.0, s.AMBIENT_C, 0
                s.update()

    def set_timing(self, wire_timing: bool | None = None, usb_latency: float | None = None,
                   baudrate: int | None = None, usb_latency_model: str | None = None) -> None:
        """Change the wire-timing model while serving (``usb_latency`` in seconds)."""
        with self._lock:
            if usb_latency_model is not None:
                self.usb_latency_model = _check_latency_model(usb_latency_model)
            if wire_timing is not None:
                self.wire_timing = bool(wire_timing)
            if usb_latency is not None:
                self.usb_latency = float(usb_latency)
            if baudrate is not None:
                self.baudrate = int(baudrate)

    def unplug(self) -> None:
        """Pull the USB adapter: the pty master closes, the symlink disappears, and the
        client's port fails. The servos keep running."""
        self._in_serve_thread(self._close_pty)

    def replug(self) -> str:
        """Plug the adapter back: a new pty (new slave path), the symlink re-pointed."""
        def _do():
            if self._master is None:
                self._open_pty()
        self._in_serve_thread(_do)
        return self.port

    # packet handling ---------------------------------------------------------------------
    def feed(self, data: bytes) -> bytes:
        """Parse ``data`` and execute it without a pty or timing: the replies' bytes."""
        out = b""
        for pkt in self._parser.feed(data):
            out += b"".join(r for r, _ in self.handle(pkt))
        return out

    def handle(self, pkt: Packet) -> list[tuple[bytes, float]]:
        """Execute one packet: the status packets to send, each with its return delay (s)."""
        with self._lock:
            self.stats["packets"] += 1
            replies = self._execute(pkt)
            out = []
            for dxl_id, raw, delay in replies:
                raw = self._maybe_corrupt(dxl_id, raw)
                if raw:
                    out.append((raw, delay))
            self.stats["replies"] += len(out)
            return out

    def _maybe_corrupt(self, dxl_id: int, raw: bytes) -> bytes:
        mode = None
        for k, (cid, cmode) in enumerate(self._corrupt_next):
            if cid is None or cid == dxl_id:
                mode = cmode
                del self._corrupt_next[k]
                break
        if mode is None and self.corruption_rate > 0 and self._rng.random() < self.corruption_rate:
            mode = self.corruption_mode
        if mode is None:
            return raw
        self.stats["corrupted"] += 1
        b = bytearray(raw)
        if mode == "checksum":
            b[-1] ^= 0xFF
        elif mode == "bitflip":
            k = self._rng.randrange(2, len(b))
            b[k] ^= 1 << self._rng.randrange(8)
        elif mode == "truncate":
            del b[-1]
        elif mode == "noise":
            b[0:0] = bytes(self._rng.randrange(0, 0xFF) for _ in range(self._rng.randint(1, 3)))
        elif mode == "drop":
            return b""
        return bytes(b)

    @staticmethod
    def _answers(level: int, instruction: int) -> bool:
        if instruction == ct.INST_PING:
            return True
        if instruction in (ct.INST_READ, ct.INST_BULK_READ):
            return level >= ct.STATUS_RETURN_READ
        return level >= ct.STATUS_RETURN_ALL

    def _reply(self, s: VirtualServo, instruction: int, err: int, params=b""):
        """(id, packet, delay) if the servo answers this instruction, else None."""
        if s.mute or not self._answers(s.get("status_return_level"), instruction):
            return None
        delay = 2e-6 * s.get("return_delay_time")
        return (s.id, status_packet(s.id, s.error_byte(err), params), delay)

    def _execute(self, pkt: Packet) -> list[tuple[int, bytes, float]]:
        pid, inst, params = pkt.dxl_id, pkt.instruction, pkt.params
        broadcast = pid == ct.BROADCAST_ID
        listening = [s for s in self.servos if self.hears(s)]
        addressed = listening if broadcast else [s for s in listening if s.id == pid]
        if not pkt.checksum_ok:
            self.stats["bad_checksum"] += 1
            if not self.checksum_error_reply or broadcast:
                return []
            return self._collide([self._reply(s, inst, ct.ERR_CHECKSUM) for s in addressed])

        if inst == ct.INST_SYNC_WRITE:
            if not broadcast:
                return self._collide([self._reply(s, inst, ct.ERR_INSTRUCTION)
                                      for s in addressed])
            self._sync_write(params, listening)
            return []
        if inst == ct.INST_BULK_READ:
            if not broadcast:
                return self._collide([self._reply(s, inst, ct.ERR_INSTRUCTION)
                                      for s in addressed if s.model.supports_bulk_read])
            return self._bulk_read(params, listening)

        replies = []
        for s in addressed:
            ids_before = s.id
            err, data = self._execute_one(s, inst, params)
            r = self._reply(s, inst, err, data)
            if r is not None and s.id != ids_before:  # RESET / ID change: old ID answers
                r = (ids_before, status_packet(ids_before, s.error_byte(err), data), r[2])
            replies.append(r)
        if broadcast:
            if inst == ct.INST_PING and len(addressed) == 1:
                return [r for r in replies if r is not None]
            return []
        return self._collide(replies)

    def _execute_one(self, s: VirtualServo, inst: int, params: bytes) -> tuple[int, bytes]:
        if inst == ct.INST_PING:
            return (0, b"") if not params else (ct.ERR_INSTRUCTION, b"")
        if inst == ct.INST_READ:
            if len(params) != 2:
                return ct.ERR_INSTRUCTION, b""
            data, err = s.read(params[0], params[1])
            return err, data
        if inst == ct.INST_WRITE:
            if len(params) < 2:
                return ct.ERR_INSTRUCTION, b""
            return s.write(params[0], params[1:]), b""
        if inst == ct.INST_REG_WRITE:
            if len(params) < 2:
                return ct.ERR_INSTRUCTION, b""
            return s.reg_write(params[0], params[1:]), b""
        if inst == ct.INST_ACTION:
            return (s.action() if not params else ct.ERR_INSTRUCTION), b""
        if inst == ct.INST_RESET:
            if params:
                return ct.ERR_INSTRUCTION, b""
            s.factory_reset()
            return 0, b""
        self.stats["unknown_instruction"] += 1
        return ct.ERR_INSTRUCTION, b""

    def _sync_write(self, params: bytes, listening: list[VirtualServo]) -> None:
        if len(params) < 2:
            return
        start, length = params[0], params[1]
        body = params[2:]
        if length == 0 or len(body) % (length + 1):
            return  # malformed: nobody can answer a broadcast, the servos ignore it
        for k in range(0, len(body), length + 1):
            dxl_id, data = body[k], body[k + 1:k + 1 + length]
            for s in listening:
                if s.id == dxl_id:
                    s.write(start, data)

    def _bulk_read(self, params: bytes, listening: list[VirtualServo]):
        if len(params) < 4 or params[0] != 0x00 or (len(params) - 1) % 3:
            return []
        out = []
        seen = set()
        for k in range(1, len(params), 3):
            length, dxl_id, address = params[k], params[k + 1], params[k + 2]
            if dxl_id in seen:
                continue  # only the first request of an ID is processed
            seen.add(dxl_id)
            s = next((x for x in listening if x.id == dxl_id), None)
            if s is None or not s.model.supports_bulk_read:
                break  # nobody sends this ID's status: the next ones never get their turn
            data, err = s.read(address, length)
            r = self._reply(s, ct.INST_BULK_READ, err, data)
            if r is None:
                break
            out.append(r)
        return out

    @staticmethod
    def _collide(replies) -> list[tuple[int, bytes, float]]:
        replies = [r for r in replies if r is not None]
        if len(replies) <= 1:
            return replies
        # Two servos with one ID talk at once: the bytes on the wire are garbage.
        n = max(len(r[1]) for r in replies)
        mixed = bytearray(b"\xff" * n)
        for _, raw, _ in replies:
            for k, byte in enumerate(raw):
                mixed[k] &= byte
        return [(replies[0][0], bytes(mixed), max(r[2] for r in replies))]

    # serving -----------------------------------------------------------------------------
    def _serve(self) -> None:
        if sys.platform.startswith("linux"):
            try:  # PR_SET_TIMERSLACK 1 us: sleeps end when asked (default slack 50 us)
                ctypes.CDLL(None, use_errno=True).prctl(29, 1000, 0, 0, 0)
            except (OSError, AttributeError):
                pass
        while not self._stop.is_set():
            fds = [self._wake_r] + ([self._master] if self._master is not None else [])
            timeout = 0.1
            if self._parser.pending:
                timeout = max(0.0, self._last_rx + self.packet_timeout - time.perf_counter())
            if self._deferred:
                timeout = min(timeout, max(0.0, self._deferred[-1][1] - time.perf_counter()))
            try:
                ready, _, _ = select.select(fds, [], [], timeout)
            except (OSError, ValueError):
                ready = []
            if self._deferred and (
                    ready != [self._master] or time.perf_counter() >= self._deferred[-1][1]):
                self._run_deferred()  # its last byte is on the wire, or something else came
            if self._wake_r in ready:
                try:
                    os.read(self._wake_r, 4096)
                except OSError:
                    pass
                while self._requests:
                    fn, done = self._requests.popleft()
                    try:
                        fn()
                    finally:
                        done.set()
                continue
            if self._master is not None and self._master in ready:
                try:
                    data = os.read(self._master, 4096)
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError:
                    time.sleep(0.001)
                    continue
                t_rx = time.perf_counter()
                self._last_rx = t_rx
                for pkt in self._parser.feed(data):
                    self._process(pkt, t_rx)
                    if self._stop.is_set():
                        break
            elif self._parser.pending and (
                    time.perf_counter() - self._last_rx >= self.packet_timeout):
                self._parser.reset()  # an incomplete packet never completed: forget it

    def delivery_time(self, t_last_byte: float) -> float:
        """When the host has a reply whose last byte left the servo at ``t_last_byte``
        (perf_counter), by the USB latency model (module doc)."""
        lat = self.usb_latency
        if lat <= 0:
            return t_last_byte
        if self.usb_latency_model == "fixed":
            return t_last_byte + lat
        ticks = math.ceil((t_last_byte - self._timer_origin) / lat)
        return self._timer_origin + ticks * lat

    def _run_deferred(self) -> None:
        deferred, self._deferred = self._deferred, []
        for pkt, _ in deferred:
            self.handle(pkt)

    def _process(self, pkt: Packet, t_rx: float) -> None:
        n_in = len(pkt.raw)
        if self.wire_timing:
            t_start = max(t_rx, self._bus_free)
            t_end = t_start + n_in * self.byte_time
            if (pkt.instruction == ct.INST_SYNC_WRITE and pkt.dxl_id == ct.BROADCAST_ID
                    and pkt.checksum_ok):
                self._deferred.append((pkt, t_end))  # never answered (module doc)
                self._bus_free = t_end
                return
            self._run_deferred()
            wait_until(t_end, self._stop)
        else:
            t_end = time.perf_counter()
        replies = self.handle(pkt)
        if not replies:
            self._bus_free = t_end
            return
        t = t_end
        for raw, delay in replies:
            t += delay + (len(raw) * self.byte_time if self.wire_timing else 0.0)
        self._bus_free = t
        due = self.delivery_time(t) if self.wire_timing else t
        out = b"".join(raw for raw, _ in replies)
        wait_until(due, self._stop)
        self._write(out)
        self.timing_log.append((t_rx, due, time.perf_counter(), n_in, len(out)))

    def _write(self, data: bytes) -> None:
        if self._master is None:
            return
        try:
            n = os.write(self._master, data)
        except BlockingIOError:
            n = 0
        except OSError:
            return
        self.stats["dropped_bytes"] += len(data) - n

    # control interface -------------------------------------------------------------------
    def command(self, request: dict) -> dict:
        """Execute one control command (a dict, as sent on the JSON-lines control socket).

        ``{"cmd": NAME, ...}`` with NAME and its arguments:

        ==================  ===================================================
        ping                -> {"ok": true}
        status              -> port, plugged, stats and every servo's summary
        silence             id, on (default true), execute (default false)
        corrupt             count (1), id (any), mode ("checksum")
        corruption_rate     rate, mode ("bitflip"), seed
        overload            id, on (true)
        overheat            id, on (true)
        temperature         id, celsius
        voltage             volts, id (all)
        load                id, load
        position            id, position, goal_too (true)
        power_cycle         id (all)
        clear               (every injected fault)
        timing              wire_timing, usb_latency_ms, baudrate, usb_latency_model
                            ("timer" or "fixed"; each optional)
        unplug / replug     -> replug answers the new port
        read                id, address, length -> data (list of ints)
        write               id, address, data (list of ints) -> error
        ==================  ===================================================

        Answers ``{"ok": true, ...}`` or ``{"ok": false, "error": message}``.
        """
        cmd = request.get("cmd")
        r = request
        try:
            if cmd == "ping":
                return {"ok": True}
            if cmd == "status":
                with self._lock:
                    return {"ok": True, "port": self.port, "slave": self.slave_path,
                            "plugged": self.plugged, "baudrate": self.baudrate,
                            "wire_timing": self.wire_timing,
                            "usb_latency_ms": self.usb_latency * 1e3,
                            "usb_latency_model": self.usb_latency_model,
                            "stats": dict(self.stats), "timing": self.timing_stats(),
                            "servos": [s.summary() for s in self.servos]}
            if cmd == "silence":
                self.set_silent(r["id"], r.get("on", True), r.get("execute", False))
            elif cmd == "corrupt":
                self.corrupt_next(r.get("count", 1), r.get("id"), r.get("mode", "checksum"))
            elif cmd == "corruption_rate":
                self.set_corruption_rate(r["rate"], r.get("mode", "bitflip"), r.get("seed"))
            elif cmd == "overload":
                self.inject_overload(r["id"], r.get("on", True))
            elif cmd == "overheat":
                self.inject_overheat(r["id"], r.get("on", True))
            elif cmd == "temperature":
                self.set_temperature(r["id"], r["celsius"])
            elif cmd == "voltage":
                self.set_voltage(r["volts"], r.get("id"))
            elif cmd == "load":
                self.set_external_load(r["id"], r["load"])
            elif cmd == "position":
                self.set_position(r["id"], r["position"], r.get("goal_too", True))
            elif cmd == "power_cycle":
                self.power_cycle(r.get("id"))
            elif cmd == "clear":
                self.clear_faults()
            elif cmd == "timing":
                latency = r.get("usb_latency_ms")
                self.set_timing(r.get("wire_timing"),
                                None if latency is None else latency / 1000.0,
                                r.get("baudrate"), r.get("usb_latency_model"))
            elif cmd == "unplug":
                self.unplug()
            elif cmd == "replug":
                return {"ok": True, "port": self.replug(), "slave": self.slave_path}
            elif cmd == "read":
                with self._lock:
                    data, err = self.servo(r["id"]).read(r["address"], r.get("length", 1))
                return {"ok": True, "data": list(data), "error": err}
            elif cmd == "write":
                with self._lock:
                    err = self.servo(r["id"]).write(r["address"], bytes(r["data"]))
                return {"ok": True, "error": err}
            else:
                return {"ok": False, "error": f"unknown command {cmd!r}"}
        except (KeyError, ValueError, TypeError) as e:
            return {"ok": False, "error": f"{type(e).__name__}: {e}"}
        return {"ok": True}

    def serve_control(self, path: str) -> None:
        """Listen for JSON-lines control commands on a Unix socket at ``path``."""
        self._control = _ControlServer(self, path)


class _ControlServer:
    """One JSON object a line in, one JSON object a line out, per connection."""

    def __init__(self, bus: VirtualBus, path: str) -> None:
        self.bus = bus
        self.path = path
        if os.path.exists(path):
            os.unlink(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.bind(path)
        self.sock.listen(4)
        self.closed = False
        threading.Thread(target=self._accept, name="virtual_bus_control", daemon=True).start()

    def _accept(self) -> None:
        while not self.closed:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            threading.Thread(target=self._client, args=(conn,), daemon=True).start()

    def _client(self, conn: socket.socket) -> None:
        with conn, conn.makefile("rwb") as f:
            for line in f:
                line = line.strip()
                if not line:
                    continue
                try:
                    request = json.loads(line)
                    reply = self.bus.command(request) if isinstance(request, dict) else {
                        "ok": False, "error": "expected a JSON object"}
                except json.JSONDecodeError as e:
                    reply = {"ok": False, "error": f"bad JSON: {e}"}
                except Exception as e:  # noqa: BLE001 - e.g. an OSError of the pty: the
                    # client is answered with it (it once saw "control socket closed")
                    reply = {"ok": False, "error": f"{type(e).__name__}: {e}"}
                try:
                    f.write(json.dumps(reply).encode() + b"\n")
                    f.flush()
                except OSError:
                    return

    def close(self) -> None:
        self.closed = True
        try:
            self.sock.close()
        finally:
            if os.path.exists(self.path):
                os.unlink(self.path)


class ControlClient:
    """Client of the control socket: ``ControlClient(path).send("silence", id=3)``."""

    def __init__(self, path: str, timeout: float = 5.0) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(timeout)
        self.sock.connect(path)
        self.file = self.sock.makefile("rwb")

    def send(self, cmd: str, **args) -> dict:
        return self.request({"cmd": cmd, **args})

    def request(self, request: dict) -> dict:
        self.file.write(json.dumps(request).encode() + b"\n")
        self.file.flush()
        line = self.file.readline()
        if not line:
            raise ConnectionError("control socket closed")
        return json.loads(line)

    def close(self) -> None:
        self.file.close()
        self.sock.close()

    def __enter__(self) -> ControlClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --- executable ---------------------------------------------------------------------------


def _parse_servos(text: str) -> list[tuple[int, ct.ModelSpec]]:
    """'1:mx,2:ax,3:ax' -> [(1, MX28), (2, AX12A), (3, AX12A)]."""
    out = []
    for part in text.split(","):
        dxl_id, _, model = part.strip().partition(":")
        out.append((int(dxl_id), ct.model_by_name(model or "ax")))
    return out


def _load_config(path: str) -> dict:
    import yaml

    with open(path) as f:
        doc = yaml.safe_load(f) or {}
    if "virtual_bus" in doc:
        doc = doc["virtual_bus"]
    return doc.get("ros__parameters", doc)


def _servos_from_config(cfg: dict, snake: str):
    snakes = cfg.get("snakes") or {}
    names = ["snake_a", "snake_b"] if snake == "both" else [snake]
    out = []
    for name in names:
        entry = snakes.get(name)
        if entry is None:
            out += default_servos(name)
            continue
        ids, models = entry["ids"], entry["models"]
        if len(ids) != len(models):
            raise ValueError(f"{name}: ids and models differ in length")
        out += [(int(i), ct.model_by_name(m)) for i, m in zip(ids, models)]
    return out


def _link_from_config(cfg: dict, snake: str) -> str | None:
    if snake != "both":
        link = ((cfg.get("snakes") or {}).get(snake) or {}).get("link")
        if link:
            return link
    return cfg.get("link") or None


def build_arg_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="virtual_bus",
        description="Dynamixel Protocol 1.0 bus emulator (AX-12A / MX-28) on a pty.")
    p.add_argument("--snake", choices=["snake_a", "snake_b", "both"], default="both",
                   help="servo set: snake_a (IDs 1..7), snake_b (8..14) or both (default)")
    p.add_argument("--servos", help="explicit servo list instead of --snake, e.g. 1:mx,2:ax")
    p.add_argument("--config", help="YAML file (see config/virtual_bus.yaml); flags override")
    p.add_argument("--link", help="create a symlink to the pty slave here (stable port name)")
    p.add_argument("--control", help="Unix socket path of the JSON-lines control interface")
    p.add_argument("--send", metavar="JSON",
                   help="client mode: send one command to --control, print the answer")
    p.add_argument("--baudrate", type=int, help="bus rate (timing only), default 1000000")
    p.add_argument("--wire-timing", action="store_true", default=None,
                   help="delay replies by wire time + return delay + USB latency")
    p.add_argument("--usb-latency-ms", type=float, help="USB latency with --wire-timing (1.0)")
    p.add_argument("--usb-latency-model", choices=LATENCY_MODELS,
                   help="timer: replies at the next tick of the FTDI latency timer (default); "
                        "fixed: always the whole latency after the last byte (worst case)")
    p.add_argument("--return-delay", type=int,
                   help="initial return delay time register of every servo (factory 250)")
    p.add_argument("--mx-factory-baud", action="store_true",
                   help="leave the MX baud register at 34 (57600): silent at 1 Mbps")
    p.add_argument("--no-checksum-reply", action="store_true",
                   help="drop packets with a bad checksum instead of answering error 0x10")
    p.add_argument("-v", "--verbose", action="store_true", help="print every servo's state")
    return p


def main(argv=None) -> int:
    args = build_arg_parser().parse_args(argv)
    if args.send is not None:
        if not args.control:
            print("virtual_bus: --send needs --control PATH", file=sys.stderr)
            return 2
        with ControlClient(args.control) as c:
            reply = c.request(json.loads(args.send))
        print(json.dumps(reply, indent=1))
        return 0 if reply.get("ok") else 1

    cfg = _load_config(args.config) if args.config else {}
    if args.servos:
        servos = _parse_servos(args.servos)
    elif cfg:
        servos = _servos_from_config(cfg, args.snake)
    else:
        servos = default_servos(args.snake)

    def pick(flag, key, default):
        return flag if flag is not None else cfg.get(key, default)

    bus = VirtualBus(
        servos,
        baudrate=pick(args.baudrate, "baudrate", 1_000_000),
        wire_timing=bool(pick(args.wire_timing, "wire_timing", False)),
        usb_latency=pick(args.usb_latency_ms, "usb_latency_ms", 1.0) / 1000.0,
        usb_latency_model=pick(args.usb_latency_model, "usb_latency_model", "timer"),
        link=args.link or _link_from_config(cfg, args.snake),
        return_delay=pick(args.return_delay, "return_delay_time", None),
        mx_factory_baud=args.mx_factory_baud or bool(cfg.get("mx_factory_baud", False)),
        checksum_error_reply=not args.no_checksum_reply and bool(
            cfg.get("checksum_error_reply", True)),
    )
    stop = threading.Event()

    def _on_signal(signum, frame):
        stop.set()

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    bus.start()
    try:
        if args.control:
            bus.serve_control(args.control)
        names = " ".join(f"{s.id}:{s.model.name}" for s in bus.servos)
        timing = (f"on, USB latency {bus.usb_latency * 1e3:.2f} ms "
                  f"({bus.usb_latency_model})" if bus.wire_timing else "off")
        print(f"virtual_bus: {len(bus.servos)} servos ({names}) at {bus.baudrate} bps, "
              f"wire timing {timing}")
        print(f"virtual_bus: port {bus.slave_path}")
        if bus.link:
            print(f"virtual_bus: link {bus.link} -> {bus.slave_path}")
        if args.control:
            print(f"virtual_bus: control {args.control}")
        if args.verbose:
            for s in bus.servos:
                print(f"virtual_bus:   {s.summary()}")
        sys.stdout.flush()
        while not stop.wait(0.5):
            pass
    finally:
        bus.stop()
        print("virtual_bus: stopped", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
