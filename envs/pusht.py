"""Spherical Push-T (paper Sec. IV-A-1): Diffusion Policy's Push-T with the agent target on S^2.

Simulation (pymunk 7, gymnasium API), with Diffusion Policy's constants (Chi et al., pusht_env.py):
- a 512 x 512 workspace walled by segments from 5 to 506 (radius 2); no gravity; space damping 0, so a
  body keeps no velocity from one physics step to the next and the block moves only while it is pushed;
- the agent: a kinematic circle of radius 15, driven toward the commanded target by a PD law on its
  velocity, dv = (k_p (target - x) - k_v v) dt, k_p = 100, k_v = 20, physics at 100 Hz, control at 10 Hz;
- the T block: mass 1, two rectangles at scale 30, a 120 x 30 bar (local y in [0, 30]) and a 30 x 90
  stem (y in [30, 120]); its centre of gravity is the mean of the two rectangles' centres, (0, 45), and
  its moment of inertia twice the bar's, as Diffusion Policy computes them; friction 0 on every shape:
  Diffusion Policy writes `friction = 1` on the bodies, which pymunk ignores (it reads friction from
  shapes), so its contacts are frictionless; so, 203 of its 206 recorded human episodes replay here within
  2e-3 px of the record at every step (with friction 1 on the shapes they drift 45 to 210 px away);
- goal pose (256, 256, pi/4); reset(seed) draws from np.random.RandomState(seed): agent x, y =
  randint(50, 450), block x, y = randint(100, 400), block angle = randn() * 2 pi - pi, and places them in
  Diffusion Policy's legacy order, which its evaluation runner uses (`legacy_test: True` in its Push-T
  configs): the block's position first, then its angle, which turns the body about its centre of gravity,
  so the block's origin ends away from the drawn x, y (a median 61 px on seeds 100000-100049); a seed gives
  the start of Diffusion Policy's evaluation episode of that seed. set_state(state), and reset with
  options={"state": ...}, place a recorded state exactly: angle first, then the origin at x, y.
Reward: coverage = area(T at its pose intersected with T at the goal) / area(T) with shapely; reward =
clip(coverage / 0.95, 0, 1). An episode's score is its maximum reward; a policy's coverage score is the
mean over episodes, in %.

Action manifold S^2: the commanded target (x, y) in pixels is centred and scaled, u = ((x, y) - 256) / 512,
so the workspace is the square |u_i| <= 1/2, and lifted by the inverse stereographic projection from
the south pole, p = (2 u, 1 - |u|^2) / (1 + |u|^2); back: u = (p_x, p_y) / (1 + p_z). The workspace
maps onto a cap around the north pole of polar radius 2 atan(|u|) <= 2 atan(1 / sqrt 2) = 70.5 degrees at
its corners (53.1 at its edges' midpoints), inside the upper hemisphere that the hemisphere prior covers,
on which the map's conformal factor 2 / (1 + |u|^2) varies only between 2 and 4/3. `to_plane` clips the target to the workspace.

Observations, To = 2 of them stacked: "state" (default), Diffusion Policy's low-dimensional Push-T
observation, 20 numbers: its 9 block keypoints (in pixels, flattened x, y) then the agent position. The
keypoints are the 9 block-frame points that its keypoint manager draws once by farthest-point sampling
of the rendered T (seed 0, plus a uniform shift below 1 px); KEYPOINTS holds them as recovered from the
recorded file, R(-angle) (data/keypoint - block position), the same at every one of its 25,650 steps to a
median 1.5e-5 px (99% of steps within 0.04 px); "image": {"image": 96 x 96 x 3 uint8 frame,
"agent_pos": 2}, rendered with Pillow (no display, and without Diffusion Policy's red cross of the last action), which the policy sees as {"state": agent positions,
"image": frames} through one ResNet-18 (nets.VisionEncoder); training renders the frames of the
recorded states. Chunks: Tp = 16 targets on S^2, the first Ta = 8
executed (10 Hz, as recorded). Evaluation as Diffusion Policy's runner (test_start_seed 100000, n_test 50,
max_steps 300): 50 episodes from seeds 100000 + i, at most 300 steps each; an episode ends once its coverage passes
0.95, which does not change a score that is a maximum of clipped rewards.

Demonstrations live in one layout, Diffusion Policy's replay buffer: data/state (N, 5) = agent x, y,
block x, y, angle; data/action (N, 2) the commanded target; data/keypoint (N, 9, 2); meta/episode_ends.
`load_replay` reads their pusht_cchi_v7_replay.zarr (the 206 human demonstrations the paper trains on:
a zarr folder, or the same zipped as .zarr.zip) or our scripted expert's .npz (python -m envs.experts.pusht
writes it; the default --data, data/pusht_expert.npz, the offline fallback, is recorded on first use).

Exports: TASKS (the "pusht" Task), To, Tp, Ta, ACTION_MANIFOLD, EPOCHS, GOAL_POSE, to_sphere, to_plane, tee_polygon,
keypoints, coverage, PushTEnv, load_replay, render_states, training_data, evaluate, table, render_state, save_figure.
"""
import pathlib

