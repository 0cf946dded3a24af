"""Dynamixel Protocol 1.0: the packet framing and the control tables of the AX-12A and the
MX-28 (Protocol 1.0 firmware).

Pure data and pure functions, no I/O and no ROS import: the one home of these facts. The
driver's bus client (:mod:`requbis_ros.backends.dxl_bus`), the dynamixel backend and its
servo table use them, and so does the emulator of the bus (:mod:`requbis_sim.virtual_bus`),
which builds its emulated servos from these tables. Sources: the ROBOTIS e-manual pages of
the AX-12A, the MX-28 (not "MX-28 2.0", which is model 30 with another table) and Protocol
1.0; see also ``shared/reference/dynamixel-protocol1.md``.

Packets: ``FF FF ID LEN INSTR|ERROR PARAMS CHK``, LEN = parameters + 2, CHK the inverted
low byte of the sum of ID .. the last parameter (:func:`checksum`); an instruction packet
carries the instruction, a status packet the servo's error byte (:func:`build_packet`,
:func:`status_packet`). Parsing stays with each side: the client's resync on status packets
(:class:`~requbis_ros.backends.dxl_bus.DxlBus`) and the emulated servos' on instruction
packets (:class:`~requbis_sim.virtual_bus.PacketParser`) follow different rules.

Values are raw register units. Multi-byte items are little endian. Ranges are the ones the
e-manual gives for each item; a WRITE outside them is refused with the range error bit.
Where the e-manual gives no number the emulator's choice is marked "(emulator)".
"""

from __future__ import annotations

from dataclasses import dataclass

# --- instructions (Protocol 1.0) ------------------------------------------------------------
INST_PING = 0x01
INST_READ = 0x02
INST_WRITE = 0x03
INST_REG_WRITE = 0x04
INST_ACTION = 0x05
INST_RESET = 0x06  # factory reset
INST_SYNC_WRITE = 0x83
INST_BULK_READ = 0x92  # MX series only

BROADCAST_ID = 0xFE
MAX_ID = 0xFD  # 253

# --- packets ----------------------------------------------------------------------------------


def checksum(body: bytes | bytearray) -> int:
    """Protocol 1.0 checksum of ID, LEN, INSTR/ERROR and parameters."""
    return (~sum(body)) & 0xFF


def build_packet(dxl_id: int, code: int, params: bytes | bytearray | list[int] = b"") -> bytes:
    """The packet ``FF FF ID LEN CODE PARAMS CHK``: an instruction packet (``code`` the
    instruction), or a status packet (the error byte: :func:`status_packet`)."""
    body = bytes((dxl_id, len(params) + 2, code)) + bytes(params)
    return b"\xff\xff" + body + bytes((checksum(body),))


def status_packet(dxl_id: int, error: int, params: bytes | bytearray | list[int] = b"") -> bytes:
    """A status packet as a servo sends it."""
    return build_packet(dxl_id, error & 0x7F, params)


# --- status packet error bits ----------------------------------------------------------------
ERR_VOLTAGE = 0x01
ERR_ANGLE_LIMIT = 0x02
ERR_OVERHEATING = 0x04
ERR_RANGE = 0x08
ERR_CHECKSUM = 0x10
ERR_OVERLOAD = 0x20
ERR_INSTRUCTION = 0x40

ERROR_NAMES = {
    ERR_VOLTAGE: "input voltage",
    ERR_ANGLE_LIMIT: "angle limit",
    ERR_OVERHEATING: "overheating",
    ERR_RANGE: "range",
    ERR_CHECKSUM: "checksum",
    ERR_OVERLOAD: "overload",
    ERR_INSTRUCTION: "instruction",
}


def describe_error(error: int) -> str:
    """'overload|overheating' for 0x24, '' for 0."""
    return "|".join(name for bit, name in sorted(ERROR_NAMES.items()) if error & bit)


