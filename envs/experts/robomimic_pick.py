"""The scripted experts of Robomimic's pick tasks, Lift and Can, on robomimic_scripts.Arm (its docstring says how an
arm follows waypoints through the OSC controller); python -m envs.experts.robomimic records their demonstrations.

Lift (one arm, 7-D): over the cube, down, close across it, lift 20 cm (the approach height and the lifting speed
drawn per episode). Can: over the can, down, close, up to a carrying height, over the can's compartment of the other
bin (off its centre by up to 2 cm), down to 20 cm over its floor, let go. Measured (`python -m envs.experts.robomimic
--task lift|can --episodes 50 --seed 100000 --keep-failures`): 50 of 50 each on the unseen evaluation seeds, and
100 of 100 each on the default recording's seeds 0 to 99 (Lift in 78 s, about 55 steps an episode; Can about 150).

Exports: lift_script, can_script.
"""
from envs.experts.robomimic_scripts import CLOSED, OPEN, Arm


def lift_script(env, rng):
    """The arm's generator for Lift: over the cube, down, close across it, lift 20 cm. The approach height and the
    lift's speed are drawn from rng, so that demonstrations of one scene differ."""
    lift, arm = env.env, Arm(env, 0)
    cube = lambda: lift.sim.data.body_xpos[lift.cube_body_id].copy()
    x_axis = lift.sim.data.body_xmat[lift.cube_body_id].reshape(3, 3)[:, 0]
    yaw = arm.closing_yaw(x_axis)  # fingers along one of the cube's horizontal axes, the one nearest the hand's
    above = rng.uniform(0.06, 0.12)

    def script():
        yield from arm.move(lambda: cube() + [0, 0, above], yaw, OPEN, tolerance=0.01)
        yield from arm.move(lambda: cube() + [0, 0, 0.002], yaw, OPEN, tolerance=0.005)
        yield from arm.hold(cube() + [0, 0, 0.002], yaw, CLOSED, 10)
        yield from arm.move(cube() + [0, 0, 0.2], yaw, CLOSED, tolerance=0.01, speed=rng.uniform(0.4, 1.0))

    return [arm], [script()]


def can_script(env, rng):
    """The arm's generator for PickPlaceCan: over the can, down, close, up to a carrying height drawn from rng,
    over the can's compartment of the other bin (a few centimetres off its centre, drawn from rng), down to 20 cm
    above its floor, and let go."""
    pp, arm = env.env, Arm(env, 0)
    body = pp.obj_body_id["Can"]
    can = lambda: pp.sim.data.body_xpos[body].copy()
    target = pp.target_bin_placements[pp.object_to_id["can"]].copy()
    carry = rng.uniform(1.0, 1.1)
    drop = target + [rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), 0.2]

    def script():
        yield from arm.move(lambda: can() + [0, 0, 0.1], 0.0, OPEN, tolerance=0.01)
        yield from arm.move(lambda: can() + [0, 0, 0.01], 0.0, OPEN, tolerance=0.006)
        yield from arm.hold(can() + [0, 0, 0.01], 0.0, CLOSED, 10)
        # holding the can, the controller stops a centimetre or two short of a target (gravity against kp 150):
        # carrying waypoints take 3 cm
        yield from arm.move(can() * [1, 1, 0] + [0, 0, carry], 0.0, CLOSED, tolerance=0.03, max_steps=40)
        yield from arm.move(drop * [1, 1, 0] + [0, 0, carry], 0.0, CLOSED, tolerance=0.03, max_steps=40)
        yield from arm.move(drop, 0.0, CLOSED, tolerance=0.03, max_steps=40)
        yield from arm.hold(drop, 0.0, OPEN, 8)
        yield from arm.move(drop + [0, 0, 0.1], 0.0, OPEN, tolerance=0.03, max_steps=20)

    return [arm], [script()]
