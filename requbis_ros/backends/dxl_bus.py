"""A lean Dynamixel Protocol 1.0 client on a serial port (pyserial), for the control loop.

No ROS import. The dynamixel backend (:mod:`requbis_ros.backends.dynamixel`) does every bus
transaction through :class:`DxlBus`. It replaces dynamixel-sdk 4.1.0's ``PortHandler`` /
``Protocol1PacketHandler`` / ``GroupBulkRead`` for these reasons (see
``shared/reference/dynamixel-protocol1.md``):

- ``GroupBulkRead`` raises ``TypeError`` with Protocol 1.0; here :meth:`DxlBus.bulk_read`
  is a Protocol 1.0 BULK_READ (0x92) whose replies are parsed in list order.
- The SDK busy-polls the port with ``timeout=0`` reads holding the GIL (a core at 100 %
  per driver); here the wait is ``select`` on the port until the reply or the deadline.
- After a port error the SDK leaves ``is_using`` set (every later call answers
  ``COMM_PORT_BUSY``); here a port error raises :class:`DxlPortError` and closes the port.
- A half-duplex adapter that echoes the instruction makes the SDK read it as a status
  packet; here the echo of the packet just sent is recognised and skipped.
- Each transaction costs less Python: the instruction packets of the loop are built once.

Timeouts follow the SDK's rule, with its latency assumption as a parameter:
``bytes * 10 bits / baud + 2 * latency_timer + 2 ms`` (+ the servos' return delay), where
``latency_timer`` is the USB adapter's latency in ms (the SDK's ``LATENCY_TIMER``, 16 by
default = the FTDI default; 1 with the ROBOTIS udev rule).

Waiting: ``select`` on the port until the reply or the deadline (``busy_wait`` 0, the
default). With ``busy_wait`` > 0 it selects until that long before the reply is expected,
then polls the port in a loop: a thread woken by ``select`` runs some 50..100 us after the
bytes arrived on a VM, so polling can win a few % of loop rate on a machine with a spare
core, and loses more than that on a loaded 2-core one (it takes the CPU the other side
needs). The expected time is the wire time of the bytes plus the adapter latency, learned
as the smallest of the last 8 observed. The thread's timer slack is set to 1 us (Linux).

Every status packet is checked (header, ID, length, error byte < 0x80, checksum); garbage
and damaged packets are skipped one byte at a time (resync), so a good packet behind noise
is still found; a packet from another ID (a late reply) is ignored as stale.
"""

from __future__ import annotations

import ctypes
import os
import select
import sys
import termios
import threading
import time
from collections import deque
from dataclasses import dataclass
from functools import lru_cache

import serial

from requbis_ros.backends import dxl_protocol as ct
from requbis_ros.backends.dxl_protocol import build_packet, checksum

BITS_PER_BYTE = 10
STATUS_OVERHEAD = 6  # FF FF ID LEN ERR .. CHK
PORT_ERRORS = (OSError, termios.error, serial.SerialException, ValueError, TypeError)


_thread_state = threading.local()


def _precise_timers() -> None:
    """prctl(PR_SET_TIMERSLACK, 1 us) for the calling thread (Linux; else nothing)."""
    if getattr(_thread_state, "slack_set", False) or not sys.platform.startswith("linux"):
        return
    _thread_state.slack_set = True
    try:
        ctypes.CDLL(None, use_errno=True).prctl(29, 1000, 0, 0, 0)
    except (OSError, AttributeError):
        pass


class DxlError(Exception):
    """A failed transaction."""


class DxlTimeout(DxlError):
    """No status packet before the deadline."""


class DxlCorrupt(DxlError):
    """Bytes arrived, but no valid status packet of the expected servo and length."""


class DxlPortError(DxlError):
    """The serial port failed (unplugged?) or cannot be opened; the port is closed."""


@dataclass(frozen=True)
class Status:
    dxl_id: int
    error: int
    params: bytes
    t: float  # time.monotonic() when it was parsed


@lru_cache(maxsize=512)
def packet(dxl_id: int, instruction: int, params: bytes = b"") -> bytes:
    """:func:`~requbis_ros.backends.dxl_protocol.build_packet`, cached: for packets that
    repeat (the loop's READs); packets whose parameters change every cycle (goals) use
    :func:`build_packet`."""
    return build_packet(dxl_id, instruction, params)


