"""The scripted Robomimic experts: one arm through its OSC controller (`Arm`), and the scripts of Transport and Tool
Hang (python -m envs.experts.robomimic records their demonstrations; Lift's and Can's are in robomimic_pick.py).

The robomimic human datasets cannot be downloaded here, so the experts read the privileged simulator state (object
poses) and drive each arm through waypoints with the environment's own operational-space controller: at every step
an arm asks for the pose delta to its current waypoint, the position part clipped to the controller's 5 cm and the
rotation part (the axis-angle of R_target R_current^T) to its 0.5 rad, and the gripper command of the waypoint
(-1 open, +1 closed). A waypoint's rotation is either a yaw of the pointing-down hand, so that its fingers close
across the handle it grasps (Transport), or a full rotation matrix (Tool Hang); `Arm.carry` brings a held object
to a pose by moving the hand to desired * held^-1 * hand, re-read from the object's pose at every step. The hand's
pose is read from the simulator's data as the controller will read it (never through a forced controller update,
which runs sim.forward() between steps and changes the trajectory), so that the recorded actions, executed from
the same reset, give back the recorded states exactly. A script
is one Python generator per arm yielding actions; an arm whose generator has ended holds its pose. The arms meet
through flags (the handover).

Transport (both arms, 14-D): robot1 (the far table) picks the trash cube out of the target bin and drops it in the
trash bin (again, up to three times, while the cube is not touching the trash bin's floor), then waits at the
handover point; meanwhile robot0 lifts the lid off the start bin and sets it down on its table, grasps the hammer's
handle a little off its centre, slides it to the middle of the bin (a head lifted from beside a wall catches on
it), lifts it at half speed to just over the walls (1.0 m: higher, this close to its base, robot0's elbow reaches
its joint limit, the hand drifts towards the base and the handle strikes the near wall), and if the hammer is not
in its hand or hangs steeply tilted, sets it down and grasps it again from above (three tries); it turns the
hammer so the handle points along +y and holds it over the gap between the tables, shifted (at most 5 cm) so that
robot1's grasp point lies where it would on a level handle; robot1 grasps the other end of the handle (nearer the
middle when the heavy head is on robot0's side, so that it does not carry the hammer by a long lever), robot0 lets
go and backs off, and robot1 folds back towards its base, carries the hammer over the target bin and drops it.
Measured (`python -m envs.experts.robomimic --task transport --episodes 20 --seed S`): 20 of 20 on seeds 0 to 19,
which it was tuned on (also since the pose is read without sim.forward); before that change, 19 of 20 on the unseen
evaluation seeds 100000 to 100019 and 20 of 20 on 100020 to 100039 (`git show ae17340:RESULTS.md`).

Tool Hang (one arm, 7-D): the arm grasps the frame's grip from above, lifts it, turns it flat about the vertical
and tips it upright (the hand then points along -y, the hook towards +x), carries the frame's tip over the
stand's mount hole, closing the loop on the tip's pose, lowers it 5 cm in and lets go; the frame slides a
centimetre until its top bar rests on a finger, and the open hand lowers it on that finger to just over the
stand's base before backing off (let fall the rest of the way, a frame can land spinning in the mount and be thrown
out of it). It crosses over the frame high, grasps the tool's grip from above, carries the ring flat over
the hook, waits there (up to 3 s) for a frame that jammed on its way down, and lowers the ring around the hook
with its near edge B resting on the bar; then it carries the grip round B, from 90 to 155 degrees in 20 steps,
turning the hand by half as much (the tool pivots in the fingers about this very axis, and B's contact with the
bar turns the ring), so that the ring's far edge swings down past the end of the bar and under it, and lets go:
the tool falls onto the bar and hangs. Measured (`--task toolhang --episodes 20 --seed S`, the pose read without
sim.forward): 20 of 20 on seeds 0 to 19 (tuned on: the frame's lowering on the finger was added for seed 8, the
one failure there before it, 19 of 20) and 50 of 50 on the unseen evaluation seeds 100000 to 100049. Before the
pose was read without sim.forward: 20 of 20 on 0 to 19, 18 of 20 on 100000 to 100019 and 19 of 20 on 100020 to
100039 (`git show ae17340:RESULTS.md`).

Exports: Arm, yaw_rotation, transport_script, toolhang_script, OPEN, CLOSED, POS_STEP, ROT_STEP.
"""
import numpy as np
from scipy.spatial.transform import Rotation