# --- addresses shared by both models -------------------------------------------------------------
ADDR_MODEL_NUMBER = 0
ADDR_FIRMWARE_VERSION = 2
ADDR_ID = 3
ADDR_BAUD_RATE = 4
ADDR_RETURN_DELAY_TIME = 5
ADDR_CW_ANGLE_LIMIT = 6
ADDR_CCW_ANGLE_LIMIT = 8
ADDR_TEMPERATURE_LIMIT = 11
ADDR_MIN_VOLTAGE_LIMIT = 12
ADDR_MAX_VOLTAGE_LIMIT = 13
ADDR_MAX_TORQUE = 14
ADDR_STATUS_RETURN_LEVEL = 16
ADDR_ALARM_LED = 17
ADDR_SHUTDOWN = 18
ADDR_TORQUE_ENABLE = 24
ADDR_LED = 25
ADDR_GOAL_POSITION = 30
ADDR_MOVING_SPEED = 32
ADDR_TORQUE_LIMIT = 34
ADDR_PRESENT_POSITION = 36
ADDR_PRESENT_SPEED = 38
ADDR_PRESENT_LOAD = 40
ADDR_PRESENT_VOLTAGE = 42
ADDR_PRESENT_TEMPERATURE = 43
ADDR_REGISTERED = 44
ADDR_MOVING = 46
ADDR_LOCK = 47
ADDR_PUNCH = 48
# AX-12A only
ADDR_CW_COMPLIANCE_MARGIN = 26
ADDR_CCW_COMPLIANCE_MARGIN = 27
ADDR_CW_COMPLIANCE_SLOPE = 28
ADDR_CCW_COMPLIANCE_SLOPE = 29
# MX-28 only
ADDR_MULTI_TURN_OFFSET = 20
ADDR_RESOLUTION_DIVIDER = 22
ADDR_D_GAIN = 26
ADDR_I_GAIN = 27
ADDR_P_GAIN = 28
ADDR_REALTIME_TICK = 50
ADDR_GOAL_ACCELERATION = 73

STATUS_RETURN_PING_ONLY = 0
STATUS_RETURN_READ = 1
STATUS_RETURN_ALL = 2

DIRECTION_BIT = 0x400  # bit 10 of present speed / load / wheel-mode moving speed: CW


@dataclass(frozen=True)
class Item:
    """One control-table item."""

    name: str
    address: int
    size: int  # bytes, 1 or 2
    area: str  # "EEPROM" or "RAM"
    access: str  # "R" or "RW"
    default: int  # factory value ("-" in the e-manual: the emulator's start value)
    lo: int = 0
    hi: int = 0  # 0 with lo 0: hi = the largest value of the size
    signed: bool = False  # two's complement (MX multi turn offset)

    @property
    def writable(self) -> bool:
        return self.access == "RW"

    @property
    def max_raw(self) -> int:
        return (1 << (8 * self.size)) - 1

    def in_range(self, raw: int) -> bool:
        value = raw
        if self.signed and raw & (1 << (8 * self.size - 1)):
            value = raw - (1 << (8 * self.size))
        hi = self.hi if (self.lo, self.hi) != (0, 0) else self.max_raw
        return self.lo <= value <= hi


@dataclass(frozen=True)
class ModelSpec:
    """A servo model: its control table and the physical numbers the emulator needs."""

    name: str
    model_number: int
    firmware_version: int  # (emulator)
    items: tuple[Item, ...]
    table_size: int  # bytes of the control table (addresses 0 .. table_size - 1)
    position_resolution: int  # encoder steps over position_range_deg
    position_range_deg: float
    speed_unit_rpm: float  # moving speed / present speed unit
    no_load_speed_rpm: float  # at 12 V; moving speed 0 means this
    supports_bulk_read: bool
    centre: int  # raw position of 0 rad

    def __post_init__(self) -> None:
        by_address: list[Item | None] = [None] * self.table_size
        for it in self.items:
            for a in range(it.address, it.address + it.size):
                by_address[a] = it
        object.__setattr__(self, "_by_name", {it.name: it for it in self.items})
        object.__setattr__(self, "_by_address", tuple(by_address))

    def item(self, name: str) -> Item:
        try:
            return self._by_name[name]
        except KeyError:
            raise KeyError(f"{self.name} has no control-table item {name!r}") from None

    def has(self, name: str) -> bool:
        return name in self._by_name

    def item_at(self, address: int) -> Item | None:
        """The item that covers ``address`` (its first or a later byte), or None."""
        if 0 <= address < self.table_size:
            return self._by_address[address]
        return None

    @property
    def position_max(self) -> int:
        return self.position_resolution - 1

    def steps_per_second(self, rpm: float) -> float:
        """Position steps per second at ``rpm``."""
        return rpm * 6.0 * self.position_resolution / self.position_range_deg

    def defaults(self) -> bytearray:
        """The factory control table (reserved bytes 0)."""
        table = bytearray(self.table_size)
        for it in self.items:
            table[it.address:it.address + it.size] = it.default.to_bytes(it.size, "little")
        return table


