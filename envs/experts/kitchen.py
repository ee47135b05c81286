"""A scripted end-effector expert for Franka Kitchen and the offline generator of its demonstrations.

    python -m envs.experts.kitchen [--episodes 40] [--seed 0] [--out data/kitchen_expert.hdf5] [--eval-episodes 50]

How the expert works. It plans in end-effector space, from the positions of the model's object sites, bodies
and joint anchors read at the start of each subtask, and commands poses through KitchenPoseEnv (differential
IK every control step). A "grasp point" 3 cm ahead of the `end_effector` site lies between the fingertips.
Each subtask is a short list of waypoints for that grasp point (position, orientation, finger opening,
duration), joined by straight lines and spherical interpolation of the orientation, travelled at the
episode's speed and at most 0.1 rad of turn of the hand per step. The hand travels to a point 12 cm in front
of the object and waits there until it is within 8 mm of it (at most 10 steps; the arm lags its commands),
then goes in slowly (8 steps) and waits again, so that it arrives square on. The first four plans point the
fingers into the kitchen (approach +y, opening along x):
- bottom burner and top burner: open fingers around the knob's grip (`knob2_site`, `knob4_site`), close,
  turn the hand about the knob's axis (+y) by 1.1 rad (the subtask needs the knob past -0.58 rad about
  its axis, -y), open, back off;
- light switch: closed fingers 7 cm to the right of the lever (`light_site`), then a sweep to the left
  along the circle about the switch's hinge (its joint anchor) by 0.75 rad (it needs 0.39);
- slide cabinet: open fingers around the lower half of the slide door's vertical handle (`slide_site`),
  close, 0.2 m along +x (it needs 0.07 m), open, back off;
- microwave: open fingers around the door's vertical handle (`microhandle_site`), the hand's approach the
  door's normal tipped 0.5 rad down (the handle is 0.87 m from the shoulder, at the edge of the reach) and
  turned 0.3 rad towards the hinge; close, then carry the handle round the hinge (the `microwave` joint's
  anchor) by 0.9 rad, 0.2 rad of it slowly, holding the hand's orientation while the door turns under it, so
  that the finger on the door's free side comes to lie behind the handle and the pull presses on it more and
  more: a hook, not friction alone (the subtask needs -0.45 rad, its goal is -0.75); open, back off. A grasp
  that turned with the door was held by friction only and slid off at -0.15 to -0.3 rad; fingers hooked
  behind the handle along the door do not fit: the handle stands 0.038 m off the door, the hand is 0.21 m
  wide along its fingers' opening;
- kettle: closed fingers, sloping 0.25 rad down, into the arch under the kettle's handle (`kettle_site`; the
  arch is 0.11 m tall and 0.14 m wide), up 0.085 m (0.035 m to meet the handle, then 0.05 m off the
  stove), carried to the task's goal position (kitchen.goal["kettle"], the top left burner) less 0.03 m, as
  it slides on when set down, down again and out of the arch: the kettle hangs on the fingers, no grip;
- hinge cabinet (its right door, the `right_hinge_cabinet` joint that the goal of 1.45 rad names; gymnasium-
  robotics' table calls it the left cabinet): as the microwave, with the hand pointing +y tipped 0.2 rad up
  (the handle, `hinge_site2`, is 2.6 m up) and the handle 0.025 m nearer the palm than the grasp point, so
  that it has further to slide; round the hinge by 1.4 rad, 0.2 of it slowly; the door ends at 1.32 to
  1.35 rad (the subtask needs 1.15). A grasp that turned with the door, from its hinge side, opened it 0.2
  to 0.5 rad: the arm, near the end of its reach there, lagged the circle by up to 0.14 m.
Tasks and orders. Each episode does four of the seven subtasks (PLANNED). TASK_SETS holds D4RL's two sets
first ("complete", which kitchen-partial shares: microwave, kettle, light switch, slide cabinet; "mixed":
microwave, kettle, bottom burner, light switch), then every other set of four but the four that hold all of
microwave, kettle and hinge cabinet (LONG: 60 to 80 steps each with their travel; with a fourth subtask they
overran the 280 steps): 31 sets. Episode seed s does set TASK_SETS[s % 31], so any 31 consecutive seeds cover
every set (the default 40 episodes do the D4RL sets twice each), in an order drawn from s uniformly among those
that keep BEFORE (draw_order: 24, or 12 or 8 where BEFORE applies); the data are multimodal. BEFORE puts the
slide cabinet and the top burner before the hinge cabinet: its open right door holds its handle at x = -0.19 m,
2.42 m up and more, in the path of the 0.21 m wide hand to the slide cabinet's handle (x = -0.11) and over the
top knob (without it, 5 of 5 slide cabinets and 2 of 3 top burners done after the hinge cabinet failed).
Nothing else is ruled out: each plan starts from wherever the last left the hand, and the open microwave door
and the moved kettle stay out of the other plans' way. The seed also draws the travel speed (+-20% about
0.036 m a step) and offsets of the approach points (up to 4 mm; 2 mm at the knobs). The environment's
observation noise (kitchen.NOISE_RATIO, 0.1: up to 0.01 rad on each joint) acts through the measured joints
that the controller starts from; the hand holds a pose to 3 mm (std). The episode ends 8 steps after the last
subtask's plan has run, or at 280 steps; the burners and the light switch take 35 to 60 steps, so an episode
with two LONG subtasks may finish its last at step 275.

Measured at the default noise with `python -m envs.experts.kitchen` (its defaults; 724 s for the 90 episodes
on one shared CPU core): the 40 recorded episodes (seeds 0..39) all complete their four subtasks, each subtask
in every episode that asks for it (microwave 25, kettle 22, bottom burner 25, top burner 25, light switch 23,
slide cabinet 23, hinge cabinet 17), in 219 to 280 steps (250 on average); on the evaluation seeds
100000..100049, 49 of 50 do (98%): p1 = p2 = p3 = 1.00, p4 = 0.98, the miss a hinge cabinet (23 of 24).

Against D4RL's human demonstrations (relay-policy-learning's teleoperated play, joint-velocity actions):
kitchen-complete's demonstrations do its four subtasks in one order (microwave, kettle, light switch, slide
cabinet); ours draw the orders of 31 sets uniformly, never all three LONG subtasks in one episode nor the slide
cabinet or the top burner after the hinge cabinet, open both doors and carry the kettle by scripted hooks (a
hand held still while the door turns under it, fingers under the kettle's handle) rather than a human's grasps,
and record commanded poses.

Demonstrations are recorded as minari records Franka Kitchen, with our actions: at each step the 59-number
observation before the step and the pose commanded (9 numbers on A = R^3 x S^3 x R^2, kitchen_data.to_action),
written as episode_N/{observations/observation (T+1, 59), actions (T, 9), rewards, terminations,
truncations} to an hdf5 file, atomically (a temporary file, then a rename); the file's attrs hold the
TASK_SETS (task_sets, one "a, b, c, d" string each), each episode's its seed, task_set (an index into them),
order and completed subtasks. Episode e starts from reset(seed = seed + e); evaluation seeds start at 100000.

Exports: PLANNED, D4RL_TASK_SETS, LONG, TASK_SETS, BEFORE, about_axis, circle, hand, Expert, draw_order,
expert_episode, run, generate, report, Args, main.
"""
import dataclasses
import io
import itertools
import pathlib
import time

