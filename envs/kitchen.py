"""Franka Kitchen on R^3 x S^3 x R^2 (paper Sec. IV-A-1): end-effector pose control of gymnasium-robotics'
FrankaKitchen-v1 (MuJoCo 3.3.7), its demonstrations and its evaluation.

Simulator: FrankaKitchen-v1 as registered (all seven subtasks, 280 steps of 0.08 s, observation noise:
uniform, 0.001 rad on the robot's joints and 0.0005 x the object amplitudes), headless. An episode is
a success when at least 4 of the 7 subtasks (microwave, kettle, bottom burner, top burner, light switch,
slide cabinet, hinge cabinet) are completed; a subtask is completed when its joints come within 0.3
(Euclidean norm) of its goal, and counts once it has been. The environment resets to fixed joint positions,
so every episode starts alike and a seed acts through the observation noise only (which also enters the
joint action, a velocity added to the noisy joint measurement). MuJoCo 3.12 and later fail the environment's
joint type check, hence the pin.

Action manifold A = R^3 x S^3 x R^2, D = 9 (Product(Euclidean(3), Sphere(3), Euclidean(2))): the commanded
end-effector pose and finger positions. Coordinates: u = (p - WORKSPACE_CENTRE) / WORKSPACE_SCALE for the
`end_effector` site's position p (metres), its orientation as a unit quaternion (w, x, y, z), and the two
finger joints scaled to [-1, 1] (f = 2 q_finger / 0.04 - 1); `to_action` and `from_action` convert. The
affine maps only set the scale of the Euclidean factors against the standard Gaussian prior.
kitchen_control.PoseController turns each commanded action into the environment's joint action (damped
least-squares IK on the site Jacobian, joint-limit aware), every control step.

Quaternion sign (Sec. III-C): forward kinematics returns q or -q; `pin_quaternions` flips every
demonstrated quaternion onto the hemisphere of their Frechet mean, so that the data lie on one side of
S^3 (the centre the wrapped-Gaussian and hemisphere priors use).

Observations, To = 2 of them stacked: the state part of FrankaKitchen-v1's observation that D4RL's files
also hold, 30 numbers: the robot's 9 joint positions and the objects' 21 positions (the environment's
observation without its velocities, or D4RL's without its goal). Chunks: Tp = 16 actions, the first
Ta = 8 executed (the paper states no observation or horizons for this task: these are ours, as on Push-T).
Evaluation: 50 episodes from seeds 100000 + i, 280 steps each (the registered limit).

Demonstrations: `load_minari` reads minari's `main_data.hdf5` (episode_N/{observations/observation,
actions, rewards, terminations, truncations}); `load_d4rl` reads D4RL's flat kitchen hdf5 (observations
(N, 60), actions (N, 9), terminals, and timeouts where present). Both keep joint space from the file and make
each step's action the end-effector pose that forward kinematics gives for the next step's joints (and its fingers).
`python -m envs.experts.kitchen` generates our own, written in the same minari layout; the default --data,
data/kitchen_expert.hdf5, is recorded on first use.

Exports: TASKS (the "kitchen" Task), To, Tp, Ta, ACTION_MANIFOLD, EPOCHS, SUBTASKS, to_action, from_action, pin_quaternions,
KitchenPoseEnv, state_observation, load_minari, load_d4rl, load_demonstrations, episodes_to_arrays, training_data,
evaluate, table.
"""
import pathlib

import gymnasium
import numpy as np
import torch

import envs
from envs.kitchen_control import FINGER_MAX, PoseController
from manifolds import Euclidean, Product, Sphere, pin_sign

To, Tp, Ta = 2, 16, 8
ACTION_MANIFOLD = Product(Euclidean(3), Sphere(3), Euclidean(2))
EPOCHS = 20  # train.py's default budget here, set by the CPU: see "Default budgets" in `git show ae17340:RESULTS.md`
SUBTASKS = ("microwave", "kettle", "bottom burner", "top burner", "light switch", "slide cabinet", "hinge cabinet")
SUCCESS_SUBTASKS = 4
WORKSPACE_CENTRE, WORKSPACE_SCALE = np.array([-0.35, 0.45, 2.2]), 0.25
EVAL_EPISODES, EVAL_STEPS, EVAL_SEED = 50, 280, 100_000
DEFAULT_DATA = "data/kitchen_expert.hdf5"
STATE = np.r_[0:9, 18:39]  # joint and object positions in FrankaKitchen-v1's 59-number observation