POS_STEP, ROT_STEP = 0.05, 0.5  # the controller's output_max: metres and radians per unit of action
OPEN, CLOSED = -1.0, 1.0


def yaw_rotation(yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class Arm:
    """One arm through its OSC controller: pose() of its grip site, action(target, yaw, grip) -> (7,)."""

    def __init__(self, env, index):
        self.controller = env.env.robots[index].part_controllers["right"]
        self.site = self.controller.sim.model.site_name2id(self.controller.ref_name)
        _, start = self.pose()
        x = start[:, 0] * [1, 1, 0]  # the finger-closing axis of the reset pose, made horizontal
        x /= np.linalg.norm(x)
        self.down = np.stack([x, np.cross([0.0, 0.0, -1.0], x), [0.0, 0.0, -1.0]], 1)  # yaw 0: fingers close along x
        self.grip, self.target = OPEN, None

    def pose(self):
        """The grip site's pose as the controller will read it at the next step. Read from the simulator's data,
        not through controller.update(force=True), which runs sim.forward() between steps and so changes the
        trajectory: recorded actions would then not replay from the recorded start."""
        data, site = self.controller.sim.data, self.site
        return data.site_xpos[site].copy(), data.site_xmat[site].reshape(3, 3).copy()

    def rotation(self, yaw):
        """The target rotation of the grip site: a yaw of the pointing-down hand, or a full rotation matrix."""
        return np.asarray(yaw, float) if np.ndim(yaw) == 2 else yaw_rotation(yaw) @ self.down

    def closing_yaw(self, direction, reference=0.0):
        """The yaw (nearest to reference, modulo pi) at which the fingers close along a horizontal direction."""
        yaw = np.arctan2(direction[1], direction[0]) - np.arctan2(self.down[1, 0], self.down[0, 0])
        return reference + (yaw - reference + np.pi / 2) % np.pi - np.pi / 2

    def action(self, target, yaw, grip, speed=1.0):
        position, rotation = self.pose()
        delta = np.asarray(target, float) - position
        delta *= min(1.0, speed * POS_STEP / (np.linalg.norm(delta) + 1e-12))
        turn = Rotation.from_matrix(self.rotation(yaw) @ rotation.T).as_rotvec()
        turn *= min(1.0, ROT_STEP / (np.linalg.norm(turn) + 1e-12))
        self.grip, self.target = grip, (np.asarray(target, float), yaw)
        return np.concatenate([delta / POS_STEP, turn / ROT_STEP, [grip]])

    def error(self, target, yaw):
        position, rotation = self.pose()
        angle = Rotation.from_matrix(self.rotation(yaw) @ rotation.T).magnitude()
        return np.linalg.norm(np.asarray(target, float) - position), angle

    def move(self, target, yaw, grip, tolerance=0.01, max_steps=120, speed=1.0):
        """Yield actions towards a waypoint (target may be a callable, re-read every step) until within tolerance;
        speed scales the largest step (1: the controller's 5 cm)."""
        for _ in range(max_steps):
            goal = target() if callable(target) else target
            distance, angle = self.error(goal, yaw)
            if distance < tolerance and angle < 0.05:
                return
            yield self.action(goal, yaw, grip, speed)

    def hold(self, target, yaw, grip, steps):
        for _ in range(steps):
            yield self.action(target() if callable(target) else target, yaw, grip)

    def carry(self, held, desired, grip, tolerance=0.005, max_steps=120, speed=1.0, angle=0.05, turn_step=0.5):
        """Yield actions that bring a held object to a pose: held() and desired (or desired()) give the position
        and rotation of one point of the object, now and wanted. Each step moves that point (by at most speed * 5 cm)
        and turns the object about it (by at most turn_step radians), and the hand goes where that puts it, re-read
        from the object's pose at every step, so that the loop closes on the object and corrects its slip in the
        fingers."""
        for _ in range(max_steps):
            (p, R), (p_goal, R_goal) = held(), desired() if callable(desired) else desired
            turn = Rotation.from_matrix(R_goal @ R.T).as_rotvec()
            if np.linalg.norm(p_goal - p) < tolerance and np.linalg.norm(turn) < angle:
                return
            turn = Rotation.from_rotvec(turn * min(1.0, turn_step / (np.linalg.norm(turn) + 1e-12))).as_matrix()
            move = p_goal - p
            move *= min(1.0, speed * POS_STEP / (np.linalg.norm(move) + 1e-12))
            hand, hand_rotation = self.pose()
            yield self.action(p + move + turn @ (hand - p), turn @ hand_rotation, grip, speed=3.0)

    def stay(self):
        if self.target is None:
            position, _ = self.pose()
            self.target = (position, 0.0)
        return self.action(*self.target, self.grip)


def transport_script(env, rng):
    """The two arms' generators for TwoArmTransport (see the module docstring)."""
    transport = env.env.transport
    arm0, arm1 = Arm(env, 0), Arm(env, 1)
    flags = {"holding": False, "grasped": False, "released": False}
    lift = 1.12 + rng.uniform(-0.02, 0.02)
    def head_side():  # +1 when the hammer's head lies towards robot1 along the handle, -1 towards robot0
        head = env.env.sim.data.geom_xpos[env.env.sim.model.geom_name2id("payload_head")]
        return np.sign(np.dot(head - transport.payload_pos, handle_axis()))

    # the hands 12 to 14 cm apart along the handle (towards robot1 positive), each about 0.75 m from its base; robot1,
    # which carries the hammer alone, holds it nearer its centre of mass when the heavy head is on robot0's side
    handover = np.array([0.0, -0.07, 1.05 + rng.uniform(-0.01, 0.01)])
    grasp0, grasp1 = -0.07, 0.07

    def handle_axis():
        axis = Rotation.from_quat(transport.payload_quat).as_matrix()[:, 2]  # the hammer's handle: its local z
        return axis if axis[1] > 0 else -axis  # pointing at robot1

    def on_handle(t):
        return lambda: transport.payload_pos + t * handle_axis()

    if head_side() < 0:
        handover[1], grasp0, grasp1 = -0.06, -0.085, 0.035

    bin_centre = transport.lid_handle_pos.copy()  # the lid starts centred on the start bin

    def hammer_middle():  # the middle of the hammer's extent along its handle, 2.5 cm from the handle's centre
        return transport.payload_pos + 0.025 * Rotation.from_quat(transport.payload_quat).as_matrix()[:, 2]

    def held_by(arm, t):  # the hand within 4 cm of its grasp point t on the handle, the hammer off the bin floor
        return np.linalg.norm(arm.pose()[0] - on_handle(t)()) < 0.04 and transport.payload_pos[2] > 0.9

    def grasp_hammer(tries=3):
        """robot0 grasps the handle, slides the hammer to the middle of the bin (clear of the walls, which catch its
        head when it is lifted from beside one), lifts it, and starts again from above when it is not held or hangs
        steeply tilted in the fingers."""
        for _ in range(tries):
            axis = handle_axis()
            yaw = arm0.closing_yaw(np.cross([0.0, 0.0, 1.0], axis))
            grasp = on_handle(grasp0)
            yield from arm0.move(lambda: grasp() * [1, 1, 0] + [0, 0, 1.02], yaw, OPEN, tolerance=0.02)  # over the wall
            yield from arm0.move(lambda: grasp() + [0, 0, 0.1], yaw, OPEN, tolerance=0.01)
            yield from arm0.move(lambda: grasp() + [0, 0, 0.002], yaw, OPEN, tolerance=0.006)
            yield from arm0.hold(grasp(), yaw, CLOSED, 12)
            hand = arm0.pose()[0] + (bin_centre - hammer_middle()) * [1, 1, 0]
            yield from arm0.move(hand + [0, 0, 0.015], yaw, CLOSED, tolerance=0.01, max_steps=60)
            # straight up, at half speed, and only just over the walls (1.0 m): the hand is near robot0's base here,
            # and higher up (the old 1.12 m) its elbow reaches its joint limit, the hand drifts towards the base and
            # the handle strikes the bin's near wall and is knocked out of the fingers
            yield from arm0.move(hand * [1, 1, 0] + [0, 0, 1.0], yaw, CLOSED, tolerance=0.015, speed=0.5)
            if held_by(arm0, grasp0) and abs(handle_axis()[2]) < 0.35:
                return
            if held_by(arm0, grasp0):  # held but steeply tilted (robot1 could not reach its end): set it back down
                yield from arm0.move(hand * [1, 1, 0] + [0, 0, 0.9], yaw, CLOSED, tolerance=0.015, speed=0.5)
            yield from arm0.hold(arm0.pose()[0], yaw, OPEN, 8)  # dropped: let go and try again from above
            yield from arm0.hold(lambda: arm0.pose()[0], yaw, OPEN, 10)  # the hammer settles

    def robot0():
        handle = transport.lid_handle_pos.copy()
        yaw = arm0.closing_yaw(Rotation.from_quat(transport.lid_handle_quat).as_matrix()[:, 0])
        yield from arm0.move(handle + [0, 0, 0.08], yaw, OPEN)
        yield from arm0.move(handle + [0, 0, 0.003], yaw, OPEN, tolerance=0.006)
        yield from arm0.hold(handle, yaw, CLOSED, 12)
        yield from arm0.move(handle + [0, 0, lift - handle[2]], yaw, CLOSED, tolerance=0.02)
        place = np.array([-0.2 + rng.uniform(-0.02, 0.02), transport.lid_handle_pos[1], 0.86])
        yield from arm0.move(place + [0, 0, lift - place[2]], yaw, CLOSED, tolerance=0.02)
        yield from arm0.move(place, yaw, CLOSED, tolerance=0.015)
        yield from arm0.hold(place, yaw, OPEN, 6)
        yield from arm0.move(place + [0, 0, 0.2], yaw, OPEN, tolerance=0.03)
        yield from grasp_hammer()
        yield from arm0.move(handover + [0, 0, lift - handover[2]], 0.0, CLOSED, tolerance=0.02)
        yield from arm0.move(handover, 0.0, CLOSED, tolerance=0.008)
        yield from arm0.hold(handover, 0.0, CLOSED, 10)  # the hammer stops swinging
        # a hammer that has turned or tilted in the fingers puts robot1's grasp point out of its reach: shift the
        # hand (by at most 5 cm) so that the point lies where it would on a level handle along +y
        hand = arm0.pose()[0]
        off = (grasp1 - grasp0) * np.array([0.0, 1.0, 0.0]) - (on_handle(grasp1)() - hand)
        hand = handover + np.clip(off, -0.05, 0.05)
        yield from arm0.move(hand, 0.0, CLOSED, tolerance=0.008, max_steps=40)
        flags["holding"] = True
        while not flags["grasped"]:
            yield arm0.action(hand, 0.0, CLOSED)
        yield from arm0.hold(hand, 0.0, OPEN, 15)  # fingers wide open before leaving the handle
        yield from arm0.move(hand + [0, 0, 0.08], 0.0, OPEN, tolerance=0.02)
        flags["released"] = True
        yield from arm0.move(hand + [0, -0.15, 0.1], 0.0, OPEN, tolerance=0.03)

    def robot1():
        for attempt in range(3):  # again if the cube did not land in the trash bin
            trash = transport.trash_pos.copy()
            yaw = arm1.closing_yaw(Rotation.from_quat(transport.trash_quat).as_matrix()[:, 0])
            if attempt:
                yield from arm1.move(trash * [1, 1, 0] + [0, 0, lift], yaw, OPEN, tolerance=0.02)
            yield from arm1.move(trash + [0, 0, 0.1], yaw, OPEN)
            yield from arm1.move(trash + [0, 0, 0.0], yaw, OPEN, tolerance=0.006)
            yield from arm1.hold(trash, yaw, CLOSED, 10)
            yield from arm1.move(trash + [0, 0, lift - trash[2]], yaw, CLOSED, tolerance=0.02)
            over = transport.trash_bin_pos + [0, 0, lift - transport.trash_bin_pos[2]]
            yield from arm1.move(over, yaw, CLOSED, tolerance=0.02)
            yield from arm1.hold(over, yaw, OPEN, 8)
            yield from arm1.hold(over, yaw, OPEN, 12)  # the cube lands and settles
            if transport.trash_in_trash_bin:
                break
        wait = handover + [0, 0.25, 0.15]  # clear of the hammer that robot0 brings
        yield from arm1.move(wait, 0.0, OPEN, tolerance=0.02)
        while not flags["holding"]:
            yield arm1.action(wait, 0.0, OPEN)
        grasp = on_handle(grasp1)
        yield from arm1.move(lambda: grasp() + [0, 0, 0.05], 0.0, OPEN, tolerance=0.01)
        yield from arm1.move(lambda: grasp() + [0, 0, 0.002], 0.0, OPEN, tolerance=0.006)
        yield from arm1.hold(grasp, 0.0, CLOSED, 12)
        flags["grasped"] = True
        while not flags["released"]:
            yield arm1.action(grasp(), 0.0, CLOSED)
        bin_top = transport.target_bin_pos + [0, 0, lift - transport.target_bin_pos[2]]
        yield from arm1.move([0.0, 0.3, handover[2] + 0.03], 0.0, CLOSED, tolerance=0.03)  # back towards its base first
        yield from arm1.move(bin_top, 0.0, CLOSED, tolerance=0.02)
        yield from arm1.move(bin_top - [0, 0, 0.12], 0.0, CLOSED, tolerance=0.02)
        yield from arm1.hold(bin_top - [0, 0, 0.12], 0.0, OPEN, 10)
        yield from arm1.move(bin_top, 0.0, OPEN, tolerance=0.03)

    return [arm0, arm1], [robot0(), robot1()]


def toolhang_script(env, rng):
    """The arm's generator for ToolHang (see the module docstring): the frame into the stand, then the tool onto
    the frame's hook. It draws nothing from rng: the scene's own randomness varies the demonstrations.
    Measured (the pose read without sim.forward): 20 of 20 on seeds 0 to 19 (tuned on) and 50 of 50 on the unseen
    100000 to 100049; before the frame was lowered on the finger, 19 of 20 on 0 to 19 (seed 8: the frame, let fall
    from 5 cm in, landed spinning in the mount and was thrown out of it). Before the pose was read without
    sim.forward: 20 of 20 on 0 to 19, 18 of 20 on 100000 to 100019, 19 of 20 on 100020 to 100039, 49 of 50 on 0 to
    49, the failures (traced then, not seen since) of two kinds: the frame jammed high in the mount and did not free
    itself in the 3 s wait, so the ring went onto a hook that was not where the frame ends up (100005, 100024); or
    the frame was in place but the ring's far edge caught at the end of the bar instead of swinging under it
    (100004, 43)."""
    th, arm = env.env, Arm(env, 0)
    model, data = th.sim.model, th.sim.data
    names = ("frame_tip_site", "frame_hang_site", "frame_intersection_site", "tool_hole1_center")
    site = {name: model.site_name2id(name) for name in names}
    frame_body, tool_body = th.obj_body_id["frame"], th.obj_body_id["tool"]
    grip_offset = model.geom_pos[model.geom_name2id("frame_grip_frame")].copy()  # in the frame's body
    up, down = np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0])
    transit = 1.25  # the hand's height when it crosses over the standing frame

    def site_pose(name):
        return data.site_xpos[site[name]].copy(), data.site_xmat[site[name]].reshape(3, 3).copy()

    def frame_grip():
        return data.xpos[frame_body] + data.xmat[frame_body].reshape(3, 3) @ grip_offset

    hole = np.array([data.geom_xpos[model.geom_name2id(f"stand_wall{i}")] for i in range(4)]).mean(0)
    hole[2] = data.site_xpos[model.site_name2id("stand_mount_site")][2]  # the top of the mount's walls
    # the frame upright with its hook towards +x (away from the robot): its local x, from the hook to the rod,
    # along -x; with the hook towards -x or +y the tool's turn onto the bar, or with it towards -y the frame's
    # insertion, needs the hand close in front of the robot's base, where the elbow reaches its joint limit
    bar = np.array([-1.0, 0.0, 0.0])
    frame_up = np.stack([bar, np.cross(up, bar), up], 1)

    def frame_stage():
        R = data.xmat[frame_body].reshape(3, 3)
        yaw = arm.closing_yaw(np.cross(up, R[:, 2]))  # fingers across the grip's axis (the frame's local z)
        yield from arm.move(lambda: frame_grip() + [0, 0, 0.08], yaw, OPEN, tolerance=0.01)
        yield from arm.move(lambda: frame_grip() + [0, 0, 0.003], yaw, OPEN, tolerance=0.005)
        yield from arm.hold(frame_grip() + [0, 0, 0.003], yaw, CLOSED, 12)
        yield from arm.move(arm.pose()[0] * [1, 1, 0] + [0, 0, 1.15], yaw, CLOSED, tolerance=0.02)
        # upright, the hand points along -y with its fingers closing along the bar: first turn the frame flat
        # about the vertical (the hand pointing down, its fingers along the bar), then tip it up about the bar
        # (the geodesic straight there swings the wrist into its limits)
        hand = arm.pose()
        upright = frame_up @ data.xmat[frame_body].reshape(3, 3).T @ hand[1]
        flat = np.stack([upright[:, 0], np.cross(down, upright[:, 0]), down], 1)
        yield from arm.move(hand[0], flat, CLOSED, tolerance=0.02, max_steps=40)
        tip = lambda: site_pose("frame_tip_site")
        yield from arm.carry(tip, (hole + [0, 0, 0.06], frame_up), CLOSED, tolerance=0.01, angle=0.05)
        yield from arm.carry(tip, (hole + [0, 0, 0.015], frame_up), CLOSED, tolerance=0.002, angle=0.02, speed=0.3)
        # 5 cm in (held deeper, the rod jams in the mount); let go, and it slides down to the stand's base
        yield from arm.carry(tip, (hole - [0, 0, 0.05], frame_up), CLOSED, tolerance=0.004, angle=0.05, speed=0.2,
                             max_steps=40)
        hand = arm.pose()
        yield from arm.hold(hand[0], hand[1], OPEN, 10)
        # the frame slides a centimetre and its top bar comes to rest on a finger: lower the open hand with it until
        # the tip is just over the stand's base (when the hand backed off at once, the finger dragged the bar, and the
        # frame fell the rest of the way, landed spinning in the mount and was thrown out of it: seed 8)
        drop = max(0.0, data.site_xpos[site["frame_tip_site"]][2] - (hole[2] - 0.135))
        low = hand[0] - [0, 0, drop]
        yield from arm.move(low, hand[1], OPEN, tolerance=0.005, speed=0.15, max_steps=40)
        yield from arm.move(low - 0.1 * hand[1][:, 2], hand[1], OPEN, tolerance=0.02)  # back off the rod
        yield from arm.move(arm.pose()[0] * [1, 1, 0] + [0, 0, transit], hand[1], OPEN, tolerance=0.03)

    ring = lambda: site_pose("tool_hole1_center")
    tool_grip = lambda: data.xpos[tool_body].copy()

    def hook_pose(alpha):
        """The pose of the ring (its centre and the tool's rotation) while it is hooked on: alpha 90 degrees, lying
        flat around the hook, the handle pointing away from the rod along the bar; 180, hanging with its axis
        along the bar and the handle down. In between it turns about its edge B, opposite the handle, which rests
        on the bar 17 mm in from its end."""
        hang, _ = site_pose("frame_hang_site")
        along = data.site_xpos[site["frame_intersection_site"]] - hang
        along /= np.linalg.norm(along)
        side = np.cross(up, along)
        side /= np.linalg.norm(side)
        over = np.cross(along, side)
        B = hang + 0.017 * along + 0.008 * over
        axis = np.cos(alpha) * along + np.sin(alpha) * over
        handle = -np.sin(alpha) * along + np.cos(alpha) * over
        return B + 0.0129 * handle, np.stack([handle, np.cross(axis, handle), axis], 1)  # 12.9 mm: the ring's radius

    def tool_stage():
        R = data.xmat[tool_body].reshape(3, 3)
        yaw = arm.closing_yaw(np.cross(up, R[:, 0]))  # fingers across the handle (the tool's local x)
        yield from arm.move(tool_grip() * [1, 1, 0] + [0, 0, transit], yaw, OPEN, tolerance=0.03)
        yield from arm.move(lambda: tool_grip() + [0, 0, 0.1], yaw, OPEN, tolerance=0.01)
        yield from arm.move(lambda: tool_grip() + [0, 0, 0.004], yaw, OPEN, tolerance=0.005)
        yield from arm.hold(tool_grip() + [0, 0, 0.004], yaw, CLOSED, 12)
        yield from arm.move(arm.pose()[0] * [1, 1, 0] + [0, 0, 1.15], yaw, CLOSED, tolerance=0.02)
        above = lambda: (hook_pose(np.pi / 2)[0] + [0, 0, 0.04], hook_pose(np.pi / 2)[1])
        yield from arm.carry(ring, above, CLOSED, tolerance=0.01, angle=0.05)
        yield from arm.carry(ring, above, CLOSED, tolerance=0.002, angle=0.02, speed=0.3, max_steps=40)
        for _ in range(60):  # a frame that jammed on its way down to the stand's base usually frees itself
            if th._check_frame_assembled():
                break
            yield arm.stay()
        yield from arm.carry(ring, lambda: hook_pose(np.pi / 2), CLOSED, tolerance=0.002, angle=0.02, speed=0.2,
                             max_steps=40)
        # the tool pivots freely in the fingers about their closing axis, which is the axis of this turn: so rather
        # than close the loop on the ring, the hand carries the grip round B (3.25 degrees a step) turning by half
        # as much itself, and B's contact with the bar turns the ring; at 155 degrees the ring's far edge is under
        # the bar, and the hand lets go
        hand, grip, (centre, R90) = arm.pose(), tool_grip(), hook_pose(np.pi / 2)
        pivot = centre - 0.0129 * R90[:, 0]
        for alpha in np.linspace(np.pi / 2, np.radians(155.0), 21)[1:]:
            centre, R = hook_pose(alpha)
            turn = Rotation.from_matrix(R @ R90.T)
            target = centre - 0.0129 * R[:, 0] + turn.apply(grip - pivot)  # where the grip goes, round B
            hand_turn = Rotation.from_rotvec(0.5 * turn.as_rotvec()).as_matrix()
            yield from arm.move(target + hand_turn @ (hand[0] - grip), hand_turn @ hand[1], CLOSED, tolerance=0.004,
                                max_steps=4)
        yield from arm.hold(arm.target[0], arm.target[1], CLOSED, 8)
        hand = arm.pose()
        yield from arm.hold(hand[0], hand[1], OPEN, 10)
        away = site_pose("frame_hang_site")[0] - data.site_xpos[site["frame_intersection_site"]]
        away = away * [1, 1, 0] / np.linalg.norm(away * [1, 1, 0])
        yield from arm.move(hand[0] + 0.06 * away + [0, 0, 0.06], hand[1], OPEN, tolerance=0.02)  # up, off the end

    def script():
        yield from frame_stage()
        yield from tool_stage()

    return [arm], [script()]

