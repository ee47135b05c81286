"""The rules of the YAM driver's safety layer (robot/yam.py), as pure functions of numbers so that each can be
read and tested on its own: which targets are taken, how the commanded position walks toward one, what a frame
must satisfy before it is sent, and when the arm is too far beyond its limits to take over.

A position frame (kp > 0) makes the motor pull toward p_des; with no further frame it settles where
kp (p_des - p) + kd (v_des - 0) = 0, at its equilibrium p_des + kd v_des / kp. The walk keeps that equilibrium
short of the target, so that a host that stalls or dies mid-walk leaves each joint between its last command
and its target, inside the limits.

Exports: TOLERANCE, UnsafeCommand, check_target, walk, frame_problem, outside.
"""
import numpy as np

from robot.config import UnsafeCommand

TOLERANCE = 1e-9


def check_target(joints, gripper, joint_limits, margin, names):
    """The (7,) target (joints (6,) rad, gripper opening in [0, 1]) clipped onto the limits, or UnsafeCommand if it
    is not finite or beyond a limit by more than the margin."""
    target = np.concatenate([np.asarray(joints, dtype=np.float64).reshape(-1), np.ravel([gripper]).astype(float)])
    if target.shape != (7,):
        raise UnsafeCommand(f"a command is 6 joint positions and a gripper opening, got {target.shape[0] - 1} "
                            "joint values")
    if not np.isfinite(target).all():
        raise UnsafeCommand(f"refused a non-finite command {target.tolist()}")
    limits = np.concatenate([joint_limits, [[0.0, 1.0]]])
    outside = np.flatnonzero((target < limits[:, 0] - margin) | (target > limits[:, 1] + margin))
    if outside.size:
        i = outside[0]
        raise UnsafeCommand(f"refused {names[i]} = {target[i]:.4f}, outside [{limits[i, 0]}, {limits[i, 1]}] "
                            f"by more than the margin {margin}")
    return np.clip(target, limits[:, 0], limits[:, 1])


def walk(command, target, position, max_step, rate_hz, kp, kd, gripper_lead):
    """One tick of the walk: (the next commanded positions, their v_des), all (7,). Each moves toward the target
    by at most max_step; the gripper's (index 6) command never leads its measured position by more than
    gripper_lead (its squeeze stays under kp * gripper_lead); v_des is the step's velocity, cut so that each
    frame's equilibrium p + kd v / kp stays between p and the target."""
    step = np.clip(target - command, -max_step, max_step)
    allowed = np.clip(command[6] + step[6], position[6] - gripper_lead, position[6] + gripper_lead)
    step[6] = np.clip(allowed - command[6], -max_step, max_step)
    command = command + step
    remaining = target - command
    toward = np.sign(step) == np.sign(remaining)
    headroom = np.where(toward, np.abs(remaining), 0.0) * np.asarray(kp) / np.maximum(kd, TOLERANCE)
    return command, np.sign(step) * np.minimum(np.abs(step) * rate_hz, headroom)


def frame_problem(p, v, kp, kd, tau, reference, limits, max_step, max_velocity, kp_max, kd_max, tau_max):
    """Why a position frame (kp > 0) must not be sent, or None. `reference` is the previous position frame of
    the run, or the measured position for its first; `limits` (lo, hi). The frame is finite, inside the limits
    or (walking in from a start beyond them) no farther out than its reference, within max_step of its
    reference, its equilibrium no farther out than p, |v| <= max_velocity, kp, kd, |tau| within their caps."""
    lo, hi = limits
    if not np.isfinite([p, v, kp, kd, tau]).all():
        return "not finite"
    beyond = max(lo - p, p - hi, 0.0)
    if beyond > max(lo - reference, reference - hi, 0.0) + TOLERANCE:
        return "outside the limits"
    if abs(p - reference) > max_step + TOLERANCE:
        return f"a step of {abs(p - reference):.4f} rad from {reference:.4f}, more than {max_step:.4f}"
    equilibrium = p + kd * v / kp
    if max(lo - equilibrium, equilibrium - hi) > beyond + TOLERANCE:
        return f"its equilibrium {equilibrium:.4f} outside the limits"
    if abs(v) > max_velocity + TOLERANCE:
        return "too fast"
    if kp > kp_max or kd > kd_max:
        return "gains above the configured ones"
    if abs(tau) > tau_max + TOLERANCE:
        return "too much feed-forward torque"
    return None


def outside(position, limits, margin, names):
    """What is beyond its limits by more than its margin, as a sentence naming the joint and the value, or None.
    position (n,), limits (n, 2), margin (n,)."""
    beyond = np.maximum(limits[:, 0] - position, position - limits[:, 1])
    for i in np.flatnonzero(beyond > margin):
        return (f"{names[i]} is at {position[i]:.3f} rad, outside [{limits[i, 0]}, {limits[i, 1]}] by more than "
                f"the margin {margin[i]:g}")
    return None
