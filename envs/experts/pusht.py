"""A scripted pushing expert for Push-T and the offline generator of its demonstrations.

    python -m envs.experts.pusht [--episodes 200] [--seed 0] [--out data/pusht_expert.npz]

How the expert works. Every control step (10 Hz) it looks at the pose error of the block: the vector
from the block's centre of gravity to the goal's, e_p (pixels), and the wrapped angle error e_theta, and
wants the twist e = (e_p, rho e_theta) (rho, pixels per radian, weighs rotation against translation).
The candidate contacts are points every 5 pixels along the T's 8 edges whose outward normal leaves a
free corridor for the agent (a 15-pixel disc sliding in along the normal does not cut the block). A
push into the block at contact c along d gives the free block the twist (d, (c - cog) x d / I) per
unit impulse (mass 1, moment I; space damping 0 keeps no velocity between physics steps), so the
expert scores each contact by the cosine between that twist and e, less a cost for the distance the
agent must travel to reach it (contacts whose approach point lies outside the workspace are out), and
keeps its current contact unless another scores clearly better. To reach a new contact the agent
backs off along the old contact's normal, then goes to a point 25 pixels outside the new one along its
normal, first out to and then round a circle of radius 105 about the block's centre of gravity when
the straight way is blocked (a contact it does not get closer to in 15 steps is set aside for a while,
with its neighbours, and the next way round is the other one); then it pushes: the target sits inside
the block, `depth` pixels past the contact, which the PD law turns into a pushing speed of about
5 depth pixels/s (k_p / k_v = 5 per second); depth shrinks with the error, so the last pushes are fine.
The episode ends at coverage > 0.95 (the environment's success) or after 300 steps.

Several ways of pushing: each episode draws a style from its seed: which way round the block the agent
prefers (clockwise or counter-clockwise), rho (rotation first or translation first) and a random
choice among near-best contacts, so the demonstrations of one initial state differ between styles.

Demonstrations are recorded as Diffusion Policy's are: at each control step the state before the
step and the target commanded, and written in their replay layout (data/state, data/action,
data/keypoint, meta/episode_ends) to an .npz, atomically (a temporary file, then a rename).
Episode e starts from PushTEnv.reset(seed = seed + e); evaluation seeds start at 100000.

Exports: Expert, expert_episode, generate, Args, main.
"""
import dataclasses
import pathlib
import time

import numpy as np
import shapely

from atomic import write_atomically
from envs.pusht import AGENT_RADIUS, CENTRE_OF_GRAVITY, GOAL_POSE, KEYPOINTS, OUTLINE, PushTEnv, to_world

MOMENT = 3000.0  # the T's moment of inertia about its centre of gravity in PushTEnv (twice the bar's)
APPROACH, NAV_RADIUS, MAX_MOVE, MARGIN = 25.0, 105.0, 55.0, 20.0
COG = np.array(CENTRE_OF_GRAVITY)


def _contacts():
    """Block-frame contact points (K, 2) and outward normals (K, 2) that the agent can reach."""
    tee = shapely.Polygon(OUTLINE)
    points, normals = [], []
    for a, b in zip(OUTLINE, np.roll(OUTLINE, -1, 0)):
        edge = b - a
        normal = np.array([edge[1], -edge[0]]) / np.linalg.norm(edge)
        if tee.contains(shapely.Point(*((a + b) / 2 + normal))):
            normal = -normal
        for f in np.arange(2.5, np.linalg.norm(edge) - 2.4, 5.0) / np.linalg.norm(edge):
            c = a + f * edge
            corridor = shapely.LineString([c + normal * (AGENT_RADIUS + 1), c + normal * (AGENT_RADIUS + 60)])
            if corridor.buffer(AGENT_RADIUS - 0.5).intersection(tee).area < 1e-6:
                points.append(c), normals.append(normal)
    return np.array(points), np.array(normals)


CONTACTS, NORMALS = _contacts()


