"""Host-side client of the ReQuBiS attachment board (SG-90 rack on an ATmega2560, USB serial).

Used by the driver node's dynamixel backend for set_attachment::

    client = AttachmentClient('/dev/ttyACM0')
    client.deploy()      # blocks until the rack is out (or raises AttachmentError)
    client.retract()
    client.status()      # attachment_protocol.Status

Every request is retransmitted with the same sequence number when no valid reply arrives in
``reply_timeout`` (or at once when a corrupt frame is seen), up to ``retries`` times; the board
answers a retransmitted state-changing request from its reply cache without executing it again,
so a retry never moves the rack twice. Failures raise subclasses of :class:`AttachmentError`
with the port, the command and the reason in the message.

No ROS import: the protocol is in :mod:`requbis_ros.core.attachment_protocol`.
"""

from __future__ import annotations

import random
import termios
import threading
import time

import serial

from requbis_ros.core import attachment_protocol as ap
from requbis_ros.core.attachment_protocol import Cmd, Err, Event, Mode


class AttachmentError(RuntimeError):
    """Any failure talking to or driving the attachment board."""


class AttachmentTimeout(AttachmentError):
    """No valid reply after all retries, or the rack did not finish moving in time."""


class AttachmentPortError(AttachmentError):
    """The serial port cannot be opened or failed (board unplugged?)."""


class AttachmentProtocolError(AttachmentError):
    """The board answered something that does not follow the protocol (wrong firmware?)."""


class AttachmentNack(AttachmentError):
    """The board refused a request (NACK); ``error`` is the protocol's error code."""

    def __init__(self, message: str, cmd: int, error: int) -> None:
        super().__init__(message)
        self.cmd = cmd
        self.error = error


class AttachmentBusy(AttachmentNack):
    """The rack is moving to another target (use preempt=True to override)."""


class AttachmentJammed(AttachmentError):
    """The rack did not reach its target: the board switched the servo off."""

    def __init__(self, message: str, status: ap.Status) -> None:
        super().__init__(message)
        self.status = status


