"""The CAN wire protocol of the Ned joint drives: a CANopen-framed subset (CiA 301 services, CiA 402
cyclic synchronous position), pure encoding with no python-can import.

Both ends use this module: the backend (:mod:`.can_drives`) and the simulated drive chain that
answers it in tests and in the loopback profile (:mod:`.can_sim_drives`). Frames, 11-bit ids::

    id           name        dir         data (little-endian)
    0x000        NMT         master->    [command u8, node u8]   node 0 = all nodes
    0x080        SYNC        master->    [counter u8]            1..240, then wraps to 1
    0x100        TIME        master->    [ms after midnight u32 (28 bits), days u16]   loop time
    0x080 + n    EMCY        drive n->   [error code u16, error register u8, 5 bytes 0]
    0x180 + n    TPDO1       drive n->   [actual position i32, actual velocity i32]
    0x200 + n    RPDO1       ->drive n   [target position i32, controlword u16]
    0x700 + n    heartbeat   drive n->   [NMT state u8]          0x00 = boot-up

Units on the wire: arm joints in micro-radians (and micro-radians per second), the gripper node in
micrometres of finger opening. Synchronous semantics, as CiA 402 CSP: a drive latches the last
RPDO1 it received and, on each SYNC, moves toward it over the next period and answers with TPDO1.
A drive entering OPERATIONAL takes its actual position as its target, as a CiA 402 drive sets its
position demand to the actual position when operation is enabled: the first SYNC after an
activation holds the arm where it is, whatever target an earlier session or power-up left.
The master sends its loop time as a TIME frame before each SYNC. Real drives need not use it;
the simulated drives advance their plant to it (so a SYNC that only samples, at the same loop time,
moves nothing). The mapping (which PDO carries what) is this project's fixed mapping, not read by SDO: the drives
are configured to it, which is how a small fixed-topology arm is usually run.

Not implemented (prerequisites for real drives, configured on them beforehand): SDO access; the
CiA 402 power state machine (shutdown -> switch on -> enable operation, and a statusword in a
TPDO; RPDO1 always carries controlword 0x000F) and the mode of operation (0x6060 = 8, CSP); the
drives' PDO mapping, heartbeat on every NMT state change, the SYNC counter (0x1019 = 240), and
holding the actual position on entering OPERATIONAL (above).
"""

from __future__ import annotations

import math
import struct

NMT_ID = 0x000
SYNC_ID = 0x080
TIME_ID = 0x100
EMCY_BASE = 0x080
TPDO1_BASE = 0x180
RPDO1_BASE = 0x200
HEARTBEAT_BASE = 0x700

# NMT commands (CiA 301)
NMT_START = 0x01
NMT_STOP = 0x02
NMT_PRE_OPERATIONAL = 0x80
NMT_RESET_NODE = 0x81
NMT_RESET_COMMUNICATION = 0x82

# NMT states in the heartbeat
STATE_BOOTUP = 0x00
STATE_STOPPED = 0x04
STATE_OPERATIONAL = 0x05
STATE_PRE_OPERATIONAL = 0x7F

CONTROLWORD_ENABLE_OPERATION = 0x000F

# EMCY error codes (CiA 301 / CiA 402 ranges)
EMCY_NO_ERROR = 0x0000  # "error reset or no error": a drive clearing a fault; not a fault itself
EMCY_GENERIC = 0x1000
EMCY_TARGET_OUT_OF_RANGE = 0x6320  # parameter error: the commanded position is outside the drive's range
EMCY_PDO_LENGTH = 0x8210  # PDO not processed due to length error
EMCY_FOLLOWING_ERROR = 0x8611  # CiA 402 following error
EMCY_MEANING = {
    EMCY_GENERIC: "generic error",
    EMCY_TARGET_OUT_OF_RANGE: "target outside the drive's range",
    EMCY_PDO_LENGTH: "PDO not processed: length error",
    EMCY_FOLLOWING_ERROR: "following error",
}

SCALE = 1e6  # wire units per SI unit (micro-radians, micrometres)
_I32 = (-(2**31), 2**31 - 1)


class WireError(ValueError):
    """A frame that does not decode: wrong length or id."""