def wrap(angle):
    return (angle + np.pi) % (2 * np.pi) - np.pi


class Expert:
    """The scripted pusher of one episode; act(state (5,)) -> target (2,) in pixels."""

    def __init__(self, rng):
        self.direction = rng.choice([-1.0, 1.0])  # preferred way round the block
        self.rho = rng.choice([40.0, 90.0])  # pixels per radian of angle error
        self.rng, self.contact, self.mode = rng, None, "travel"
        self.banned, self.stalled = np.zeros(len(CONTACTS)), []  # contacts the agent failed to reach
        self.retreat, self.flip = None, 1.0

    def error(self, pose):
        goal_cog, cog = to_world(GOAL_POSE, COG), to_world(pose, COG)
        return np.append(goal_cog - cog, self.rho * wrap(GOAL_POSE[2] - pose[2]))

    def scores(self, pose, agent, e):
        c, s = np.cos(pose[2]), np.sin(pose[2])
        rot = np.array([[c, s], [-s, c]])
        d = -NORMALS @ rot  # pushing directions in the world, (K, 2)
        r = (CONTACTS - COG) @ rot
        twist = np.concatenate([d, self.rho * (r[:, :1] * d[:, 1:] - r[:, 1:] * d[:, :1]) / MOMENT], 1)
        cosine = twist @ e / (np.linalg.norm(twist, axis=1) * np.linalg.norm(e) + 1e-9)
        approach = to_world(pose, CONTACTS + NORMALS * (AGENT_RADIUS + APPROACH))
        outside = np.any((approach < MARGIN) | (approach > 512 - MARGIN), axis=1)  # the agent cannot get there
        return cosine - 0.15 * np.linalg.norm(approach - agent, axis=1) / 300 - 2.0 * outside - self.banned, approach

    def act(self, state):
        agent, pose = state[:2], state[2:]
        e = self.error(pose)
        score, approach = self.scores(pose, agent, e)
        best = int(np.argmax(score))
        near = np.flatnonzero(score > score[best] - 0.03)
        if self.contact is None or score[self.contact] < score[best] - 0.25 or score[self.contact] < 0.2:
            if self.contact is not None and self.mode == "push":  # back off along the old normal first
                self.retreat, self.retreat_steps = np.clip(approach[self.contact], MARGIN, 512 - MARGIN), 10
            self.contact, self.mode, self.stalled = int(self.rng.choice(near)), "travel", []
        if self.retreat is not None:
            self.retreat_steps -= 1
            if np.linalg.norm(self.retreat - agent) > 6 and self.retreat_steps > 0:
                return self.retreat
            self.retreat = None
        k = self.contact
        if self.mode == "travel":
            goal = approach[k]
            self.stalled.append(np.linalg.norm(goal - agent))
            if self.stalled[-1] < 6:
                self.mode = "push"
            elif len(self.stalled) > 15 and self.stalled[-16] - self.stalled[-1] < 3:  # stuck: try another
                self.banned[np.linalg.norm(approach - approach[k], axis=1) < 40] = 1.0
                self.contact, self.flip = None, -self.flip  # and go the other way round next time
                return self.act(state)
            else:
                return self.travel(agent, goal, pose)
        self.banned *= 0.95
        depth = np.clip(0.4 * np.linalg.norm(e), 5.0, 40.0)
        contact = to_world(pose, CONTACTS[k:k + 1])[0]
        inward = to_world(pose, CONTACTS[k:k + 1] - NORMALS[k:k + 1])[0] - contact
        return np.clip(contact + inward * (depth - AGENT_RADIUS), MARGIN, 512 - MARGIN)  # depth past contact

    def travel(self, agent, goal, pose):
        """The next waypoint from agent to goal, round the block when the straight way is blocked."""
        tee = shapely.Polygon(to_world(pose, OUTLINE))
        path = shapely.LineString([agent, goal]).buffer(AGENT_RADIUS + 2)
        if path.intersection(tee).area < 1.0:
            step = goal - agent
        else:
            cog = to_world(pose, COG)
            if np.linalg.norm(agent - cog) < NAV_RADIUS - 10:  # first out of the block's reach, radially
                out = agent - cog
                step = cog + out / (np.linalg.norm(out) + 1e-9) * NAV_RADIUS - agent
                step *= min(1.0, MAX_MOVE / (np.linalg.norm(step) + 1e-9))
                return np.clip(agent + step, MARGIN, 512 - MARGIN)
            a, b = np.arctan2(*(agent - cog)[::-1]), np.arctan2(*(goal - cog)[::-1])
            gap = wrap(b - a)
            sign = self.flip * (self.direction if abs(abs(gap) - np.pi) < 0.6 else np.sign(gap))
            angle = a + sign * min(0.6, abs(gap) if np.sign(gap) == sign else 2 * np.pi - abs(gap))
            step = cog + NAV_RADIUS * np.array([np.cos(angle), np.sin(angle)]) - agent
        step *= min(1.0, MAX_MOVE / (np.linalg.norm(step) + 1e-9))
        return np.clip(agent + step, MARGIN, 512 - MARGIN)