import gymnasium
import numpy as np
import pymunk
import shapely

import envs
from manifolds import Sphere

To, Tp, Ta = 2, 16, 8
ACTION_MANIFOLD = Sphere(2)
EPOCHS = 30  # train.py's default budget here, set by the CPU (the paper: 600); 30, not 20, from the Push-T budget curve
# and ablation (results/pusht_budget.json, results/pusht_ablation.json): RMF-x1 at NFE 1 gains 11 points from 20 to 30
WORKSPACE, CENTRE, SCALE = 512, 256.0, 512.0
GOAL_POSE = np.array([256.0, 256.0, np.pi / 4])
SUCCESS_COVERAGE = 0.95
SIM_HZ, CONTROL_HZ, K_P, K_V = 100, 10, 100.0, 20.0
AGENT_RADIUS = 15.0
BAR = ((-60.0, 0.0), (60.0, 0.0), (60.0, 30.0), (-60.0, 30.0))  # 120 x 30 at scale 30
STEM = ((-15.0, 30.0), (15.0, 30.0), (15.0, 120.0), (-15.0, 120.0))  # 30 x 90
OUTLINE = np.array([(-60, 0), (60, 0), (60, 30), (15, 30), (15, 120), (-15, 120), (-15, 30), (-60, 30)], float)
CENTRE_OF_GRAVITY = (0.0, 45.0)
KEYPOINTS = np.array([  # (9, 2) Diffusion Policy's block keypoints in the block frame, in its order
    [9.26979, 90.04097], [-60.98347, -1.18673], [60.91276, -1.39336], [-0.27050, 25.54363], [-14.06493, 122.81585],
    [39.00274, 32.85740], [-39.96641, 32.72966], [-16.82434, 62.86318], [23.54146, -1.70029]])
EVAL_EPISODES, EVAL_STEPS, EVAL_SEED = 50, 300, 100_000
DEFAULT_DATA = "data/pusht_expert.npz"


def to_sphere(xy):
    """(..., 2) targets in pixels -> (..., 3) on S^2, by the inverse stereographic projection."""
    u = (np.asarray(xy, dtype=np.float64) - CENTRE) / SCALE
    sq = (u * u).sum(-1, keepdims=True)
    return np.concatenate([2 * u, 1 - sq], -1) / (1 + sq)


def to_plane(p, clip=True):
    """(..., 3) points of S^2 -> (..., 2) targets in pixels, the inverse of `to_sphere`; clipped to the
    workspace unless clip=False (the south pole, which no target maps to, is kept off by a floor)."""
    p = np.asarray(p, dtype=np.float64)
    xy = CENTRE + SCALE * p[..., :2] / np.maximum(1 + p[..., 2:], 1e-9)
    return np.clip(xy, 0, WORKSPACE) if clip else xy