def to_wire(x: float) -> int:
    """SI value -> int32 wire units (rounded to nearest); raises WireError if it does not fit (NaN
    and inf included)."""
    if not math.isfinite(x):
        raise WireError(f"value {x} does not fit the int32 wire field")
    v = int(round(x * SCALE))
    if not _I32[0] <= v <= _I32[1]:
        raise WireError(f"value {x} does not fit the int32 wire field")
    return v


def from_wire(v: int) -> float:
    return v / SCALE


def quantize(x: float) -> float:
    """The value a drive receives for ``x`` after the wire's rounding."""
    return from_wire(to_wire(x))


def nmt(command: int, node: int = 0) -> tuple[int, bytes]:
    return NMT_ID, bytes([command, node])


def sync(counter: int) -> tuple[int, bytes]:
    return SYNC_ID, bytes([counter])


def time_of_day(t: float) -> tuple[int, bytes]:
    """TIME (CiA 301 TIME_OF_DAY) carrying loop time ``t`` [s], to the millisecond."""
    ms_total = int(round(t * 1000.0))
    if ms_total < 0:
        raise WireError(f"TIME cannot carry a negative time {t}")
    days, ms = divmod(ms_total, 86_400_000)
    if days > 0xFFFF:
        raise WireError(f"TIME cannot carry {t} s (more than 65,535 days)")
    return TIME_ID, struct.pack("<IH", ms, days)


def decode_time(data: bytes) -> float:
    if len(data) != 6:
        raise WireError(f"TIME must carry 6 bytes, got {len(data)}")
    ms, days = struct.unpack("<IH", bytes(data))
    return (days * 86_400_000 + (ms & 0x0FFFFFFF)) / 1000.0


def next_sync_counter(counter: int) -> int:
    return 1 if counter >= 240 else counter + 1


def rpdo1(node: int, target: float, controlword: int = CONTROLWORD_ENABLE_OPERATION) -> tuple[int, bytes]:
    return RPDO1_BASE + node, struct.pack("<iH", to_wire(target), controlword)


def tpdo1(node: int, position: float, velocity: float) -> tuple[int, bytes]:
    return TPDO1_BASE + node, struct.pack("<ii", to_wire(position), to_wire(velocity))


def heartbeat(node: int, state: int) -> tuple[int, bytes]:
    return HEARTBEAT_BASE + node, bytes([state])


def emcy(node: int, code: int, register: int = 0x01) -> tuple[int, bytes]:
    return EMCY_BASE + node, struct.pack("<HB5x", code, register)


def decode_rpdo1(data: bytes) -> tuple[float, int]:
    if len(data) != 6:
        raise WireError(f"RPDO1 must carry 6 bytes, got {len(data)}")
    target, cw = struct.unpack("<iH", bytes(data))
    return from_wire(target), cw


def decode_tpdo1(data: bytes) -> tuple[float, float]:
    if len(data) != 8:
        raise WireError(f"TPDO1 must carry 8 bytes, got {len(data)}")
    pos, vel = struct.unpack("<ii", bytes(data))
    return from_wire(pos), from_wire(vel)


def decode_emcy(data: bytes) -> tuple[int, int]:
    if len(data) != 8:
        raise WireError(f"EMCY must carry 8 bytes, got {len(data)}")
    code, register = struct.unpack("<HB5x", bytes(data))
    return code, register


def is_drive_frame(msg) -> bool:
    """A python-can message that can be drive traffic: an 11-bit data frame (CAN error frames and
    remote frames, and 29-bit ids, are something else)."""
    return not (msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id)


def kind_of(arbitration_id: int) -> tuple[str, int]:
    """(frame name, node id) of an 11-bit id; node 0 for the broadcast services."""
    if arbitration_id == NMT_ID:
        return "nmt", 0
    if arbitration_id == SYNC_ID:
        return "sync", 0
    if arbitration_id == TIME_ID:
        return "time", 0
    base, node = arbitration_id & 0x780, arbitration_id & 0x07F
    names = {EMCY_BASE: "emcy", TPDO1_BASE: "tpdo1", RPDO1_BASE: "rpdo1", HEARTBEAT_BASE: "heartbeat"}
    return names.get(base, "unknown"), node