import mujoco
import numpy as np

from atomic import write_atomically
from envs.kitchen import EVAL_SEED, EVAL_STEPS, KitchenPoseEnv
from envs.kitchen_control import FINGER_MAX, quat_multiply
from envs.kitchen_data import to_action

GRASP_DEPTH = 0.03  # grasp point ahead of the site along its approach axis
FORWARD = np.array([0.5, -0.5, -0.5, -0.5])  # site axes: x = world z, y = world x, z (approach) = world y
OPEN, CLOSED = FINGER_MAX, 0.0
SETTLE = -1  # a waypoint's steps: travel there, then hold until the hand is within SETTLE_TOLERANCE of it
APPROACH, APPROACH_STEPS = -2, 8  # or: go there slowly, in APPROACH_STEPS, then hold as SETTLE does
SETTLE_TOLERANCE, SETTLE_STEPS = 0.008, 10  # metres; the most steps to hold
HOLD_STEPS = 8  # steps recorded at rest after the last subtask, before the episode ends
SPEED = 0.036  # metres of the grasp point per control step (0.45 m/s)
TURN_SPEED = 0.1  # radians of the hand per control step at most, when travelling
MICROWAVE_PITCH, MICROWAVE_YAW = 0.5, 0.3  # rad: the hand's approach, tipped down and turned off the door's normal
MICROWAVE_ANGLE = 0.9  # rad the handle is carried round the hinge (the subtask needs 0.45, its goal is 0.75)
HINGE_PITCH, HINGE_DEPTH = -0.2, 0.025  # rad the hand tips up; metres the handle sits nearer the palm
HINGE_ANGLE = 1.4  # rad the handle is carried round the hinge (the subtask needs 1.15, its goal is 1.45)
KETTLE_PITCH = 0.25  # rad the fingers slope down through the handle's arch
PLANNED = ("microwave", "kettle", "bottom burner", "top burner", "light switch", "slide cabinet", "hinge cabinet")
D4RL_TASK_SETS = {"complete": ("microwave", "kettle", "light switch", "slide cabinet"),  # kitchen-partial's too
                  "mixed": ("microwave", "kettle", "bottom burner", "light switch")}
