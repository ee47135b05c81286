"""The real arm of paper Sec. IV-C, an I2RT YAM over CAN: its driver, safety layer, simulated motors, cameras and
recording. Running a trained policy on it is deploy/'s (deploy/arm.py).

    damiao.py   the Damiao motors' CAN frames, both ways (MIT, special, replies, registers)
    config.py   the arm's facts and settings: joints, motors, limits, ArmConfig, ArmState, the exceptions
    yam.py      the arm's driver: enable, state, MIT-mode commands at a steady rate, the gripper; its promises
    safety.py   the safety layer's rules: targets taken, the walk, the check of every frame
    startup.py  the checks of the motors' registers before enabling
    gravity.py  the gravity feed-forward from a MuJoCo model of the arm (optional: pip install mujoco)
    sim.py      simulated motors on python-can's virtual bus, with joint dynamics, registers and fault injection
    lockstep.py the driver and the simulated motors on one simulated clock (ticked by a test, by the driver's own
                loop thread, or by the sleeps of record's and deploy's --sim), and a checker of every frame sent
    cameras.py  RealSense D405, Orbbec Femto Mega, UVC (OpenCV) and fake cameras, each on a capture thread
    record.py   demonstrations from a leader arm or hand guiding, one atomic file per episode

Needs the `robot` extra (python-can): pip install -e ".[robot]". robot/ imports no method, policy or exporter:
it drives the hardware and nothing else.
"""