def expert_episode(seed, style_seed=None, max_steps=300):
    """One expert episode from PushTEnv.reset(seed), in the style drawn from style_seed (default: seed):
    (states (T, 5), actions (T, 2), best coverage, final coverage)."""
    env = PushTEnv(max_steps=max_steps)
    _, info = env.reset(seed=seed)
    expert = Expert(np.random.default_rng(seed if style_seed is None else style_seed))
    states, actions, best = [], [], info["coverage"]
    for _ in range(max_steps):
        state = env.state
        action = expert.act(state)
        _, _, terminated, truncated, info = env.step(action)
        states.append(state), actions.append(action)
        best = max(best, info["coverage"])
        if terminated or truncated:
            break
    return np.array(states), np.array(actions), best, info["coverage"]


def generate(path, episodes=200, seed=0, progress=True):
    """Run the expert on episodes seed .. seed + episodes - 1 and write them atomically to path (.npz);
    returns the final coverage of each episode."""
    from tqdm import tqdm

    path = pathlib.Path(path)
    states, actions, ends, best, final = [], [], [], [], []
    for e in tqdm(range(episodes), desc=f"expert demonstrations -> {path}", unit="episode", disable=not progress):
        s, a, top, last = expert_episode(seed + e)
        states.append(s), actions.append(a), best.append(top), final.append(last)
        ends.append(sum(len(x) for x in states))
    state = np.concatenate(states)
    keypoint = np.stack([to_world(p, KEYPOINTS) for p in state[:, 2:]])
    write_atomically(path, lambda f: np.savez(f, **{
        "data/state": state, "data/action": np.concatenate(actions), "data/keypoint": keypoint,
        "meta/episode_ends": np.array(ends), "meta/best_coverage": np.array(best),
        "meta/final_coverage": np.array(final), "meta/seed": np.array(seed)}))
    return np.array(final)


def record_default(task, options):
    """The Task's hook: record the default demonstrations at options.data on first use."""
    generate(options.data)


@dataclasses.dataclass
class Args:
    episodes: int = 200
    """episodes to record"""
    seed: int = 0
    """seed of the first episode (episode e starts from PushTEnv.reset(seed + e))"""
    out: str = "data/pusht_expert.npz"
    """dataset file"""


def main(argv=None):
    import cli

    args = cli.parse(Args, argv, description=__doc__)
    start = time.time()
    final = generate(args.out, args.episodes, args.seed)
    steps = len(np.load(args.out)["data/state"])
    print(f"{len(final)} episodes, {steps} steps, in {time.time() - start:.0f} s: {100 * np.mean(final >= 0.90):.1f}% "
          f"end with coverage >= 0.90 ({100 * np.mean(final > 0.95):.1f}% > 0.95); written {args.out}")


if __name__ == "__main__":
    main()