BEFORE = (("slide cabinet", "hinge cabinet"), ("top burner", "hinge cabinet"))  # (first, then): see the docstring
LONG = {"microwave", "kettle", "hinge cabinet"}  # 60 to 80 steps each: no set holds all three (280 steps)
TASK_SETS = (*D4RL_TASK_SETS.values(), *(s for s in itertools.combinations(PLANNED, 4) if not LONG <= set(s)
                                         and set(s) not in map(set, D4RL_TASK_SETS.values())))


def about_axis(axis, angle):
    """The unit quaternion of a rotation by angle about a unit axis."""
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * np.asarray(axis, float)])


def rotate(q, v):
    """v (3,) turned by the unit quaternion q."""
    return quat_multiply(quat_multiply(q, np.concatenate([[0.0], v])), q * [1, -1, -1, -1])[1:]


def circle(centre, axis, point, angle, steps):
    """The points (3,) that turn point by angle about the line through centre along axis, in `steps` equal steps."""
    return [centre + rotate(about_axis(axis, a), point - centre) for a in np.linspace(0, angle, steps + 1)[1:]]


def hand(approach, opening):
    """The quaternion of the hand whose fingers point along `approach` and open along `opening` (its site's z and y)."""
    z = np.asarray(approach, float) / np.linalg.norm(approach)
    y = np.asarray(opening, float) - np.dot(opening, z) * z
    y /= np.linalg.norm(y)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.column_stack([np.cross(y, z), y, z]).ravel())
    return quat


def slerp(a, b, tau):
    if np.dot(a, b) < 0:
        b = -b
    theta = np.arccos(np.clip(np.dot(a, b), -1, 1))
    if theta < 1e-9:
        return a
    return (np.sin((1 - tau) * theta) * a + np.sin(tau * theta) * b) / np.sin(theta)