def _common_eeprom(model_number: int, fw: int, pos_max: int, baud: int, temp: int,
                   vmax: int, vmax_hi: int, baud_hi: int) -> list[Item]:
    return [
        Item("model_number", 0, 2, "EEPROM", "R", model_number),
        Item("firmware_version", 2, 1, "EEPROM", "R", fw),
        Item("id", 3, 1, "EEPROM", "RW", 1, 0, MAX_ID),
        Item("baud_rate", 4, 1, "EEPROM", "RW", baud, 0, baud_hi),
        Item("return_delay_time", 5, 1, "EEPROM", "RW", 250, 0, 254),
        Item("cw_angle_limit", 6, 2, "EEPROM", "RW", 0, 0, pos_max),
        Item("ccw_angle_limit", 8, 2, "EEPROM", "RW", pos_max, 0, pos_max),
        Item("temperature_limit", 11, 1, "EEPROM", "RW", temp, 0, 100),
        Item("min_voltage_limit", 12, 1, "EEPROM", "RW", 60, 50, vmax_hi),
        Item("max_voltage_limit", 13, 1, "EEPROM", "RW", vmax, 50, vmax_hi),
        Item("max_torque", 14, 2, "EEPROM", "RW", 1023, 0, 1023),
        Item("status_return_level", 16, 1, "EEPROM", "RW", 2, 0, 2),
        Item("alarm_led", 17, 1, "EEPROM", "RW", 0x24, 0, 127),
        Item("shutdown", 18, 1, "EEPROM", "RW", 0x24, 0, 127),
    ]


def _common_ram(pos_max: int, punch: int) -> list[Item]:
    # Goal position / moving speed have no factory value ("-"): the servo starts with its
    # present position as the goal (set by the emulator) and moving speed 0.
    return [
        Item("torque_enable", 24, 1, "RAM", "RW", 0, 0, 1),
        Item("led", 25, 1, "RAM", "RW", 0, 0, 1),
        Item("goal_position", 30, 2, "RAM", "RW", 0, 0, pos_max),
        Item("moving_speed", 32, 2, "RAM", "RW", 0, 0, 2047),
        Item("torque_limit", 34, 2, "RAM", "RW", 1023, 0, 1023),  # = max torque at power-up
        Item("present_position", 36, 2, "RAM", "R", 0),
        Item("present_speed", 38, 2, "RAM", "R", 0),
        Item("present_load", 40, 2, "RAM", "R", 0),
        Item("present_voltage", 42, 1, "RAM", "R", 120),
        Item("present_temperature", 43, 1, "RAM", "R", 30),
        Item("registered", 44, 1, "RAM", "R", 0),
        Item("moving", 46, 1, "RAM", "R", 0),
        Item("lock", 47, 1, "RAM", "RW", 0, 0, 1),
        Item("punch", 48, 2, "RAM", "RW", punch, 0, 1023),
    ]