def to_action(position, quaternion, fingers):
    """(..., 3) site positions (m), (..., 4) quaternions, (..., 2) finger joints (m) -> (..., 9) points of A."""
    u = (np.asarray(position, float) - WORKSPACE_CENTRE) / WORKSPACE_SCALE
    q = np.asarray(quaternion, float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.concatenate([u, q, 2 * np.asarray(fingers, float) / FINGER_MAX - 1], -1)


def from_action(action):
    """(..., 9) points of A -> position (m), unit quaternion, finger joints (m); the inverse of to_action."""
    a = np.asarray(action, float)
    q = a[..., 3:7] / np.maximum(np.linalg.norm(a[..., 3:7], axis=-1, keepdims=True), 1e-12)
    return WORKSPACE_CENTRE + WORKSPACE_SCALE * a[..., :3], q, (a[..., 7:9] + 1) * FINGER_MAX / 2


def pin_quaternions(quaternions):
    """Quaternions (N, 4) of either sign -> the same rotations on the hemisphere of their Frechet mean, and
    that mean (manifolds.pin_sign: neither depends on the order or the signs that forward kinematics returned)."""
    q, mean = pin_sign(torch.as_tensor(np.asarray(quaternions, float)))
    return q.numpy(), mean.numpy()


def state_observation(observation):
    """FrankaKitchen-v1's observation (..., 59) -> the 30 joint and object positions."""
    return np.asarray(observation, float)[..., STATE]


class KitchenPoseEnv(gymnasium.Env):
    """FrankaKitchen-v1 driven by end-effector poses. reset(seed) -> (obs (30,), info); step(action (9,) on A)
    -> (obs, reward, terminated, truncated, info); info["completed"] lists the subtasks done so far."""

    def __init__(self, max_steps=EVAL_STEPS):
        import gymnasium_robotics

        gymnasium.register_envs(gymnasium_robotics)
        self.env = gymnasium.make("FrankaKitchen-v1", max_episode_steps=max_steps, disable_env_checker=True)
        self.kitchen = self.env.unwrapped
        self.model, self.data = self.kitchen.model, self.kitchen.data
        self.dt = self.kitchen.robot_env.dt
        self.controller = PoseController(self.model)
        self.action_space = gymnasium.spaces.Box(-np.inf, np.inf, (9,), np.float64)
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (len(STATE),), np.float64)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        obs, info = self.env.reset(seed=seed)
        self.controller.reset()
        self.raw, self.completed = obs["observation"].copy(), []
        return state_observation(self.raw), {"completed": []}

    def step(self, action):
        position, quaternion, fingers = from_action(action)
        native = self.controller.native_action(self.raw[:9], position, quaternion, fingers, self.dt)
        obs, reward, terminated, truncated, info = self.env.step(native)
        self.raw = obs["observation"].copy()
        self.completed = list(info["episode_task_completions"])
        return state_observation(self.raw), reward, terminated, truncated, {"completed": self.completed}

    @property
    def qpos(self):
        return self.data.qpos.copy()

    def site(self, name):
        """The world position (3,) of a site of the model, e.g. 'microhandle_site'."""
        return self.data.site(name).xpos.copy()

    def ee_pose(self):
        """The `end_effector` site's true position (3,) and quaternion (4,)."""
        return self.controller.forward(self.data.qpos[:9])


def _poses_from_joints(controller, joints):
    """Joint positions (T, >= 9) -> actions (T, 9) on A: the forward kinematics of the site, and the fingers."""
    poses = [controller.forward(q) for q in joints]
    return to_action(np.array([p for p, _ in poses]), np.array([q for _, q in poses]), joints[:, 7:9])


def _controller():
    import gymnasium_robotics

    gymnasium.register_envs(gymnasium_robotics)
    return PoseController(gymnasium.make("FrankaKitchen-v1", disable_env_checker=True).unwrapped.model)


def _read(h5, key, path):
    if key not in h5:
        raise ValueError(f"{path} has no {key!r}")
    return np.asarray(h5[key][()])


def load_minari(path):
    """Episodes [(obs (T, 30), actions (T, 9) on A)] of a minari Franka Kitchen main_data.hdf5, or of our
    expert's file in that layout (whose actions are the commanded poses already). Joint-space actions are
    replaced by the pose that forward kinematics gives for the next observed joints."""
    import h5py

    path, episodes, controller = pathlib.Path(path), [], None
    with h5py.File(path, "r") as h5:
        names = sorted((k for k in h5 if k.startswith("episode_")), key=lambda k: int(k.split("_")[1]))
        if not names:
            raise ValueError(f"{path} has no episode_N groups (minari's layout)")
        poses = h5.attrs.get("actions") == "pose"
        for name in names:
            obs = _read(h5, f"{name}/observations/observation", path).astype(np.float64)
            actions = _read(h5, f"{name}/actions", path).astype(np.float64)
            if obs.ndim != 2 or obs.shape[1] != 59 or actions.shape != (len(obs) - 1, 9):
                raise ValueError(f"{path}: {name}/observations/observation must be (T+1, 59) and {name}/actions "
                                 f"(T, 9), got {obs.shape} and {actions.shape}")
            if not poses:
                controller = controller or _controller()
                actions = _poses_from_joints(controller, obs[1:, :9])
            episodes.append((state_observation(obs[:-1]), actions))
    return episodes