class Expert:
    """The scripted expert of one episode: act(env) -> the next commanded action (9,) on A."""

    def __init__(self, rng, order):
        self.rng, self.order = rng, list(order)
        self.speed = SPEED * rng.uniform(0.8, 1.2)
        self.queue, self.last = [], None  # waypoints still to run; the last commanded (point, quat, fingers)
        self.progress, self.settle = 0, False

    @property
    def done(self):
        """Whether every subtask of the plan has been run."""
        return not self.queue and not self.order

    def jitter(self, scale=0.004):
        return self.rng.uniform(-scale, scale, 3)

    def arc(self, centre, axis, start_point, start_quat, angle, steps, fingers):
        """Waypoints that turn the grasp point and the hand by `angle` about the line through centre along axis."""
        return [(centre + rotate(about_axis(axis, a), start_point - centre),
                 quat_multiply(about_axis(axis, a), start_quat), fingers, 1)
                for a in np.linspace(0, angle, steps + 1)[1:]]

    def plan(self, env, task):
        """The waypoints (grasp point, quaternion, fingers, steps) of one subtask; steps 0 travels at the episode's
        speed, SETTLE travels and then holds until the hand is there, APPROACH goes in slowly and holds."""
        back = np.array([0.0, -0.12, 0.0])
        if task == "slide cabinet":
            handle = env.site("slide_site") + [0.0, 0.0, -0.09] + self.jitter()
            pulled = handle + [0.2, 0.0, 0.0]
            return [(handle + back, FORWARD, OPEN, SETTLE), (handle, FORWARD, OPEN, APPROACH),
                    (handle, FORWARD, CLOSED, 4),
                    (pulled, FORWARD, CLOSED, 0), (pulled, FORWARD, OPEN, 3), (pulled + back, FORWARD, OPEN, 0)]
        if task == "light switch":
            lever = env.site("light_site") + self.jitter()
            hinge = env.data.joint("light_switch").xanchor.copy()
            start = lever + [0.07, -0.01, 0.0]
            sweep = self.arc(hinge, [0, 0, 1], start, FORWARD, -0.75, 14, CLOSED)
            return [(start + back, FORWARD, CLOSED, SETTLE), (start, FORWARD, CLOSED, APPROACH),
                    *[(p, FORWARD, f, n) for p, _, f, n in sweep], (sweep[-1][0] + back, FORWARD, CLOSED, 0)]
        if task in ("bottom burner", "top burner"):
            knob = env.site("knob2_site" if task == "bottom burner" else "knob4_site") + self.jitter(0.002)
            turn = self.arc(knob, [0, 1, 0], knob, FORWARD, 1.1, 12, CLOSED)
            end_quat = turn[-1][1]
            return [(knob + back, FORWARD, OPEN, SETTLE), (knob, FORWARD, OPEN, APPROACH), (knob, FORWARD, CLOSED, 4),
                    *[(knob, q, f, n) for _, q, f, n in turn], (knob, end_quat, OPEN, 3),
                    (knob + back, end_quat, OPEN, 0)]
        if task == "microwave":
            return self.microwave(env)
        if task == "kettle":
            return self.kettle(env)
        if task == "hinge cabinet":
            return self.hinge_cabinet(env)
        raise ValueError(f"the expert has no plan for {task!r}")

    def microwave(self, env):
        """Fingers closed on the door's vertical handle, carried round the hinge with the hand's orientation held."""
        door = env.data.body("microdoorroot").xmat.reshape(3, 3)
        ux, uy, up = door[:, 0], door[:, 1], np.array([0.0, 0, 1])  # ux: hinge to handle; uy: into the door
        hinge = env.data.joint("microwave").xanchor.copy()
        handle = env.site("microhandle_site") + self.jitter()
        flat = np.cos(MICROWAVE_YAW) * uy - np.sin(MICROWAVE_YAW) * ux
        a = np.cos(MICROWAVE_PITCH) * flat - np.sin(MICROWAVE_PITCH) * up
        q = hand(a, np.cos(MICROWAVE_YAW) * ux + np.sin(MICROWAVE_YAW) * uy)
        start = circle(hinge, up, handle, -0.2, 8)  # slowly while the grip takes hold
        pull = circle(hinge, up, start[-1], 0.2 - MICROWAVE_ANGLE, 14)
        return [(handle - 0.12 * a, q, OPEN, SETTLE), (handle, q, OPEN, APPROACH), (handle, q, CLOSED, 5),
                *[(p, q, CLOSED, 1) for p in start + pull], (pull[-1], q, OPEN, 3), (pull[-1] - 0.08 * a, q, OPEN, 0)]

    def hinge_cabinet(self, env):
        """Fingers closed on the right door's vertical handle, carried round its hinge with the hand held still."""
        hinge = env.data.joint("right_hinge_cabinet").xanchor.copy()
        up = np.array([0.0, 0, 1])
        a = np.array([0.0, np.cos(HINGE_PITCH), -np.sin(HINGE_PITCH)])
        q = hand(a, [1.0, 0, 0])
        handle = env.site("hinge_site2") + HINGE_DEPTH * a + self.jitter()
        start = circle(hinge, up, handle, 0.2, 8)  # slowly while the grip takes hold
        pull = circle(hinge, up, start[-1], HINGE_ANGLE - 0.2, 15)
        return [(handle - 0.12 * a, q, OPEN, SETTLE), (handle, q, OPEN, APPROACH), (handle, q, CLOSED, 5),
                *[(p, q, CLOSED, 1) for p in start + pull], (pull[-1], q, OPEN, 3), (pull[-1] - 0.08 * a, q, OPEN, 0)]

    def kettle(self, env):
        """Closed fingers through the arch under the kettle's handle, lift it by the handle, carry, set it down."""
        handle = env.site("kettle_site") + self.jitter()
        body, goal = env.data.joint("kettle").qpos[:3], env.kitchen.goal["kettle"][:3]
        a = np.array([0.0, np.cos(KETTLE_PITCH), -np.sin(KETTLE_PITCH)])
        q = hand(a, [1.0, 0, 0])
        under = handle + [0, 0.02, -0.085]  # the arch is 0.11 m tall under the handle's axis, 0.14 m wide
        lift = np.array([0, 0, 0.085])  # 0.035 m to meet the handle, then 0.05 m off the stove
        carry = np.r_[goal[:2] - body[:2], 0] - [0, 0.03, 0]  # a little short: it slides on when set down
        return [(under - 0.12 * a, q, CLOSED, SETTLE), (under, q, CLOSED, 8), (under + lift, q, CLOSED, 6),
                (under + lift + 0.8 * carry, q, CLOSED, 16), (under + lift + carry, q, CLOSED, 6),
                (under + carry, q, CLOSED, 6), (under + carry - 0.12 * a, q, CLOSED, 0)]

    def act(self, env):
        if self.last is None:
            position, quat = env.ee_pose()
            self.last = (position + GRASP_DEPTH * rotate(quat, [0, 0, 1.0]), quat, OPEN)
        while not self.queue and self.order:
            self.queue = self.plan(env, self.order.pop(0))
        if self.queue:
            point, quat, fingers, steps = self.queue[0]
            start_point, start_quat, start_fingers = self.last
            settle = steps in (SETTLE, APPROACH)
            if steps <= 0:  # travel at the episode's speed, or approach slowly
                turn = 2 * np.arccos(min(1.0, abs(np.dot(quat, start_quat))))
                steps = APPROACH_STEPS if steps == APPROACH else max(
                    1, int(np.ceil(np.linalg.norm(point - start_point) / self.speed)), int(np.ceil(turn / TURN_SPEED)))
                self.queue[0] = (point, quat, fingers, steps + SETTLE_STEPS if settle else steps)
                self.settle = settle
                steps = self.queue[0][3]
            self.progress += 1
            travel = steps - SETTLE_STEPS if self.settle else steps
            tau = min(1.0, self.progress / travel)
            command = (start_point + tau * (point - start_point), slerp(start_quat, quat, tau),
                       start_fingers + tau * (fingers - start_fingers))
            position, hand = env.ee_pose()
            arrived = np.linalg.norm(position + GRASP_DEPTH * rotate(hand, [0, 0, 1.0]) - point) < SETTLE_TOLERANCE
            if self.progress >= steps or (self.settle and tau == 1.0 and arrived):
                self.queue.pop(0)
                self.progress, self.settle, self.last = 0, False, (point, quat, fingers)
        else:
            command = self.last
        point, quat, fingers = command
        return to_action(point - GRASP_DEPTH * rotate(quat, [0, 0, 1.0]), quat, [fingers, fingers])


