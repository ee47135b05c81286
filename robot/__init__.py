"""The real arm of paper Sec. IV-C, an I2RT YAM over CAN, and everything to record on it and deploy on it.

    damiao.py   the Damiao motors' CAN frames, both ways
    yam.py      the arm's driver: enable, state, MIT-mode commands at a steady rate, the gripper, the safety layer
    gravity.py  the gravity feed-forward from a MuJoCo model of the arm (optional: pip install mujoco)
    sim.py      simulated motors on python-can's virtual bus, with joint dynamics and fault injection
    cameras.py  RealSense D405, Orbbec Femto Mega, UVC (OpenCV) and fake cameras, each on a capture thread
    record.py   demonstrations from a leader arm or hand guiding, one atomic file per episode
    deploy.py   a trained checkpoint on the arm in closed loop: python -m robot.deploy --ckpt PATH --can can0

Needs the `robot` extra (python-can): pip install -e ".[robot]". robot/ knows nothing of training; deploy.py,
its top, reads a checkpoint through policy.py as eval.py does.
"""
