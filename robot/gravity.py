"""Gravity compensation for the YAM arm from a MuJoCo model of it: the torques that hold it still at q,
MuJoCo's qfrc_bias at zero velocity, given to the driver (robot/yam.py) as its `gravity` feed-forward.
MuJoCo is optional: pip install mujoco.

Exports: MujocoGravity.
"""


class MujocoGravity:
    """Gravity torques of a MuJoCo model of the arm: g(q) (6,) at rest, qfrc_bias with zero velocity.
    `joints` names the model's six arm joints (default: its first six hinge joints). Needs `pip install mujoco`."""

    def __init__(self, path, joints=None):
        try:
            import mujoco
        except ImportError:
            raise ImportError("gravity compensation needs MuJoCo: pip install mujoco") from None
        self.mujoco = mujoco
        self.model = mujoco.MjModel.from_xml_path(str(path))
        self.data = mujoco.MjData(self.model)
        hinges = [j for j in range(self.model.njnt) if self.model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
        ids = hinges[:6] if joints is None else [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in joints]
        if len(ids) != 6 or min(ids) < 0:
            raise ValueError(f"{path}: need six arm joints, found {len(ids)} ({joints or 'hinge joints'})")
        self.qpos = self.model.jnt_qposadr[ids]
        self.dof = self.model.jnt_dofadr[ids]

    def __call__(self, q):
        self.data.qpos[self.qpos] = q
        self.data.qvel[:] = 0.0
        self.mujoco.mj_forward(self.model, self.data)
        return self.data.qfrc_bias[self.dof].copy()