def draw_order(style_seed):
    """The subtasks of an episode, in the order the expert does them, and the rng that draws the rest of its
    style: task set TASK_SETS[style_seed % 31] (so seeds 0..30 cover every set, the D4RL ones first), order one
    of its 24 orders that keep BEFORE (12 or 8 where it applies), uniformly."""
    rng = np.random.default_rng(style_seed)
    tasks = TASK_SETS[style_seed % len(TASK_SETS)]
    while True:  # uniform over the orders that keep BEFORE
        order = tuple(tasks[i] for i in rng.permutation(len(tasks)))
        if all(order.index(first) < order.index(then) for first, then in BEFORE if {first, then} <= set(order)):
            return order, rng


def expert_episode(seed, style_seed=None, max_steps=EVAL_STEPS, env=None):
    """One expert episode from reset(seed), in the style drawn from style_seed (default: seed):
    (observations (T+1, 59), actions (T, 9), rewards (T,), completed subtasks, order)."""
    env = env or KitchenPoseEnv(max_steps=max_steps)
    env.reset(seed=seed)
    order, rng = draw_order(seed if style_seed is None else style_seed)
    expert = Expert(rng, order)
    observations, actions, rewards, idle = [env.raw.copy()], [], [], 0
    for _ in range(max_steps):
        action = expert.act(env)
        _, reward, terminated, truncated, info = env.step(action)
        observations.append(env.raw.copy()), actions.append(action), rewards.append(reward)
        idle += expert.done
        if terminated or truncated or idle > HOLD_STEPS:
            break
    return np.array(observations), np.array(actions), np.array(rewards), info["completed"], order


