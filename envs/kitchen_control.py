"""End-effector pose control of the Franka arm in Franka Kitchen (paper Sec. IV-A-1): forward kinematics and
differential inverse kinematics on the `end_effector` site, and the conversion to the environment's action.

Quaternions are MuJoCo's (w, x, y, z). A commanded action is (p, q, f): the site's position p in the world
(metres), its orientation q (a unit quaternion; q and -q are the same orientation) and the two finger
joint positions f (metres, 0 closed to 0.04 open).

Differential IK (damped least squares). With the site Jacobian J = [J_p; J_r] (6 x 7, world frame, mujoco's
mj_jacSite) at the joints q and the pose error e = (p* - p, rotvec(q* conj(q))), one iteration is

    dq = J^T (J J^T + lambda^2 I)^-1 e  +  (I - J^+ J) k (q_rest - q)

(the second term pulls the redundant seventh degree of freedom towards the arm's rest posture inside the
null space of the task, projected with the undamped pseudo-inverse so that it leaks nothing into the
pose). It is joint-limit aware: q + dq is clamped to the joint ranges less a margin, and
a joint held at a limit has its column of J zeroed for the next iterations, so the others take up its
share. `solve` runs a few iterations from the measured joints; the step is then scaled down as a whole so
that no joint moves more than the environment can in one control step.

The arm's position actuators sag under gravity, so a set point at the IK solution leaves the site some
millimetres short. `native_action` therefore integrates: it keeps the joint set point of the last step and
adds to it the IK step computed at the measured joints, so the set point absorbs the sag and the measured
pose error goes to zero (`reset` forgets the set point at the start of an episode).

FrankaKitchen-v1's native action a in [-1, 1]^9 is a joint velocity: the environment commands the position
actuators to q_obs + 2 a dt (dt = 0.08 s, q_obs its noisy joint measurement), so a = (q_target - q_obs) /
(2 dt) lands the actuators' set point exactly on the IK solution.

Exports: SITE, FINGER_MAX, quat_multiply, quat_conjugate, rotvec, PoseController.
"""
import mujoco
import numpy as np

SITE = "end_effector"
FINGER_MAX = 0.04
ARM = 7  # arm joints; qpos[7:9] are the fingers
LIMIT_MARGIN = 0.02  # rad kept free of every joint limit
REST = np.array([0.148, -1.768, 1.844, -2.477, 0.260, 0.713, 1.595])  # FrankaKitchen-v1's initial arm posture


def quat_multiply(a, b):
    """Hamilton product of (..., 4) quaternions (w, x, y, z)."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, float), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, float), -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def quat_conjugate(q):
    return np.asarray(q, float) * np.array([1.0, -1.0, -1.0, -1.0])


def rotvec(q):
    """The rotation vector (..., 3) of unit quaternions (..., 4), the shorter way round (angle <= pi)."""
    q = np.asarray(q, float)
    q = np.where(q[..., :1] < 0, -q, q)
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2 * np.arctan2(s, q[..., :1])
    return q[..., 1:] * np.where(s > 1e-12, angle / np.maximum(s, 1e-12), 2.0)


class PoseController:
    """Forward and inverse kinematics of the `end_effector` site on a scratch copy of the model's data."""

    def __init__(self, model, damping=0.05, iterations=4, posture_gain=0.2, max_joint_step=0.16):
        self.model, self.data = model, mujoco.MjData(model)
        self.site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, SITE)
        if self.site < 0:
            raise ValueError(f"the model has no site {SITE!r}")
        self.lower = model.jnt_range[:ARM, 0] + LIMIT_MARGIN
        self.upper = model.jnt_range[:ARM, 1] - LIMIT_MARGIN
        self.range = model.jnt_range[:ARM].T.copy()  # the set point may pass the margin to make up for the sag
        self.damping, self.iterations, self.posture_gain = damping, iterations, posture_gain
        self.max_joint_step = max_joint_step
        self.jacp, self.jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
        self.setpoint = None

    def reset(self):
        self.setpoint = None

    def forward(self, q):
        """Site pose of the arm joints q (>= 7,): position (3,), unit quaternion (4,)."""
        self.data.qpos[:ARM] = np.asarray(q, float)[:ARM]
        mujoco.mj_kinematics(self.model, self.data)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, self.data.site_xmat[self.site])
        return self.data.site_xpos[self.site].copy(), quat

    def error(self, q, position, quaternion):
        """The pose error (6,) at q: position difference and rotation vector of q* conj(q(q))."""
        p, quat = self.forward(q)
        return np.concatenate([position - p, rotvec(quat_multiply(quaternion, quat_conjugate(quat)))])

    def jacobian(self, q):
        self.forward(q)
        mujoco.mj_comPos(self.model, self.data)  # mj_jacSite reads cdof and subtree_com
        mujoco.mj_jacSite(self.model, self.data, self.jacp, self.jacr, self.site)
        return np.concatenate([self.jacp[:, :ARM], self.jacr[:, :ARM]])  # (6, 7)

    def solve(self, q, position, quaternion):
        """Arm joints (7,) that bring the site towards the pose, from the measured joints q."""
        start = np.clip(np.asarray(q, float)[:ARM], self.lower, self.upper)
        x, free = start.copy(), np.ones(ARM)
        for _ in range(self.iterations):
            e = self.error(x, position, quaternion)
            J = self.jacobian(x) * free  # a joint held at its limit no longer moves
            JJt = J @ J.T + self.damping ** 2 * np.eye(6)
            J_pinv = J.T @ np.linalg.solve(JJt, np.eye(6))  # (7, 6), damped pseudo-inverse
            null = (np.eye(ARM) - np.linalg.pinv(J, rcond=1e-4) @ J) * free  # exact projector onto J's null space
            x_new = x + J_pinv @ e + null @ (self.posture_gain * (REST - x))
            clamped = np.clip(x_new, self.lower, self.upper)
            free = free * (np.abs(clamped - x_new) < 1e-12)
            x = clamped
        step = x - start
        largest = np.abs(step).max()
        if largest > self.max_joint_step:
            step *= self.max_joint_step / largest
        return start + step

    def native_action(self, q_obs, position, quaternion, fingers, dt):
        """FrankaKitchen-v1's action (9,) in [-1, 1]: the arm's set point moved by the IK step, and the fingers."""
        q_obs = np.asarray(q_obs, float)[:9]
        step = self.solve(q_obs, position, quaternion) - np.clip(q_obs[:ARM], self.lower, self.upper)
        base = q_obs[:ARM] if self.setpoint is None else self.setpoint
        reach = 2 * dt  # the farthest the environment sets an actuator from q_obs in one step
        self.setpoint = np.clip(np.clip(base + step, q_obs[:ARM] - reach, q_obs[:ARM] + reach), *self.range)
        target = np.concatenate([self.setpoint, np.clip(np.asarray(fingers, float), 0.0, FINGER_MAX)])
        return np.clip((target - q_obs) / reach, -1.0, 1.0)
