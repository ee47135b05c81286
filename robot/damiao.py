"""The CAN protocol of the Damiao motors in the I2RT YAM arm (DM4340, DM4310, DM3507), every frame both ways.

Classic CAN, 11-bit IDs, 1 Mbit/s. A motor listens on its ID (0x01-0x07 in the arm) and answers on its master ID,
ID + 0x10 in the arm.

    MIT command (8 bytes, big-endian bit fields): p 16 bits over [-P_MAX, P_MAX], v 12 bits over [-V_MAX, V_MAX],
        kp 12 bits over [0, 500], kd 12 bits over [0, 5], tau 12 bits over [-T_MAX, T_MAX], laid out as
        p[15:8] p[7:0] v[11:4] v[3:0]|kp[11:8] kp[7:0] kd[11:4] kd[3:0]|tau[11:8] tau[7:0];
        the motor applies tau_motor = kp (p_des - p) + kd (v_des - v) + tau_ff.
    special frames: seven 0xFF bytes then 0xFC enable, 0xFD disable, 0xFE set zero, 0xFB clear error.
    reply: byte 0 = error code << 4 | motor ID (low nibble), p = b1 << 8 | b2, v = b3 << 4 | b4 >> 4,
        tau = (b4 & 0xF) << 8 | b5 on the same ranges, b6 the MOSFET and b7 the rotor temperature (deg C).
    register read / write, on ID 0x7FF: [ID low, ID high, 0x33 read | 0x55 write, register, 4 value bytes
        (little endian; float32 or uint32 by register)]; the motor answers on its master ID with the same
        layout and the register's value.

Quantisation as Damiao's reference code (and i2rt's driver) does it, float_to_uint:
x -> int((clamp(x, lo, hi) - lo) (2^bits - 1) / (hi - lo)), truncated, so a value comes back up to one step
(hi - lo) / (2^bits - 1) below itself, never above. A symmetric range has an odd number of steps, so 0 is not a
level: v = 0 goes out as the level below (-0.0147 rad/s on a DM4310, -0.0039 on a 24 V DM4340).

The mapping ranges P_MAX, V_MAX, T_MAX are registers of the motor (PMAX, VMAX, TMAX); MOTORS holds Damiao's
defaults per motor and supply voltage, and robot/startup.py checks that the motors' registers hold them.

Exports: MOTORS, Motor, motor, ERRORS, Reply, quantise, dequantise, step_of, encode_mit, decode_mit, special,
decode_special, encode_reply, decode_reply, REGISTERS, FLOAT_REGISTERS, READ, WRITE, REGISTER_ID,
register_request, decode_register, ENABLE, DISABLE, SET_ZERO, CLEAR_ERROR, REPLY_OFFSET, LOST_COMMUNICATION.
"""
import collections
import math
import struct

Motor = collections.namedtuple("Motor", "name volts p_max v_max t_max")
"""a motor type at a supply voltage and its mapping ranges: P_MAX (rad), V_MAX (rad/s), T_MAX (Nm)"""
MOTORS = {  # (type, supply voltage V): (P_MAX rad, V_MAX rad/s, T_MAX Nm), Damiao's defaults
    ("DM4310", 24): (12.5, 30.0, 10.0),
    ("DM4310", 48): (12.5, 30.0, 10.0),
    ("DM4340", 24): (12.5, 8.0, 28.0),
    ("DM4340", 48): (12.5, 10.0, 28.0),
    ("DM3507", 24): (12.5, 50.0, 5.0),
}
KP_MAX, KD_MAX = 500.0, 5.0
REPLY_OFFSET = 0x10
ENABLE, DISABLE, SET_ZERO, CLEAR_ERROR = 0xFC, 0xFD, 0xFE, 0xFB
LOST_COMMUNICATION = 0xD
ERRORS = {0: "disabled", 1: "normal", 8: "over-voltage", 9: "under-voltage", 0xA: "over-current",
          0xB: "MOSFET over-temperature", 0xC: "rotor over-temperature", 0xD: "lost communication",
          0xE: "overload"}
REGISTER_ID, READ, WRITE = 0x7FF, 0x33, 0x55
REGISTERS = {"MST_ID": 0x07, "ESC_ID": 0x08, "TIMEOUT": 0x09, "CTRL_MODE": 0x0A, "PMAX": 0x15, "VMAX": 0x16,
             "TMAX": 0x17}
"""register numbers; TIMEOUT counts 50 us units (8000 = 400 ms, 0 = no timeout), CTRL_MODE 1 is MIT"""
FLOAT_REGISTERS = {0x15, 0x16, 0x17}  # float32; the others uint32


def motor(name, volts=24):
    """The Motor of a type at a supply voltage, or ValueError naming what exists."""
    if (name, volts) not in MOTORS:
        known = ", ".join(f"{n} at {v} V" for n, v in MOTORS)
        raise ValueError(f"no motor {name!r} at {volts} V; known: {known}")
    return Motor(name, volts, *MOTORS[name, volts])