def run(seeds, progress=True, desc="expert episodes"):
    """expert_episode of each seed, on one environment."""
    from tqdm import tqdm

    env = KitchenPoseEnv()
    return [expert_episode(s, env=env) for s in tqdm(seeds, desc=desc, unit="episode", disable=not progress)]


def generate(path, episodes=40, seed=0, progress=True, records=None):
    """Run the expert on episodes seed .. seed + episodes - 1 (or take their records) and write them atomically to
    path (minari's hdf5 layout); returns the number of subtasks each episode completed."""
    import h5py

    path = pathlib.Path(path)
    records = records or run(range(seed, seed + episodes), progress, f"expert demonstrations -> {path}")

    def write(f):
        buffer = io.BytesIO()
        with h5py.File(buffer, "w") as h5:
            h5.attrs["source"] = "envs/experts/kitchen.py"
            h5.attrs["actions"] = "pose"  # kitchen_data.to_action of the commanded pose, not joint velocities
            h5.attrs["task_sets"] = [", ".join(tasks) for tasks in TASK_SETS]
            for e, (obs, actions, rewards, completed, order) in enumerate(records):
                group = h5.create_group(f"episode_{e}")
                group.create_dataset("observations/observation", data=obs)
                group.create_dataset("actions", data=actions)
                group.create_dataset("rewards", data=rewards)
                group.create_dataset("terminations", data=np.zeros(len(actions), bool))
                group.create_dataset("truncations", data=np.arange(1, len(actions) + 1) == len(actions))
                group.attrs.update(seed=seed + e, task_set=TASK_SETS.index(tuple(sorted(order, key=PLANNED.index))),
                                   order=list(order), completed=list(completed) or [""])
        f.write(buffer.getvalue())

    write_atomically(path, write)
    return np.array([len(r[3]) for r in records])


def report(records, name):
    """Lines that score the records: the share completing all four of their own subtasks, each subtask's rate
    where it was asked for, and p1..p4 (the share completing at least n of the seven)."""
    done = [set(order) <= set(completed) for *_, completed, order in records]
    asked = {t: [t in c for *_, c, o in records if t in o] for t in PLANNED}
    counts = np.array([len(c) for *_, c, _ in records])
    return [f"{name}: {len(records)} episodes, {100 * np.mean(done):.1f}% complete all four of their subtasks; "
            + " ".join(f"p{n} {np.mean(counts >= n):.2f}" for n in range(1, 5)),
            "  per subtask: " + ", ".join(f"{t} {100 * np.mean(v):.0f}% of {len(v)}" for t, v in asked.items() if v)]


def record_default(task, options):
    """The Task's hook: record the default demonstrations at options.data on first use."""
    generate(options.data)


@dataclasses.dataclass
class Args:
    episodes: int = 40
    """episodes to record"""
    seed: int = 0
    """seed of the first episode (episode e starts from reset(seed + e))"""
    out: str = "data/kitchen_expert.hdf5"
    """dataset file"""
    eval_episodes: int = 50
    """expert episodes on the evaluation seeds 100000 + i to score (p1..p4) after recording; 0: none"""


def main(argv=None):
    import cli

    args = cli.parse(Args, argv, description=__doc__)
    start = time.time()
    records = run(range(args.seed, args.seed + args.episodes), desc=f"expert demonstrations -> {args.out}")
    generate(args.out, seed=args.seed, records=records)
    lines = report(records, f"recorded (seeds {args.seed}..{args.seed + args.episodes - 1}, written {args.out})")
    if args.eval_episodes:
        lines += report(run(range(EVAL_SEED, EVAL_SEED + args.eval_episodes), desc="evaluation seeds"),
                        f"evaluation seeds {EVAL_SEED}..{EVAL_SEED + args.eval_episodes - 1}")
    print("\n".join(lines) + f"\n{time.time() - start:.0f} s")


if __name__ == "__main__":
    main()