class AttachmentClient:
    """Talks to one attachment board over a serial port.

    ``reply_timeout``: seconds to wait for each reply; ``retries``: retransmissions after the
    first attempt; ``move_timeout``: how long deploy()/retract() wait for the motion to end;
    ``boot_timeout``: how long open() keeps pinging (the Mega resets when the port opens and
    its bootloader takes ~1-2 s). ``serial_factory`` builds the port (tests, serial_for_url).
    Thread safe (one transaction at a time).
    """

    def __init__(self, port: str, baud: int = ap.BAUD, *, reply_timeout: float = 0.1,
                 retries: int = 3, move_timeout: float = 3.0, poll_period: float = 0.02,
                 boot_timeout: float = 3.0, serial_factory=None) -> None:
        if retries < 0 or reply_timeout <= 0:
            raise ValueError('retries must be >= 0 and reply_timeout > 0')
        self.port = port
        self.baud = baud
        self.reply_timeout = reply_timeout
        self.retries = retries
        self.move_timeout = move_timeout
        self.poll_period = poll_period
        self.boot_timeout = boot_timeout
        self._serial_factory = serial_factory or serial.Serial
        self._ser = None
        self._parser = ap.FrameParser()
        self._lock = threading.RLock()
        self._seq = random.randrange(256)
        self._last_state_seq: int | None = None
        self.info: ap.PingInfo | None = None
        #: counters: requests, retries, timeouts, corrupt (bad frames seen), stale (replies to
        #: other requests), nacks
        self.stats = dict.fromkeys(
            ('requests', 'retries', 'timeouts', 'corrupt', 'stale', 'nacks'), 0)

    # -- connection -------------------------------------------------------------------------

    def open(self) -> ap.PingInfo:
        """Open the port and wait for the board to answer a PING (it may be booting)."""
        with self._lock:
            if self._ser is None:
                try:
                    self._ser = self._serial_factory(self.port, self.baud, timeout=0.005,
                                                     write_timeout=0.5)
                except (serial.SerialException, OSError, ValueError) as exc:
                    raise AttachmentPortError(
                        f'attachment board: cannot open {self.port}: {exc}') from exc
                self._parser.reset()
                self._last_state_seq = None
            deadline = time.monotonic() + self.boot_timeout
            while True:
                try:
                    # PING also opens a new session on the board (resets its duplicate filter).
                    ack = self._transact_locked(Cmd.PING, b'')
                    break
                except AttachmentTimeout:
                    if time.monotonic() >= deadline:
                        self._close_locked()
                        raise AttachmentTimeout(
                            f'attachment board on {self.port} does not answer PING '
                            f'(waited {self.boot_timeout:.1f} s): wrong port, no firmware, '
                            f'or wrong baud rate ({self.baud})') from None
            info = ap.PingInfo.unpack(ack.data)
            if info.proto != ap.PROTO_VERSION:
                self._close_locked()
                raise AttachmentProtocolError(
                    f'attachment board on {self.port} speaks protocol {info.proto}, this client '
                    f'{ap.PROTO_VERSION} (firmware {info.version})')
            self.info = info
            return info

    def close(self) -> None:
        """Close the port (best effort, never raises)."""
        with self._lock:
            self._close_locked()

    def _close_locked(self) -> None:
        ser, self._ser = self._ser, None
        self.info = None
        if ser is not None:
            try:
                ser.close()
            except Exception:  # best effort
                pass

    @property
    def is_open(self) -> bool:
        return self._ser is not None

    def __enter__(self) -> AttachmentClient:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- commands ---------------------------------------------------------------------------

    def ping(self) -> ap.PingInfo:
        return ap.PingInfo.unpack(self._transact(Cmd.PING).data)

    def status(self) -> ap.Status:
        return ap.Status.unpack(self._transact(Cmd.GET_STATUS).data)

    def diag(self) -> ap.Diag:
        return ap.Diag.unpack(self._transact(Cmd.GET_DIAG).data)

    def deploy(self, wait: bool = True, preempt: bool = False) -> ap.Status:
        """Deploy the rack (into the other snake's module)."""
        return self._set_rack(Mode.DEPLOY, 0, wait, preempt)

    def retract(self, wait: bool = True, preempt: bool = False) -> ap.Status:
        """Retract the rack (fully inside its own module)."""
        return self._set_rack(Mode.RETRACT, 0, wait, preempt)

    def set_engaged(self, engage: bool, wait: bool = True, preempt: bool = True) -> ap.Status:
        """deploy() or retract(); preempts a motion in the other direction by default."""
        return self._set_rack(Mode.DEPLOY if engage else Mode.RETRACT, 0, wait, preempt)

    def set_angle(self, deg: float, wait: bool = True, preempt: bool = False) -> ap.Status:
        """Move the pinion to an angle within the board's travel (degrees)."""
        return self._set_rack(Mode.ANGLE, ap.deg_to_dd(deg), wait, preempt)

    def stop(self) -> ap.Status:
        """Hold the rack where it is now."""
        return ap.Status.unpack(self._transact(Cmd.STOP).data)

    def wait_idle(self, timeout: float | None = None) -> ap.Status:
        """Poll the status until the rack stops moving; AttachmentJammed on a fault."""
        timeout = self.move_timeout if timeout is None else timeout
        deadline = time.monotonic() + timeout
        while True:
            st = self.status()
            if st.faulted:
                raise AttachmentJammed(
                    f'attachment rack on {self.port} jammed: {st.describe()}', st)
            if not st.moving:
                return st
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise AttachmentTimeout(
                    f'attachment rack on {self.port} still moving after {timeout:.2f} s: '
                    f'{st.describe()}')
            time.sleep(min(self.poll_period, remaining))

    def _set_rack(self, mode: int, angle_dd: int, wait: bool, preempt: bool) -> ap.Status:
        ack = self._transact(Cmd.SET_RACK, ap.set_rack_payload(mode, angle_dd, preempt))
        st = ap.Status.unpack(ack.data)
        if not wait:
            return st
        target = st.target_dd
        st = self.wait_idle()
        if st.target_dd != target or not st.at_target:
            raise AttachmentError(
                f'attachment rack on {self.port} stopped short of {target / 10:.1f} deg '
                f'(stopped or retargeted meanwhile?): {st.describe()}')
        return st

    # -- transactions -----------------------------------------------------------------------

    def _transact(self, cmd: int, payload: bytes = b'') -> ap.Ack:
        with self._lock:
            if self._ser is None:
                self.open()
            return self._transact_locked(cmd, payload)

    def _next_seq(self, state_changing: bool) -> int:
        seq = (self._seq + 1) & 0xFF
        if state_changing and seq == self._last_state_seq:
            # The board would take it for a retransmission of the previous one.
            seq = (seq + 1) & 0xFF
        self._seq = seq
        if state_changing:
            self._last_state_seq = seq
        return seq

    def _transact_locked(self, cmd: int, payload: bytes) -> ap.Ack:
        name = ap.cmd_name(cmd)
        seq = self._next_seq(cmd in ap.STATE_CHANGING)
        frame = ap.encode_frame(seq, cmd, payload)
        self.stats['requests'] += 1
        self._io(self._ser.reset_input_buffer)
        self._parser.reset()
        problem = 'no reply'
        attempts = self.retries + 1
        for attempt in range(attempts):
            if attempt:
                self.stats['retries'] += 1
            self._io(self._ser.write, frame)
            result = self._await_reply(seq, cmd, time.monotonic() + self.reply_timeout)
            if isinstance(result, ap.Ack):
                return result
            if isinstance(result, ap.Nack):
                self.stats['nacks'] += 1
                err = ap.err_name(result.error)
                message = (f'attachment board on {self.port} refused {name} (seq {seq}): '
                           f'{err} (0x{result.error:02X})')
                kind = AttachmentBusy if result.error == Err.BUSY else AttachmentNack
                raise kind(message, cmd, result.error)
            problem = result  # a string: why this attempt failed
        self.stats['timeouts'] += 1
        raise AttachmentTimeout(
            f'attachment board on {self.port}: no valid reply to {name} (seq {seq}) after '
            f'{attempts} attempts of {self.reply_timeout:.2f} s (last: {problem})')

    def _await_reply(self, seq: int, cmd: int, deadline: float):
        """The Ack/Nack to (seq, cmd), or a string saying why the attempt failed."""
        while True:
            now = time.monotonic()
            if now >= deadline:
                return 'timed out'
            data = self._io(self._ser.read, max(1, self._io(lambda: self._ser.in_waiting)))
            now_ms = int(time.monotonic() * 1000.0)
            events = self._parser.feed(data, now_ms) if data else self._parser.drain(now_ms)
            resend = None
            for event, frame in events:
                if event != Event.FRAME:
                    self.stats['corrupt'] += 1
                    if event == Event.BAD_CRC:
                        resend = 'corrupt reply'  # resend at once instead of waiting
                    continue
                try:
                    reply = ap.decode_reply(frame)
                except ap.ProtocolError:
                    # a frame that is no reply is line noise that framed (once in a
                    # loaded test run, in garbage sent before a reply): resend at once
                    self.stats['corrupt'] += 1
                    resend = 'not a reply frame'
                    continue
                if isinstance(reply, ap.Nack) and reply.error == Err.BAD_CRC:
                    # Our request arrived damaged (its echoed seq is unverified): resend.
                    self.stats['corrupt'] += 1
                    resend = 'request arrived corrupt (NACK BAD_CRC)'
                    continue
                if reply.seq != seq or reply.cmd != cmd:
                    self.stats['stale'] += 1
                    continue
                return reply
            if resend:
                return resend

    def _io(self, fn, *args):
        try:
            return fn(*args)
        except (serial.SerialException, OSError, termios.error) as exc:
            self._close_locked()
            raise AttachmentPortError(
                f'attachment board on {self.port}: serial port failed ({exc}); '
                f'unplugged?') from exc
