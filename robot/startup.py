"""Start-up checks of the YAM arm's motors (robot/yam.py runs them in enable(), before any motor is enabled):
the registers that the driver's frames and promises rely on are read over the bus and compared.

    TIMEOUT    the motor's own communication timeout, in 50 us counts: set (not 0) and no longer than
               ArmConfig.motor_timeout, so that a host that dies leaves the motors damping soon (0 removes the
               timeout: i2rt's set_timeout.py does that unless given --timeout)
    CTRL_MODE  1, MIT mode: every frame the driver sends is an MIT frame
    PMAX, VMAX, TMAX   the ranges the frames are mapped over, equal to robot/damiao.py's MOTORS at the configured
               supply voltage (a 24 V DM4340 maps V over +-8 rad/s, a 48 V one over +-10)

Their waits for the motors' answers run on the driver's `clock` and `sleep` (time.monotonic and time.sleep, or a
lock-step simulation's, on which a motor that never answers costs the timeout of simulated time and nothing else).

Exports: CHECKED, TIMEOUT_UNIT, read_registers, register_problems, wait_for, answer_problems.
"""
import time

import numpy as np

from robot import damiao

CHECKED = ("TIMEOUT", "CTRL_MODE", "PMAX", "VMAX", "TMAX")
TIMEOUT_UNIT = 50e-6  # s per count of the TIMEOUT register
MIT_MODE = 1
POLL = 0.01  # s slept while the bus holds no answer


def read_registers(bus, motor_ids, names=CHECKED, between=None, timeout=0.5, clock=time.monotonic, sleep=time.sleep):
    """{(motor ID, register name): value} of every register read that was answered within `timeout` seconds of
    `clock`; `between`, if given, is called while waiting (a lock-step simulation's poll)."""
    import can
    numbers = {damiao.REGISTERS[name]: name for name in names}
    for motor_id in motor_ids:
        for number in numbers:
            bus.send(can.Message(arbitration_id=damiao.REGISTER_ID, is_extended_id=False,
                                 data=damiao.register_request(motor_id, damiao.READ, number)))
    values, deadline = {}, clock() + timeout
    while len(values) < len(motor_ids) * len(numbers) and clock() < deadline:
        if between is not None:
            between()
        message = bus.recv(timeout=0)
        if message is None:
            sleep(POLL)
            continue
        answer = damiao.decode_register(message.data) if not message.is_extended_id else None
        if answer is not None and answer[0] in motor_ids and answer[2] in numbers and \
                message.arbitration_id == answer[0] + damiao.REPLY_OFFSET:
            values[answer[0], numbers[answer[2]]] = answer[3]
    return values


def register_problems(values, motors, motor_ids, labels, motor_timeout):
    """What is wrong with the registers read: one line per motor and register, naming what it should be."""
    problems = []
    for motor, motor_id, label in zip(motors, motor_ids, labels):
        missing = [name for name in CHECKED if (motor_id, name) not in values]
        if missing:
            problems.append(f"{label} did not answer the register reads ({', '.join(missing)})")
            continue
        timeout = values[motor_id, "TIMEOUT"] * TIMEOUT_UNIT
        if timeout == 0:
            problems.append(f"{label} has no communication timeout (TIMEOUT = 0): a host that dies would leave it "
                            "applying its last command; set it, e.g. i2rt's set_timeout.py --timeout (400 ms)")
        elif timeout > motor_timeout + 1e-9:
            problems.append(f"{label}'s communication timeout is {1000 * timeout:.0f} ms, longer than the "
                            f"{1000 * motor_timeout:.0f} ms allowed (ArmConfig.motor_timeout)")
        if values[motor_id, "CTRL_MODE"] != MIT_MODE:
            problems.append(f"{label} is in control mode {values[motor_id, 'CTRL_MODE']}, not MIT ({MIT_MODE})")
        for name, expected in (("PMAX", motor.p_max), ("VMAX", motor.v_max), ("TMAX", motor.t_max)):
            if abs(values[motor_id, name] - expected) > 1e-4 * expected:
                problems.append(f"{label} maps {name} = {values[motor_id, name]:g}, the frames assume {expected:g} "
                                f"({motor.name} at {motor.volts} V)")
    return problems


def answer_problems(stamps, errors, now, labels, enabled, max_age):
    """What is wrong with the motors' answers to a status query (enabled: to the enable frames): a motor that did
    not answer, one with a latched error (enabled: one not normal), a reply stamped more than max_age from now
    (the bus's timestamps are then not on the driver's clock, and reply ages would mean nothing)."""
    answered = np.isfinite(stamps)
    problems = [f"no answer from {labels[i]}" for i in np.flatnonzero(~answered)]
    problems += [f"{labels[i]}: {damiao.ERRORS.get(e, hex(e))}" for i, e in enumerate(errors)
                 if answered[i] and (e > 1 or enabled and e != 1)]
    off = [i for i in np.flatnonzero(answered) if abs(now - stamps[i]) > max_age]
    if off:
        problems.append(f"{labels[off[0]]}'s reply timestamp is {now - stamps[off[0]]:.3f} s old: the bus's "
                        "timestamps are not on the driver's clock (give YAM its bus_clock)")
    return problems


def wait_for(bus, receive, between, done, timeout, clock=time.monotonic, sleep=time.sleep):
    """Hand every frame to receive(message) until done() or `timeout` seconds of `clock`; `between`, if given, is
    called while waiting (a lock-step simulation's poll)."""
    deadline = clock() + timeout
    while not done() and clock() < deadline:
        if between is not None:
            between()
        message = bus.recv(timeout=0)
        if message is None:
            sleep(POLL)
        else:
            receive(message)
