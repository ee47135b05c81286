"""The real arm of paper Sec. IV-C, an I2RT YAM over CAN, and everything to record on it and deploy on it.

    damiao.py   the Damiao motors' CAN frames, both ways (MIT, special, replies, registers)
    config.py   the arm's facts and settings: joints, motors, limits, ArmConfig, ArmState, the exceptions
    yam.py      the arm's driver: enable, state, MIT-mode commands at a steady rate, the gripper; its promises
    safety.py   the safety layer's rules: targets taken, the walk, the check of every frame
    startup.py  the checks of the motors' registers before enabling
    gravity.py  the gravity feed-forward from a MuJoCo model of the arm (optional: pip install mujoco)
    sim.py      simulated motors on python-can's virtual bus, with joint dynamics, registers and fault injection
    lockstep.py the driver and the simulated motors on one simulated clock, and a checker of every frame sent
    cameras.py  RealSense D405, Orbbec Femto Mega, UVC (OpenCV) and fake cameras, each on a capture thread
    record.py   demonstrations from a leader arm or hand guiding, one atomic file per episode
    deploy.py   a trained checkpoint on the arm in closed loop: python -m robot.deploy --ckpt PATH --can can0

Needs the `robot` extra (python-can): pip install -e ".[robot]". robot/ knows nothing of training; deploy.py,
its top, reads a checkpoint through policy.py as eval.py does.
"""