class DxlBus:
    """One Protocol 1.0 bus behind a serial port. Not thread safe: callers serialise.

    ``latency_timer_ms``: the adapter's latency assumption for timeouts (see module doc).
    ``return_delay_s``: the servos' return delay, added to every deadline (the factory
    250 = 500 us until the backend has read the real one). ``serial_factory``: builds the
    ``serial.Serial`` (tests). ``stats`` counts packets and problems.
    """

    def __init__(self, port: str, baudrate: int = 1_000_000, latency_timer_ms: float = 16.0,
                 return_delay_s: float = 0.0005, serial_factory=None,
                 busy_wait_s: float = 0.0) -> None:
        if latency_timer_ms < 0 or busy_wait_s < 0:
            raise ValueError("latency_timer_ms and busy_wait_s must be >= 0")
        self.busy_wait_s = float(busy_wait_s)
        self._latency_seen: deque = deque(maxlen=8)  # s: arrival - modelled wire end
        self._bus_free = 0.0  # monotonic: when the last reply-less instruction leaves the wire
        self._wire_end: float | None = None  # modelled end of the awaited reply on the wire
        self._expected: float | None = None  # when the awaited reply should arrive
        self.port = port
        self.baudrate = int(baudrate)
        self.latency_timer_ms = float(latency_timer_ms)
        self.return_delay_s = float(return_delay_s)
        self._serial_factory = serial_factory or serial.Serial
        self._ser = None
        self._fd: int | None = None
        self._buf = bytearray()
        # True after a transaction got every reply and nothing more: the next send need
        # not flush the input (a syscall less a transaction); false after any miss
        self._clean = False
        self._echo = b""
        self.stats = dict.fromkeys(("tx_packets", "rx_packets", "timeouts", "corrupt",
                                    "discarded_bytes", "stale_packets", "echoes"), 0)

    # --- port -------------------------------------------------------------------------------
    @property
    def byte_time(self) -> float:
        return BITS_PER_BYTE / self.baudrate

    @property
    def is_open(self) -> bool:
        return self._fd is not None

    def open(self) -> None:
        if self._fd is not None:
            return
        try:
            self._ser = self._serial_factory(self.port, self.baudrate, timeout=0,
                                             write_timeout=0.5)
            self._fd = self._ser.fileno()
            termios.tcflush(self._fd, termios.TCIOFLUSH)
            self._clean = False
        except PORT_ERRORS as e:
            self.close()
            raise DxlPortError(f"cannot open {self.port} at {self.baudrate} bps: {e}") from e
        self._buf.clear()

    def close(self) -> None:
        """Close the port; best effort, never raises."""
        ser, self._ser, self._fd = self._ser, None, None
        self._buf.clear()
        if ser is not None:
            try:
                ser.close()
            except Exception:  # noqa: BLE001 - an unplugged port may fail to close
                pass

    def _fail(self, e: BaseException, what: str) -> DxlPortError:
        self.close()
        return DxlPortError(f"port {self.port} failed while {what}: {e!r}; unplugged?")

    def timeout_s(self, rx_bytes: int, tx_bytes: int = 0, replies: int = 1) -> float:
        """The deadline after sending: the SDK's rule (see the module doc)."""
        return ((rx_bytes + tx_bytes) * self.byte_time + replies * self.return_delay_s
                + (2.0 * self.latency_timer_ms + 2.0) / 1000.0)

    # --- raw I/O ----------------------------------------------------------------------------
    def send(self, data: bytes, rx_bytes: int = 0, replies: int = 0) -> None:
        """Write an instruction (after dropping unread input: late replies of earlier
        transactions would otherwise be taken for answers). ``rx_bytes`` / ``replies``: the
        status packets it asks for, for the expected arrival time (busy wait)."""
        if self._fd is None:
            raise DxlPortError(f"port {self.port} is not open")
        try:
            if not self._clean or self._buf:
                termios.tcflush(self._fd, termios.TCIFLUSH)
                self._buf.clear()
                self._clean = True
            view = memoryview(data)
            while view:
                n = os.write(self._fd, view)
                view = view[n:]
        except BlockingIOError:
            select.select([], [self._fd], [], 0.05)
            raise self._fail(TimeoutError("write blocked"), "writing") from None
        except PORT_ERRORS as e:
            raise self._fail(e, "writing") from e
        self._echo = bytes(data)
        self.stats["tx_packets"] += 1
        now = time.monotonic()
        start = max(now, self._bus_free)
        if not replies:
            self._bus_free = start + len(data) * self.byte_time
            self._wire_end = self._expected = None
            return
        self._wire_end = start + ((len(data) + rx_bytes) * self.byte_time
                                  + replies * self.return_delay_s)
        latency = min(self._latency_seen) if self._latency_seen else 0.0
        self._expected = self._wire_end + latency

    def _fill(self, deadline: float) -> bool:
        """Wait for bytes until ``deadline`` (monotonic); False on timeout."""
        fd = self._fd
        now = time.monotonic()
        # past the deadline, still look once (select with timeout 0): a reply that came
        # while this thread waited for a CPU is there, and is no timeout
        try:
            # poll from busy_wait before the expected arrival to as long after it (at
            # least 0.5 ms); a reply later than that (or none) is waited for by select
            spin_end = None if self._expected is None else min(
                deadline, self._expected + max(self.busy_wait_s, 0.0005))
            if self.busy_wait_s and spin_end is not None and now < spin_end:
                _precise_timers()
                wake = self._expected - self.busy_wait_s
                if wake > now:
                    select.select([fd], [], [], wake - now)
                poll = select.poll()
                poll.register(fd, select.POLLIN)
                while not poll.poll(0):  # poll until the bytes are there
                    if time.monotonic() >= spin_end:
                        return time.monotonic() < deadline  # go on waiting with select
                data = os.read(fd, 512)
            else:
                ready, _, _ = select.select([fd], [], [], max(0.0, deadline - now))
                if not ready:
                    return False
                data = os.read(fd, 512)
        except BlockingIOError:
            return time.monotonic() < deadline
        except PORT_ERRORS as e:
            raise self._fail(e, "reading") from e
        if not data:
            raise self._fail(EOFError("end of file"), "reading")
        self._buf += data
        return True

    def _parse(self) -> tuple[list[Status], int]:
        """Status packets complete in the buffer, and how many damaged ones were skipped."""
        buf = self._buf
        out: list[Status] = []
        damaged = 0
        while True:
            if self._echo and buf[:len(self._echo)] == self._echo:
                del buf[:len(self._echo)]  # a half-duplex adapter's echo of our packet
                self._echo = b""
                self.stats["echoes"] += 1
                continue
            k = buf.find(b"\xff\xff")
            if k < 0:
                keep = 1 if buf[-1:] == b"\xff" else 0
                self.stats["discarded_bytes"] += len(buf) - keep
                del buf[:len(buf) - keep]
                return out, damaged
            if k:
                self.stats["discarded_bytes"] += k
                del buf[:k]
            if len(buf) < 5:
                return out, damaged
            dxl_id, length, error = buf[2], buf[3], buf[4]
            if dxl_id > ct.MAX_ID or length < 2 or error > 0x7F:
                del buf[0]  # not a status packet header: rescan from the next byte
                self.stats["discarded_bytes"] += 1
                continue
            total = length + 4
            if len(buf) < total:
                return out, damaged
            raw = bytes(buf[:total])
            if raw[-1] != checksum(raw[2:-1]):
                damaged += 1
                del buf[0]  # resync: a good packet may start inside this one
                self.stats["discarded_bytes"] += 1
                continue
            del buf[:total]
            out.append(Status(dxl_id, error, raw[5:-1], time.monotonic()))

    def receive(self, expected: list[tuple[int, int]], deadline: float
                ) -> dict[int, Status | DxlError]:
        """Status packets of ``expected`` [(id, n params)] until all came or ``deadline``.

        Returns {id: Status, or DxlTimeout / DxlCorrupt}. Packets of other IDs are stale.
        """
        want = dict(expected)
        got: dict[int, Status | DxlError] = {}
        damaged = 0
        stale = False
        looked_late = False
        while True:
            statuses, bad = self._parse() if self._buf else ((), 0)
            damaged += bad
            for st in statuses:
                if st.dxl_id not in want or st.dxl_id in got:
                    self.stats["stale_packets"] += 1
                    stale = True
                    continue
                if len(st.params) != want[st.dxl_id]:
                    got[st.dxl_id] = DxlCorrupt(
                        f"ID {st.dxl_id}: {len(st.params)} parameter bytes, expected "
                        f"{want[st.dxl_id]}")
                    self.stats["corrupt"] += 1
                    continue
                self.stats["rx_packets"] += 1
                got[st.dxl_id] = st
            if len(got) == len(want):
                self._clean = not (self._buf or damaged or stale) and len(got) == sum(
                    isinstance(r, Status) for r in got.values())
                if self._wire_end is not None:
                    seen = time.monotonic() - self._wire_end
                    if seen >= 0:
                        self._latency_seen.append(seen)
                    self._wire_end = self._expected = None
                return got
            # a damaged packet with nothing else pending: its servo will not resend it
            if damaged and not self._buf and len(want) - len(got) <= damaged:
                break
            if time.monotonic() >= deadline:
                if looked_late or not self._fill(deadline):
                    break
                looked_late = True  # one look past the deadline, no more (_fill)
            elif not self._fill(deadline):
                break
        self._clean = False
        for dxl_id in want:
            if dxl_id in got:
                continue
            if damaged or self._buf:
                got[dxl_id] = DxlCorrupt(f"ID {dxl_id}: damaged status packet")
                self.stats["corrupt"] += 1
            else:
                got[dxl_id] = DxlTimeout(f"ID {dxl_id}: no status packet")
                self.stats["timeouts"] += 1
        return got

    # --- transactions ---------------------------------------------------------------------
    def request(self, pkt: bytes, n_reply: int) -> float:
        """Send an instruction that one servo answers with ``n_reply`` parameter bytes; the
        deadline to pass to :meth:`response`. Between the two the caller may do other work
        while the bus is busy (the driver decodes the previous reply there)."""
        self.send(pkt, STATUS_OVERHEAD + n_reply, 1)
        return time.monotonic() + self.timeout_s(STATUS_OVERHEAD + n_reply, len(pkt))

    def response(self, dxl_id: int, n_reply: int, deadline: float) -> Status | DxlError:
        """The status packet of ``dxl_id`` after :meth:`request`, or the error (returned)."""
        return self.receive([(dxl_id, n_reply)], deadline)[dxl_id]

    def transact(self, dxl_id: int, instruction: int, params: bytes = b"",
                 n_reply: int = 0) -> Status:
        """Send one instruction to ``dxl_id`` and return its status packet (or raise)."""
        pkt = packet(dxl_id, instruction, bytes(params))
        self.send(pkt, STATUS_OVERHEAD + n_reply, 1)
        deadline = time.monotonic() + self.timeout_s(STATUS_OVERHEAD + n_reply, len(pkt))
        result = self.receive([(dxl_id, n_reply)], deadline)[dxl_id]
        if isinstance(result, DxlError):
            raise result
        return result

    def ping(self, dxl_id: int) -> Status:
        return self.transact(dxl_id, ct.INST_PING)

    def read(self, dxl_id: int, address: int, length: int) -> Status:
        return self.transact(dxl_id, ct.INST_READ, bytes((address, length)), length)

    def write(self, dxl_id: int, address: int, data: bytes, reply: bool = True
              ) -> Status | None:
        """WRITE; with ``reply`` False (broadcast, status return level < 2) no status."""
        params = bytes((address,)) + bytes(data)
        if not reply or dxl_id == ct.BROADCAST_ID:
            self.send(packet(dxl_id, ct.INST_WRITE, params))
            return None
        return self.transact(dxl_id, ct.INST_WRITE, params)

    def sync_write(self, address: int, length: int, items: list[tuple[int, bytes]]) -> None:
        """One SYNC_WRITE of ``length`` bytes at ``address`` to each (id, data)."""
        params = bytearray((address, length))
        for dxl_id, data in items:
            if len(data) != length:
                raise ValueError(f"sync write to ID {dxl_id}: {len(data)} bytes, not {length}")
            params.append(dxl_id)
            params += data
        self.send(build_packet(ct.BROADCAST_ID, ct.INST_SYNC_WRITE, params))

    def bulk_read(self, requests: list[tuple[int, int, int]]) -> dict[int, Status | DxlError]:
        """Protocol 1.0 BULK_READ (MX series): [(id, address, length)] -> {id: result}.

        The servos answer in list order, each after the previous one's status packet; one
        that does not answer silences the rest (they get DxlTimeout here too: the caller
        reads those singly).
        """
        return self.bulk_response(requests, self.bulk_request(requests))

    def bulk_request(self, requests: list[tuple[int, int, int]]) -> float:
        """Send the BULK_READ of :meth:`bulk_read`; the deadline for :meth:`bulk_response`
        (the caller may work while the replies are on the bus)."""
        params = bytearray((0x00,))
        for dxl_id, address, length in requests:
            params += bytes((length, dxl_id, address))
        pkt = packet(ct.BROADCAST_ID, ct.INST_BULK_READ, bytes(params))
        rx = sum(STATUS_OVERHEAD + n for _, _, n in requests)
        self.send(pkt, rx, len(requests))
        return time.monotonic() + self.timeout_s(rx, len(pkt), len(requests))

    def bulk_response(self, requests: list[tuple[int, int, int]], deadline: float
                      ) -> dict[int, Status | DxlError]:
        return self.receive([(i, n) for i, _, n in requests], deadline)


def wire_bytes_read(length: int) -> int:
    """Bytes on the wire of one READ of ``length`` bytes: instruction 8 + status 6 + n."""
    return 8 + STATUS_OVERHEAD + length


def wire_bytes_sync_write(n_servos: int, length: int) -> int:
    """Bytes of a SYNC_WRITE: FF FF FE LEN 83 ADDR L + n * (ID + L bytes) + CHK."""
    return 8 + n_servos * (1 + length)


def wire_bytes_bulk_read(lengths: list[int]) -> int:
    """Bytes of a BULK_READ and its replies: FF FF FE LEN 92 00 + 3 a servo + CHK, and a
    status packet of 6 + n bytes from each servo."""
    return 7 + 3 * len(lengths) + sum(STATUS_OVERHEAD + n for n in lengths)