def load_d4rl(path):
    """Episodes [(obs (T, 30), actions (T, 9) on A)] of a D4RL kitchen hdf5: observations (N, 60) (joints 9,
    objects 21, goal 30), actions (N, 9) joint velocities, terminals (N,) and, where the file has them, timeouts
    (N,) ending the episodes (D4RL's loader takes timeouts as optional; its kitchen generator writes none).
    Each step's action becomes the pose of the next step's joints (the last step of an episode keeps its own)."""
    import h5py

    path = pathlib.Path(path)
    with h5py.File(path, "r") as h5:
        obs, actions = _read(h5, "observations", path).astype(np.float64), _read(h5, "actions", path)
        terminals = _read(h5, "terminals", path).astype(bool)
        timeouts = _read(h5, "timeouts", path).astype(bool) if "timeouts" in h5 else np.zeros_like(terminals)
    n = len(obs)
    shapes_fit = obs.ndim == 2 and obs.shape[1] == 60 and actions.shape == (n, 9)
    if not (shapes_fit and terminals.shape == timeouts.shape == (n,)):
        raise ValueError(f"{path}: observations must be (N, 60), actions (N, 9), terminals and timeouts (N,), got "
                         f"{obs.shape}, {actions.shape}, {terminals.shape} and {timeouts.shape}")
    ends = terminals | timeouts
    ends[-1] = True
    controller, episodes, start = _controller(), [], 0
    for end in np.flatnonzero(ends) + 1:
        joints = obs[start:end, :9]
        next_joints = np.concatenate([joints[1:], joints[-1:]])
        episodes.append((obs[start:end, :30], _poses_from_joints(controller, next_joints)))
        start = end
    return episodes


def load_demonstrations(path):
    """The episodes of a kitchen hdf5 file in minari's layout (episode_N groups) or D4RL's (flat arrays)."""
    import h5py

    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no Franka Kitchen demonstrations at {path}; generate them with "
                                f"python -m envs.experts.kitchen --out {path}")
    try:
        with h5py.File(path, "r") as h5:
            flat = "observations" in h5 and not isinstance(h5["observations"], h5py.Group)
    except OSError as error:
        raise ValueError(f"{path} is not a readable hdf5 file: {error}") from None
    return load_d4rl(path) if flat else load_minari(path)


def episodes_to_arrays(episodes):
    """Episodes -> obs (N, 30), actions (N, 9) with their quaternions pinned to one hemisphere, episode_ends (E,)."""
    obs = np.concatenate([o for o, _ in episodes])
    actions = np.concatenate([a for _, a in episodes])
    actions[:, 3:7], _ = pin_quaternions(actions[:, 3:7])
    return obs, actions, np.cumsum([len(o) for o, _ in episodes])


def training_data(options):
    """The windows of the demonstrations at options.data."""
    obs, actions, ends = episodes_to_arrays(load_demonstrations(pathlib.Path(options.data)))
    return envs.windows(obs, actions, ends, To, Tp)


def evaluate(policy, options):
    """Roll the policy out on options.episodes (default 50) episodes from seeds 100000 + i, all in lock step, 280
    steps each: observe, ask for a chunk of Tp poses, execute its first Ta through the controller.
    Returns the success rate (%, >= 4 subtasks), the mean number of subtasks and the per-episode counts."""
    from tqdm import tqdm

    n = EVAL_EPISODES if options.episodes is None else options.episodes
    steps = EVAL_STEPS if options.horizon is None else options.horizon
    sims = [KitchenPoseEnv(max_steps=steps) for _ in range(n)]
    history = [[e.reset(seed=EVAL_SEED + i)[0]] * To for i, e in enumerate(sims)]
    for _ in tqdm(range(0, steps, Ta), desc="kitchen rollouts", unit="chunk", leave=False):
        chunk = policy(np.stack([np.stack(h[-To:]) for h in history]))  # (n, Tp, 9)
        for i, env in enumerate(sims):
            for action in chunk[i, :Ta]:
                obs, *_ = env.step(action)
                history[i].append(obs)
    counts = np.array([len(e.completed) for e in sims])
    return {"success": float(100 * np.mean(counts >= SUCCESS_SUBTASKS)), "subtasks": float(counts.mean()),
            "per_episode": counts.tolist(), "completed": [e.completed for e in sims]}


def table(name, results):
    """One row in the layout of Table III: success rate (%) per NFE, and the mean number of subtasks."""
    return envs.nfe_table(name, results, (("succ%", "success", 6, ".1f"), ("tasks", "subtasks", 6, ".2f")),
                          name_width=13)


TASKS = {"kitchen": envs.Task(
    "kitchen", ACTION_MANIFOLD, To, Tp, Ta, EPOCHS, data=DEFAULT_DATA, obs_kinds=("state",), windows=training_data,
    evaluate=evaluate, table=table, prior="hemi", expert="envs.experts.kitchen")}  # Table III's -uni and -hemi rows