def to_world(pose, local):
    """Block-frame points (..., 2) -> pixels, for a pose (x, y, angle) of the block's origin."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return local @ np.array([[c, s], [-s, c]]) + pose[:2]


def tee_polygon(pose):
    """The T at a pose as a shapely polygon."""
    return shapely.Polygon(to_world(np.asarray(pose, float), OUTLINE))


GOAL_POLYGON = tee_polygon(GOAL_POSE)


def coverage(pose):
    """area(T at pose and T at the goal) / area(T at the goal)."""
    return shapely.intersection(tee_polygon(pose), GOAL_POLYGON).area / GOAL_POLYGON.area


def reward_of(cover):
    return float(np.clip(cover / SUCCESS_COVERAGE, 0, 1))


def keypoints(pose):
    """The 9 block keypoints at a pose, (9, 2) pixels."""
    return to_world(np.asarray(pose, float), KEYPOINTS)


def state_observation(state):
    """Diffusion Policy's low-dimensional observation of states (..., 5): 9 keypoints then the agent, (..., 20)."""
    state = np.asarray(state, np.float64)
    c, s = np.cos(state[..., 4:5]), np.sin(state[..., 4:5])
    x, y = KEYPOINTS[:, 0], KEYPOINTS[:, 1]
    kps = np.stack([c * x - s * y + state[..., 2:3], s * x + c * y + state[..., 3:4]], -1)  # (..., 9, 2)
    return np.concatenate([kps.reshape(state.shape[:-1] + (18,)), state[..., :2]], -1)