def quantise(x, lo, hi, bits):
    """x clamped to [lo, hi] -> the level at or below it, an int in [0, 2^bits - 1] (Damiao's float_to_uint)."""
    if not math.isfinite(x):
        raise ValueError(f"cannot quantise a non-finite value {x}")
    x = min(max(float(x), lo), hi)
    return int((x - lo) * ((1 << bits) - 1) / (hi - lo))


def dequantise(u, lo, hi, bits):
    return u * (hi - lo) / ((1 << bits) - 1) + lo


def step_of(lo, hi, bits):
    """The quantisation step of a field: a round trip lands up to one step below the value."""
    return (hi - lo) / ((1 << bits) - 1)


def encode_mit(motor, p, v, kp, kd, tau):
    """The 8 data bytes of an MIT-mode command to a Motor."""
    p = quantise(p, -motor.p_max, motor.p_max, 16)
    v = quantise(v, -motor.v_max, motor.v_max, 12)
    kp = quantise(kp, 0.0, KP_MAX, 12)
    kd = quantise(kd, 0.0, KD_MAX, 12)
    t = quantise(tau, -motor.t_max, motor.t_max, 12)
    return bytes([p >> 8, p & 0xFF, v >> 4, (v & 0xF) << 4 | kp >> 8, kp & 0xFF, kd >> 4, (kd & 0xF) << 4 | t >> 8,
                  t & 0xFF])


def decode_mit(motor, data):
    """(p, v, kp, kd, tau) of an MIT command's 8 bytes: what the motor reads from them."""
    if len(data) != 8:
        raise ValueError(f"an MIT command has 8 bytes, got {len(data)}")
    b = data
    return (dequantise(b[0] << 8 | b[1], -motor.p_max, motor.p_max, 16),
            dequantise(b[2] << 4 | b[3] >> 4, -motor.v_max, motor.v_max, 12),
            dequantise((b[3] & 0xF) << 8 | b[4], 0.0, KP_MAX, 12), dequantise(b[5] << 4 | b[6] >> 4, 0.0, KD_MAX, 12),
            dequantise((b[6] & 0xF) << 8 | b[7], -motor.t_max, motor.t_max, 12))


def special(code):
    """Enable, disable, set-zero or clear-error: seven 0xFF bytes then the code."""
    if code not in (ENABLE, DISABLE, SET_ZERO, CLEAR_ERROR):
        raise ValueError(f"not a special frame code: {code:#x}")
    return bytes([0xFF] * 7 + [code])


def decode_special(data):
    """The code of a special frame, or None for any other 8 bytes."""
    data = bytes(data)
    return data[7] if len(data) == 8 and data[:7] == b"\xff" * 7 and data[7] in (ENABLE, DISABLE, SET_ZERO,
                                                                              CLEAR_ERROR) else None


Reply = collections.namedtuple("Reply", "motor_id error position velocity torque mosfet_temperature "
                                        "rotor_temperature")
"""A motor's answer: its ID (low nibble), error code, position (rad), velocity (rad/s), torque (Nm), and the
MOSFET and rotor temperatures (deg C)."""


def encode_reply(motor, reply):
    p = quantise(reply.position, -motor.p_max, motor.p_max, 16)
    v = quantise(reply.velocity, -motor.v_max, motor.v_max, 12)
    t = quantise(reply.torque, -motor.t_max, motor.t_max, 12)
    return bytes([(reply.error & 0xF) << 4 | (reply.motor_id & 0xF), p >> 8, p & 0xFF, v >> 4, (v & 0xF) << 4 | t >> 8,
                  t & 0xFF, reply.mosfet_temperature & 0xFF, reply.rotor_temperature & 0xFF])


def decode_reply(motor, data):
    """The Reply in a motor's 8 answer bytes; a frame of another length is refused."""
    if len(data) != 8:
        raise ValueError(f"a motor reply has 8 bytes, got {len(data)}")
    b = data
    return Reply(b[0] & 0xF, b[0] >> 4, dequantise(b[1] << 8 | b[2], -motor.p_max, motor.p_max, 16),
                 dequantise(b[3] << 4 | b[4] >> 4, -motor.v_max, motor.v_max, 12),
                 dequantise((b[4] & 0xF) << 8 | b[5], -motor.t_max, motor.t_max, 12), b[6], b[7])


def register_request(motor_id, command, register, value=0):
    """The 8 bytes of a register read (READ) or write (WRITE) to motor_id, sent on REGISTER_ID; a motor answers
    with the same layout carrying the register's value."""
    if command not in (READ, WRITE):
        raise ValueError(f"a register frame reads ({READ:#x}) or writes ({WRITE:#x}), not {command:#x}")
    packed = struct.pack("<f", value) if register in FLOAT_REGISTERS else struct.pack("<I", int(value))
    return bytes([motor_id & 0xFF, motor_id >> 8 & 0xFF, command, register]) + packed


def decode_register(data):
    """(motor ID, command, register, value) of a register frame or answer, or None if data is not one."""
    data = bytes(data)
    if len(data) != 8 or data[2] not in (READ, WRITE):
        return None
    fmt = "<f" if data[3] in FLOAT_REGISTERS else "<I"
    return data[0] | data[1] << 8, data[2], data[3], struct.unpack(fmt, data[4:])[0]
