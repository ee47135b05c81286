"""The CAN protocol of the Damiao motors in the I2RT YAM arm (DM4340, DM4310, DM3507), every frame both ways.

Classic CAN, 11-bit IDs, 1 Mbit/s. A motor listens on its ID (0x01-0x07 in the arm) and answers on ID + 0x10.

    MIT command (8 bytes, big-endian bit fields): p 16 bits over [-P_MAX, P_MAX], v 12 bits over [-V_MAX, V_MAX],
        kp 12 bits over [0, 500], kd 12 bits over [0, 5], tau 12 bits over [-T_MAX, T_MAX], laid out as
        p[15:8] p[7:0] v[11:4] v[3:0]|kp[11:8] kp[7:0] kd[11:4] kd[3:0]|tau[11:8] tau[7:0];
        the motor applies tau_motor = kp (p_des - p) + kd (v_des - v) + tau_ff.
    special frames: seven 0xFF bytes then 0xFC enable, 0xFD disable, 0xFE set zero, 0xFB clear error.
    reply: byte 0 = error code << 4 | motor ID (low nibble), p = b1 << 8 | b2, v = b3 << 4 | b4 >> 4,
        tau = (b4 & 0xF) << 8 | b5 on the same ranges, b6 the MOSFET and b7 the rotor temperature (deg C).

Quantisation: x -> round((clamp(x, lo, hi) - lo) (2^bits - 1) / (hi - lo)), to the nearest level (Damiao's
reference C code truncates instead; the motor decodes both the same way, and rounding halves the error),
so a value comes back within half a step (hi - lo) / (2^bits - 1) / 2 of itself. A symmetric range has an odd
number of steps, so 0 itself is not a level: it goes out as the level just above (v = 0 is read as +0.0024 rad/s
on a DM4340, tau = 0 as +0.0068 Nm).

Exports: MOTORS, ERRORS, Reply, quantise, dequantise, step_of, encode_mit, decode_mit, special, decode_special,
encode_reply, decode_reply, ENABLE, DISABLE, SET_ZERO, CLEAR_ERROR, REPLY_OFFSET.
"""
import dataclasses
import math

MOTORS = {  # (P_MAX rad, V_MAX rad/s, T_MAX Nm)
    "DM4310": (12.5, 30.0, 10.0),
    "DM4340": (12.5, 10.0, 28.0),
    "DM3507": (12.5, 50.0, 5.0),
}
KP_MAX, KD_MAX = 500.0, 5.0
REPLY_OFFSET = 0x10
ENABLE, DISABLE, SET_ZERO, CLEAR_ERROR = 0xFC, 0xFD, 0xFE, 0xFB
ERRORS = {0: "disabled", 1: "normal", 8: "over-voltage", 9: "under-voltage", 0xA: "over-current",
          0xB: "MOSFET over-temperature", 0xC: "rotor over-temperature", 0xD: "lost communication",
          0xE: "overload"}


def quantise(x, lo, hi, bits):
    """x clamped to [lo, hi] -> the nearest of 2^bits levels, an int in [0, 2^bits - 1]."""
    if not math.isfinite(x):
        raise ValueError(f"cannot quantise a non-finite value {x}")
    x = min(max(float(x), lo), hi)
    return int(math.floor((x - lo) * ((1 << bits) - 1) / (hi - lo) + 0.5))


def dequantise(u, lo, hi, bits):
    return u * (hi - lo) / ((1 << bits) - 1) + lo


def step_of(lo, hi, bits):
    """The quantisation step of a field: a round trip is within half of it."""
    return (hi - lo) / ((1 << bits) - 1)


def _ranges(motor):
    if motor not in MOTORS:
        raise ValueError(f"unknown motor type {motor!r}; choose one of {', '.join(MOTORS)}")
    return MOTORS[motor]


def encode_mit(motor, p, v, kp, kd, tau):
    """The 8 data bytes of an MIT-mode command for a motor type."""
    p_max, v_max, t_max = _ranges(motor)
    p = quantise(p, -p_max, p_max, 16)
    v = quantise(v, -v_max, v_max, 12)
    kp = quantise(kp, 0.0, KP_MAX, 12)
    kd = quantise(kd, 0.0, KD_MAX, 12)
    t = quantise(tau, -t_max, t_max, 12)
    return bytes([p >> 8, p & 0xFF, v >> 4, (v & 0xF) << 4 | kp >> 8, kp & 0xFF, kd >> 4, (kd & 0xF) << 4 | t >> 8,
                  t & 0xFF])


def decode_mit(motor, data):
    """(p, v, kp, kd, tau) of an MIT command's 8 bytes: what the motor reads from them."""
    if len(data) != 8:
        raise ValueError(f"an MIT command has 8 bytes, got {len(data)}")
    p_max, v_max, t_max = _ranges(motor)
    b = data
    return (dequantise(b[0] << 8 | b[1], -p_max, p_max, 16), dequantise(b[2] << 4 | b[3] >> 4, -v_max, v_max, 12),
            dequantise((b[3] & 0xF) << 8 | b[4], 0.0, KP_MAX, 12), dequantise(b[5] << 4 | b[6] >> 4, 0.0, KD_MAX, 12),
            dequantise((b[6] & 0xF) << 8 | b[7], -t_max, t_max, 12))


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


@dataclasses.dataclass
class Reply:
    """A motor's answer: its ID (low nibble), error code, position (rad), velocity (rad/s), torque (Nm), and
    the MOSFET and rotor temperatures (deg C)."""
    motor_id: int
    error: int
    position: float
    velocity: float
    torque: float
    mosfet_temperature: int
    rotor_temperature: int


def encode_reply(motor, reply):
    p_max, v_max, t_max = _ranges(motor)
    p = quantise(reply.position, -p_max, p_max, 16)
    v = quantise(reply.velocity, -v_max, v_max, 12)
    t = quantise(reply.torque, -t_max, t_max, 12)
    return bytes([(reply.error & 0xF) << 4 | (reply.motor_id & 0xF), p >> 8, p & 0xFF, v >> 4, (v & 0xF) << 4 | t >> 8,
                  t & 0xFF, reply.mosfet_temperature & 0xFF, reply.rotor_temperature & 0xFF])


def decode_reply(motor, data):
    """The Reply in a motor's 8 answer bytes; a frame of another length is refused."""
    if len(data) != 8:
        raise ValueError(f"a motor reply has 8 bytes, got {len(data)}")
    p_max, v_max, t_max = _ranges(motor)
    b = data
    return Reply(b[0] & 0xF, b[0] >> 4, dequantise(b[1] << 8 | b[2], -p_max, p_max, 16),
                 dequantise(b[3] << 4 | b[4] >> 4, -v_max, v_max, 12),
                 dequantise((b[4] & 0xF) << 8 | b[5], -t_max, t_max, 12), b[6], b[7])