class PushTEnv(gymnasium.Env):
    """Push-T on pymunk 7. reset(seed) -> (obs, info); step(target (2,) pixels or a point (3,) of S^2)
    -> (obs, reward, terminated, truncated, info); info holds "coverage" and "state" (5,)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(self, obs_type="state", render_size=96, max_steps=EVAL_STEPS):
        if obs_type not in ("state", "image"):
            raise ValueError(f"obs_type must be 'state' or 'image', got {obs_type!r}")
        self.obs_type, self.render_size, self.max_steps = obs_type, render_size, max_steps
        self.render_mode = "rgb_array"
        box = gymnasium.spaces.Box(0, WORKSPACE, (2,), np.float64)
        self.action_space = box
        if obs_type == "state":
            self.observation_space = gymnasium.spaces.Box(0, WORKSPACE, (20,), np.float64)
        else:
            self.observation_space = gymnasium.spaces.Dict({
                "image": gymnasium.spaces.Box(0, 255, (render_size, render_size, 3), np.uint8), "agent_pos": box})
        self.space = None

    def _build(self):
        self.space = pymunk.Space()
        self.space.gravity, self.space.damping = (0, 0), 0.0
        for a, b in (((5, 506), (5, 5)), ((5, 5), (506, 5)), ((506, 5), (506, 506)), ((5, 506), (506, 506))):
            self.space.add(pymunk.Segment(self.space.static_body, a, b, 2))
        self.agent = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        agent_shape = pymunk.Circle(self.agent, AGENT_RADIUS)
        bar_moment = pymunk.moment_for_poly(1, BAR)
        self.block = pymunk.Body(1, 2 * bar_moment)  # Diffusion Policy adds the bar's moment twice
        tee = [pymunk.Poly(self.block, BAR), pymunk.Poly(self.block, STEM)]
        self.block.center_of_gravity = CENTRE_OF_GRAVITY  # shapes keep pymunk's friction 0, as in Diffusion Policy
        self.space.add(self.agent, agent_shape, self.block, *tee)

    def set_state(self, state, legacy=False):
        """Place the agent and the block at state (5,) = agent x, y, block x, y, angle; one physics step.
        Setting the angle turns the body about its centre of gravity: angle first puts the block's origin at
        x, y (a recorded state); legacy (Diffusion Policy's evaluation starts) sets the position first."""
        self._build()
        state = [float(v) for v in state]
        self.agent.position = state[:2]
        if legacy:
            self.block.position, self.block.angle = state[2:4], state[4]
        else:
            self.block.angle, self.block.position = state[4], state[2:4]
        self.space.step(1 / SIM_HZ)
        self.steps = 0

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        rs = np.random.RandomState(seed)
        state = (options or {}).get("state")
        if state is None:
            drawn = [rs.randint(50, 450), rs.randint(50, 450), rs.randint(100, 400), rs.randint(100, 400),
                     rs.randn() * 2 * np.pi - np.pi]
            self.set_state(drawn, legacy=True)
        else:
            self.set_state(state)
        return self._observation(), self._info()

    def step(self, action):
        action = np.asarray(action, np.float64)
        target = pymunk.Vec2d(*(to_plane(action) if action.shape == (3,) else np.clip(action, 0, WORKSPACE)))
        dt = 1 / SIM_HZ
        for _ in range(SIM_HZ // CONTROL_HZ):
            self.agent.velocity += (K_P * (target - self.agent.position) - K_V * self.agent.velocity) * dt
            self.space.step(dt)
        self.steps += 1
        info = self._info()
        reward = reward_of(info["coverage"])
        return self._observation(), reward, info["coverage"] > SUCCESS_COVERAGE, self.steps >= self.max_steps, info

    @property
    def state(self):
        return np.array([*self.agent.position, *self.block.position, self.block.angle])

    def _info(self):
        state = self.state
        return {"state": state, "coverage": coverage(state[2:])}

    def _observation(self):
        state = self.state
        if self.obs_type == "state":
            return state_observation(state)
        return {"image": render_state(state, self.render_size), "agent_pos": state[:2]}

    def render(self):
        return render_state(self.state, self.render_size)


def render_state(state, size=96):
    """An RGB frame (size, size, 3) uint8 of a state: walls, goal (green), block (grey-blue), agent (blue)."""
    from PIL import Image, ImageDraw

    big = 512
    image = Image.new("RGB", (big, big), (255, 255, 255))
    draw = ImageDraw.Draw(image)
    draw.rectangle((3, 3, 508, 508), outline=(211, 211, 211), width=4)
    draw.polygon([tuple(p) for p in to_world(GOAL_POSE, OUTLINE)], fill=(144, 238, 144))
    draw.polygon([tuple(p) for p in to_world(np.asarray(state[2:], float), OUTLINE)], fill=(119, 136, 153))
    x, y = state[:2]
    draw.ellipse((x - AGENT_RADIUS, y - AGENT_RADIUS, x + AGENT_RADIUS, y + AGENT_RADIUS), fill=(65, 105, 225))
    return np.asarray(image.resize((size, size), Image.BILINEAR) if size != big else image)


def load_replay(path):
    """Demonstrations in Diffusion Policy's replay layout, from their zarr folder or .zarr.zip, or our .npz file:
    {"state" (N, 5), "action" (N, 2), "episode_ends" (E,)}, checked for consistency."""
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no Push-T demonstrations at {path}; generate them with "
                                f"python -m envs.experts.pusht --out {path}")
    if path.is_dir() or path.suffix == ".zip":  # a zarr folder, or a zarr zipped (Diffusion Policy's .zarr.zip)
        import zarr
        store = zarr.storage.ZipStore(path, mode="r", read_only=True) if path.suffix == ".zip" else str(path)
        root = zarr.open_group(store, mode="r")

        def read(key):
            if key not in root:
                raise KeyError(key)
            return np.asarray(root[key][:])
    else:
        with np.load(path) as npz:
            stored = {key: npz[key] for key in npz.files}
        read = stored.__getitem__
    data = {}
    for key in ("data/state", "data/action", "meta/episode_ends"):
        try:
            data[key.split("/")[1]] = read(key).astype(np.float64 if key != "meta/episode_ends" else np.int64)
        except KeyError:
            raise ValueError(f"{path} has no {key!r} (Diffusion Policy's layout: data/state, data/action, "
                             "meta/episode_ends)") from None
    n, ends = len(data["state"]), data["episode_ends"]
    if data["state"].shape != (n, 5) or data["action"].shape != (n, 2):
        raise ValueError(f"{path}: data/state must be (N, 5) and data/action (N, 2), got "
                         f"{data['state'].shape} and {data['action'].shape}")
    if len(ends) == 0 or ends[-1] != n or np.any(np.diff(ends) <= 0) or ends[0] <= 0:
        raise ValueError(f"{path}: meta/episode_ends must rise strictly to the {n} steps, got {ends[:5]}...")
    return data


def render_states(states, size=96):
    """Frames (N, size, size, 3) uint8 of states (N, 5), with a progress bar (about 1 ms a frame)."""
    from tqdm import tqdm

    return np.stack([render_state(s, size) for s in tqdm(states, desc="rendering Push-T frames", leave=False)])


def training_data(options):
    """The windows of the demonstrations at options.data, chunks on S^2. With options.obs = "image" the
    observations are {"state": agent position, "image": the 96 x 96 frame rendered from the recorded state}."""
    data = load_replay(options.data)
    states, actions, ends = data["state"], to_sphere(data["action"]), data["episode_ends"]
    if options.obs == "state":
        return envs.windows(state_observation(states), actions, ends, To, Tp)
    agent, chunks = envs.windows(states[:, :2], actions, ends, To, Tp)
    frames, _ = envs.windows(render_states(states), actions[:, :0], ends, To, Tp)
    return {"state": agent, "image": frames}, chunks


def stack(history):
    """The policy's input from per-step observations: (To, 20) states, or the image setting's dict of
    {"state": (To, 2) agent positions, "image": (To, 96, 96, 3) frames}."""
    if isinstance(history[0], dict):
        return {"state": np.stack([h["agent_pos"] for h in history]), "image": np.stack([h["image"] for h in history])}
    return np.stack(history)


def batch(stacks):
    if isinstance(stacks[0], dict):
        return {k: np.stack([s[k] for s in stacks]) for k in stacks[0]}
    return np.stack(stacks)


def evaluate(policy, options):
    """Roll the policy out on options.episodes (default 50) episodes from seeds 100000 + i, all in lock step,
    at most 300 steps each: observe, ask for a chunk of Tp targets on S^2, execute its first Ta.
    Returns the coverage score (%), the per-episode scores and the first episode's states."""
    n = EVAL_EPISODES if options.episodes is None else options.episodes
    steps = EVAL_STEPS if options.horizon is None else options.horizon
    sims = [PushTEnv(options.obs, max_steps=steps) for _ in range(n)]
    history = [[e.reset(seed=EVAL_SEED + i)[0]] * To for i, e in enumerate(sims)]
    best, done = np.zeros(n), np.zeros(n, bool)
    first = [sims[0].state]
    for _ in range(0, steps, Ta):
        live = np.flatnonzero(~done)
        chunk = policy(batch([stack(history[i][-To:]) for i in live]))  # (B, Tp, 3)
        for row, i in enumerate(live):
            for target in chunk[row, :Ta]:
                obs, reward, terminated, truncated, _ = sims[i].step(target)
                history[i].append(obs)
                best[i] = max(best[i], reward)
                if i == 0:
                    first.append(sims[0].state)
                if terminated or truncated:  # full reward reached: the score cannot rise further
                    done[i] = True
                    break
        if done.all():
            break
    return {"coverage": float(100 * best.mean()), "per_episode": best.tolist(), "first_episode": np.stack(first)}


def table(name, results):
    """One row in the layout of Table II: coverage (%) per NFE."""
    return envs.nfe_table(name, results, (("coverage", "coverage", 8, ".1f"),))


def save_figure(results, path, title):
    """Frames of the first evaluation episode at each NFE (every 20 steps), one row per NFE, at path;
    and that episode at the last NFE as an animated GIF (every second step, at 5 frames/s) beside it."""
    frames = [r["first_episode"][::20] for r in results]
    width = max(len(f) for f in frames)
    size = 128
    canvas = np.full((size * len(frames), size * width, 3), 255, np.uint8)
    for row, states in enumerate(frames):
        for col, state in enumerate(states):
            canvas[row * size:(row + 1) * size, col * size:(col + 1) * size] = render_state(state, size)
    from PIL import Image
    Image.fromarray(canvas).save(path)
    video = [Image.fromarray(render_state(state, size)) for state in results[-1]["first_episode"][::2]]
    video[0].save(pathlib.Path(path).with_suffix(".gif"), save_all=True, append_images=video[1:], duration=200)


TASKS = {"pusht": envs.Task(
    "pusht", ACTION_MANIFOLD, To, Tp, Ta, EPOCHS, data=DEFAULT_DATA, obs_kinds=("state", "image"),
    windows=training_data, evaluate=evaluate, table=table, weight_velocity=True, expert="envs.experts.pusht",
    save_figure=save_figure)}