AX12A = ModelSpec(
    name="AX-12A",
    model_number=12,
    firmware_version=24,
    items=tuple(
        _common_eeprom(12, 24, 1023, baud=1, temp=70, vmax=140, vmax_hi=250, baud_hi=254)
        + [
            Item("cw_compliance_margin", 26, 1, "RAM", "RW", 1, 0, 255),
            Item("ccw_compliance_margin", 27, 1, "RAM", "RW", 1, 0, 255),
            Item("cw_compliance_slope", 28, 1, "RAM", "RW", 32, 0, 254),
            Item("ccw_compliance_slope", 29, 1, "RAM", "RW", 32, 0, 254),
        ]
        + _common_ram(1023, punch=32)
    ),
    table_size=50,
    position_resolution=1024,
    position_range_deg=300.0,
    speed_unit_rpm=0.111,
    no_load_speed_rpm=59.0,
    supports_bulk_read=False,
    centre=512,
)

MX28 = ModelSpec(
    name="MX-28",
    model_number=29,
    firmware_version=41,
    items=tuple(
        _common_eeprom(29, 41, 4095, baud=34, temp=80, vmax=160, vmax_hi=160, baud_hi=252)
        + [
            Item("multi_turn_offset", 20, 2, "EEPROM", "RW", 0, -24576, 24576, signed=True),
            Item("resolution_divider", 22, 1, "EEPROM", "RW", 1, 1, 4),
            Item("d_gain", 26, 1, "RAM", "RW", 0, 0, 254),
            Item("i_gain", 27, 1, "RAM", "RW", 0, 0, 254),
            Item("p_gain", 28, 1, "RAM", "RW", 32, 0, 254),
        ]
        + _common_ram(4095, punch=0)
        + [
            Item("realtime_tick", 50, 2, "RAM", "R", 0),
            Item("goal_acceleration", 73, 1, "RAM", "RW", 0, 0, 254),
        ]
    ),
    table_size=74,
    position_resolution=4096,
    position_range_deg=360.0,
    speed_unit_rpm=0.114,
    no_load_speed_rpm=55.0,
    supports_bulk_read=True,
    centre=2048,
)

MODELS: dict[int, ModelSpec] = {AX12A.model_number: AX12A, MX28.model_number: MX28}

_ALIASES = {
    "ax-12a": AX12A, "ax12a": AX12A, "ax-12": AX12A, "ax12": AX12A, "ax": AX12A, "12": AX12A,
    "mx-28": MX28, "mx28": MX28, "mx": MX28, "29": MX28,
}


def model_by_name(name: str | int) -> ModelSpec:
    """'AX-12A', 'ax12a', 'MX-28', 'mx28', 12 or 29 -> the spec."""
    if isinstance(name, int):
        return MODELS[name]
    try:
        return _ALIASES[str(name).strip().lower()]
    except KeyError:
        raise KeyError(f"unknown Dynamixel model {name!r} (AX-12A or MX-28)") from None


def baud_rate_bps(register: int) -> int:
    """Baud rate (addr 4) register value -> bits per second (2 Mbps / (value + 1)).

    The MX's values 250..252 are 2.25, 2.5 and 3 Mbps.
    """
    special = {250: 2_250_000, 251: 2_500_000, 252: 3_000_000}
    if register in special:
        return special[register]
    return round(2_000_000 / (register + 1))


def baud_register_for(bps: int) -> int:
    """The baud rate register value closest to ``bps`` (1 for 1 Mbps, 34 for 57600)."""
    return min(range(0, 253), key=lambda v: abs(baud_rate_bps(v) - bps))


def baud_matches(register: int, bps: int, tolerance: float = 0.03) -> bool:
    """True if a servo with baud register ``register`` understands a bus at ``bps``."""
    return abs(baud_rate_bps(register) - bps) <= tolerance * bps


# Default servo layout of the ReQuBiS snakes: MX-28 at joints 0 and 6, AX-12A in between.
SNAKE_IDS = {"snake_a": tuple(range(1, 8)), "snake_b": tuple(range(8, 15))}


def snake_models(ids) -> list[tuple[int, ModelSpec]]:
    """(id, model) of a snake's 7 servos, joint order: first and last are MX-28."""
    ids = list(ids)
    return [(i, MX28 if k in (0, len(ids) - 1) else AX12A) for k, i in enumerate(ids)]
