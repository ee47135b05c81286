"""A scripted end-effector expert for Franka Kitchen and the offline generator of its demonstrations.

    python -m envs.experts.kitchen [--episodes 40] [--seed 0] [--out data/kitchen_expert.hdf5]

How the expert works. It plans in end-effector space, from the positions of the model's object sites and
joint anchors read at the start of each subtask, and commands poses through KitchenPoseEnv (differential
IK every control step). The gripper points into the kitchen (its approach axis along +y, fingers opening
along x); a "grasp point" 3 cm ahead of the `end_effector` site lies between the fingertips. Each subtask
is a short list of waypoints for that grasp point (position, orientation, finger opening, duration),
joined by straight lines and spherical interpolation of the orientation. The hand travels to a point
12 cm in front of the object and waits there until it is within 8 mm of it (at most 15 steps; the arm
lags its commands), then goes in slowly (10 steps) and waits again, so that it arrives square on:
- bottom burner and top burner: open fingers around the knob's grip (`knob2_site`, `knob4_site`), close,
  turn the hand about the knob's axis (+y) by 1.1 rad (the subtask needs the knob past -0.58 rad about
  its axis, -y), open, back off;
- light switch: closed fingers 7 cm to the right of the lever (`light_site`), then a sweep to the left
  along the circle about the switch's hinge (its joint anchor) by 0.75 rad (it needs 0.39);
- slide cabinet: open fingers around the lower half of the slide door's vertical handle (`slide_site`),
  close, 0.2 m along +x (it needs 0.07 m), open, back off.
It does not do the microwave, kettle or hinge cabinet: a parallel grasp of the microwave's vertical
handle (hand pitched 40 degrees down to reach it, pulled along the door's circle) slipped off the bar at
-0.25 rad of the -0.45 needed, since the pull is along the fingers, held by friction only; the kettle
and the hinge cabinet were not attempted. Four subtasks are what success asks for.
Each episode draws its style from its seed: the order of its four subtasks (one of the four ORDERS, so
the data are multimodal), the travel speed (+-20%) and offsets of the approach points (up to 4 mm;
2 mm at the knobs). The environment's observation noise acts through the measured joints that the
controller starts from. The episode ends 8 steps after the last subtask's plan has run, or at 280 steps.

Demonstrations are recorded as minari records Franka Kitchen, with our actions: at each step the 59-number
observation before the step and the pose commanded (9 numbers on A = R^3 x S^3 x R^2, kitchen.to_action),
written as episode_N/{observations/observation (T+1, 59), actions (T, 9), rewards, terminations,
truncations} to an hdf5 file, atomically (a temporary file, then a rename), with attrs holding the
episode's seed, order and completed subtasks. Episode e starts from reset(seed = seed + e); evaluation
seeds start at 100000.

Exports: ORDERS, Expert, expert_episode, generate, Args, main.
"""
import dataclasses
import io
import pathlib
import time

import numpy as np

from atomic import write_atomically
from envs.kitchen import EVAL_STEPS, KitchenPoseEnv, to_action
from envs.kitchen_control import FINGER_MAX, quat_multiply

GRASP_DEPTH = 0.03  # grasp point ahead of the site along its approach axis
FORWARD = np.array([0.5, -0.5, -0.5, -0.5])  # site axes: x = world z, y = world x, z (approach) = world y
OPEN, CLOSED = FINGER_MAX, 0.0
SETTLE = -1  # a waypoint's steps: travel there, then hold until the hand is within SETTLE_TOLERANCE of it
APPROACH, APPROACH_STEPS = -2, 10  # or: go there slowly, in APPROACH_STEPS, then hold as SETTLE does
SETTLE_TOLERANCE, SETTLE_STEPS = 0.008, 15  # metres; the most steps to hold
HOLD_STEPS = 8  # steps recorded at rest after the last subtask, before the episode ends
SPEED = 0.03  # metres of the grasp point per control step (0.375 m/s)
ORDERS = (("bottom burner", "top burner", "light switch", "slide cabinet"),
          ("light switch", "slide cabinet", "bottom burner", "top burner"),
          ("slide cabinet", "light switch", "top burner", "bottom burner"),
          ("top burner", "bottom burner", "slide cabinet", "light switch"))


def about_axis(axis, angle):
    """The unit quaternion of a rotation by angle about a unit axis."""
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * np.asarray(axis, float)])


def rotate(q, v):
    """v (3,) turned by the unit quaternion q."""
    return quat_multiply(quat_multiply(q, np.concatenate([[0.0], v])), q * [1, -1, -1, -1])[1:]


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
        raise ValueError(f"the expert has no plan for {task!r}")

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
                steps = APPROACH_STEPS if steps == APPROACH else max(
                    1, int(np.ceil(np.linalg.norm(point - start_point) / self.speed)))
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


def expert_episode(seed, style_seed=None, max_steps=EVAL_STEPS, env=None):
    """One expert episode from reset(seed), in the style drawn from style_seed (default: seed):
    (observations (T+1, 59), actions (T, 9), rewards (T,), completed subtasks, order)."""
    env = env or KitchenPoseEnv(max_steps=max_steps)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed if style_seed is None else style_seed)
    order = ORDERS[rng.integers(len(ORDERS))]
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


def generate(path, episodes=40, seed=0, progress=True):
    """Run the expert on episodes seed .. seed + episodes - 1 and write them atomically to path (minari's hdf5
    layout); returns the number of subtasks each episode completed."""
    import h5py
    from tqdm import tqdm

    path, env, counts, records = pathlib.Path(path), KitchenPoseEnv(), [], []
    for e in tqdm(range(episodes), desc=f"expert demonstrations -> {path}", unit="episode", disable=not progress):
        records.append(expert_episode(seed + e, env=env))
        counts.append(len(records[-1][3]))

    def write(f):
        buffer = io.BytesIO()
        with h5py.File(buffer, "w") as h5:
            h5.attrs["source"] = "envs/experts/kitchen.py"
            h5.attrs["actions"] = "pose"  # kitchen.to_action of the commanded pose, not joint velocities
            for e, (obs, actions, rewards, completed, order) in enumerate(records):
                group = h5.create_group(f"episode_{e}")
                group.create_dataset("observations/observation", data=obs)
                group.create_dataset("actions", data=actions)
                group.create_dataset("rewards", data=rewards)
                group.create_dataset("terminations", data=np.zeros(len(actions), bool))
                group.create_dataset("truncations", data=np.arange(1, len(actions) + 1) == len(actions))
                group.attrs.update(seed=seed + e, order=list(order), completed=list(completed) or [""])
        f.write(buffer.getvalue())

    write_atomically(path, write)
    return np.array(counts)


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


def main(argv=None):
    import cli

    args = cli.parse(Args, argv, description=__doc__)
    start = time.time()
    counts = generate(args.out, args.episodes, args.seed)
    print(f"{len(counts)} episodes in {time.time() - start:.0f} s: {100 * np.mean(counts >= 4):.1f}% complete >= 4 "
          f"subtasks, {counts.mean():.2f} on average; written {args.out}")


if __name__ == "__main__":
    main()
