"""Robomimic Tool Hang and Transport (paper Sec. IV-A-1): robosuite's ToolHang and TwoArmTransport, the Euclidean
regime, where the Riemannian methods reduce to their Euclidean forms and DP is the diffusion baseline.

Simulation: robosuite 1.5 on MuJoCo 3.3 (the `robomimic` extra), headless, with robomimic's settings: Panda arms
with their default grippers, control at 20 Hz, episodes of at most 700 steps; Transport with two Pandas facing each
other across the two tables ("opposed", robomimic's "single-arm-opposed"). Each arm runs robosuite's
operational-space controller on pose deltas (OSC_POSE: kp 150, critically damped; an action in [-1, 1] scales to
5 cm of position and 0.5 rad of axis-angle rotation) in the world frame, as robomimic's datasets were recorded
(robosuite 1.5's default is the robot's base frame; the two agree for Tool Hang's unrotated base, not for
Transport's). Reset from a seed: robosuite draws its object placements and joint noise from numpy's global
generator, which `RobomimicEnv.reset(seed)` seeds.

Action manifold: Euclidean R^7 per arm (3 position deltas, 3 rotation deltas, the gripper: -1 open, +1 closed),
R^7 on Tool Hang and R^14 (robot0 then robot1) on Transport; on it Exp and Log are + and -, so RFMP, RMFP and
RDP take their Euclidean forms (tests/test_robomimic.py checks it through this manifold).

Observations, To = 2 stacked: "state" (default), robomimic's low-dimensional keys concatenated in order,
per arm eef_pos (3), eef_quat (4, x y z w), gripper_qpos (2), then "object" (robosuite's object-state: 44 numbers
on Tool Hang, 41 on Transport); "image" adds robomimic's cameras (offscreen rendering, uint8 frames flipped
upright). Chunks: Tp = 16 actions, the first Ta = 8 executed. Success: robosuite's own check (Tool Hang: frame in
the stand and tool hung on it; Transport: payload in the target bin and trash in the trash bin). Evaluation:
50 episodes from seeds 100000 + i, at most 700 steps, success if the check holds at any step.

Dataset layout: robomimic's hdf5 (h5py): group `data` with attribute `env_args` (JSON: env_name, type 1,
env_kwargs that recreate the environment) and `total`; `data/demo_N` with attribute `num_samples` and datasets
obs/<key>, next_obs/<key>, actions (T, D), rewards (T,), dones (T,), states (T, S) (MuJoCo's flattened state);
an optional `mask` group. `load_hdf5` reads robomimic's own files (low-dim or image) and ours; `write_hdf5`
writes ours atomically (robomimic_expert.py records the demonstrations).

Exports: TASKS, To, Tp, Ta, EPOCHS, for_task, state_keys, camera_keys, default_data, env_args, env_kwargs, make_env,
RobomimicEnv, load_hdf5, write_hdf5, windows, training_data, evaluate, table.
"""
import json
import pathlib

import numpy as np

from manifolds import Euclidean

To, Tp, Ta = 2, 16, 8
EPOCHS = 50  # train.py's default; see README, "Robomimic"
HORIZON, CONTROL_HZ = 700, 20
EVAL_EPISODES, EVAL_SEED = 50, 100_000
ARM_KEYS = ("eef_pos", "eef_quat", "gripper_qpos")
TASKS = {  # our task name -> robosuite environment, robots, extra kwargs, arms and robomimic's cameras
    "toolhang": {"env_name": "ToolHang", "robots": ["Panda"], "kwargs": {}, "arms": 1,
                 "cameras": ["sideview", "robot0_eye_in_hand"], "image_size": 240},
    "transport": {"env_name": "TwoArmTransport", "robots": ["Panda", "Panda"],
                  "kwargs": {"env_configuration": "opposed"}, "arms": 2,
                  "cameras": ["shouldercamera0", "shouldercamera1", "robot0_eye_in_hand", "robot1_eye_in_hand"],
                  "image_size": 84},
}


def for_task(task):
    """The task interface of envs/__init__.py for one of TASKS: this module's functions and the task's
    ACTION_MANIFOLD, R^7 per arm."""
    import types

    if task not in TASKS:
        raise ValueError(f"unknown robomimic task {task!r}; choose one of {', '.join(TASKS)}")
    return types.SimpleNamespace(ACTION_MANIFOLD=Euclidean(7 * TASKS[task]["arms"]), To=To, Tp=Tp, Ta=Ta,
                                 EPOCHS=EPOCHS, training_data=training_data, evaluate=evaluate, table=table)


def state_keys(task):
    """robomimic's low-dimensional observation keys of a task, in the order they are concatenated."""
    return [f"robot{i}_{k}" for i in range(TASKS[task]["arms"]) for k in ARM_KEYS] + ["object"]


def camera_keys(task):
    return [f"{c}_image" for c in TASKS[task]["cameras"]]


def default_data(task):
    return f"data/{task}_expert.hdf5"


def controller_config():
    """robosuite's Panda OSC_POSE configuration with deltas in the world frame, as robomimic recorded them."""
    from robosuite import load_composite_controller_config

    config = load_composite_controller_config(robot="Panda")
    config["body_parts"]["right"]["input_ref_frame"] = "world"
    return config


def env_kwargs(task, cameras=False):
    """Everything robosuite.make needs besides env_name, as robomimic's env_args["env_kwargs"] holds it."""
    spec = TASKS[task]
    size = spec["image_size"]
    return {"robots": spec["robots"], **spec["kwargs"], "controller_configs": controller_config(),
            "control_freq": CONTROL_HZ, "horizon": HORIZON, "ignore_done": True, "reward_shaping": False,
            "use_object_obs": True, "has_renderer": False, "has_offscreen_renderer": cameras,
            "use_camera_obs": cameras, "camera_names": spec["cameras"] if cameras else [],
            "camera_heights": size, "camera_widths": size, "hard_reset": True}  # rebuilt from the seed at each reset


def make_env(task, cameras=False):
    """A robosuite environment of a task (headless; offscreen cameras only if asked for)."""
    if task not in TASKS:
        raise ValueError(f"unknown robomimic task {task!r}; choose one of {', '.join(TASKS)}")
    import robosuite

    return robosuite.make(TASKS[task]["env_name"], **env_kwargs(task, cameras))


def env_args(task, cameras=False):
    """robomimic's `env_args` attribute: what recreates the environment of a dataset."""
    return {"env_name": TASKS[task]["env_name"], "type": 1, "env_kwargs": env_kwargs(task, cameras)}


class RobomimicEnv:
    """One episode at a time of a task: reset(seed) -> obs; step(action (D,)) -> (obs, reward, success, info).
    obs is a dict of robomimic's keys (state keys, and camera keys with cameras=True); `state_vector(obs)` gives
    the concatenated state observation. info holds "success" and the simulator's flattened "state"."""

    def __init__(self, task, cameras=False):
        self.task, self.cameras = task, cameras
        self.env = make_env(task, cameras)
        self.action_dim = 7 * TASKS[task]["arms"]

    def reset(self, seed=None):
        if seed is not None:
            np.random.seed(seed)  # robosuite's placements and joint noise come from numpy's global generator
        self.steps = 0
        return self._observation(self.env.reset())

    def step(self, action):
        action = np.asarray(action, np.float64)
        if action.shape != (self.action_dim,):
            raise ValueError(f"{self.task} takes actions of shape ({self.action_dim},), got {action.shape}")
        raw, reward, _, _ = self.env.step(np.clip(action, -1, 1))
        self.steps += 1
        success = bool(self.env._check_success())
        return self._observation(raw), float(reward), success, {"success": success, "state": self.sim_state()}

    def sim_state(self):
        return np.array(self.env.sim.get_state().flatten())

    def _observation(self, raw):
        obs = {k: np.asarray(raw["object-state" if k == "object" else k], np.float64) for k in state_keys(self.task)}
        if self.cameras:
            obs.update({k: raw[k][::-1].copy() for k in camera_keys(self.task)})  # OpenGL frames are upside down
        return obs

    def state_vector(self, obs):
        return np.concatenate([obs[k] for k in state_keys(self.task)])


def write_hdf5(path, demos, env_arguments, attrs=None):
    """Demonstrations in robomimic's layout, atomically. demos: a list of dicts with "obs" {key: (T, ...)},
    "next_obs", "actions" (T, D), "rewards" (T,), "dones" (T,), "states" (T, S), optional "attrs" (stored on the
    demo); attrs are stored on `data`."""
    import h5py

    from atomic import write_atomically

    def write(f):
        with h5py.File(f, "w") as h5:
            data = h5.create_group("data")
            data.attrs["env_args"] = json.dumps(env_arguments)
            data.attrs["total"] = int(sum(len(d["actions"]) for d in demos))
            for name, value in (attrs or {}).items():
                data.attrs[name] = value
            for i, demo in enumerate(demos):
                group = data.create_group(f"demo_{i}")
                group.attrs["num_samples"] = len(demo["actions"])
                for name, value in demo.get("attrs", {}).items():
                    group.attrs[name] = value
                for part in ("obs", "next_obs"):
                    for key, value in demo[part].items():
                        compression = "gzip" if value.ndim == 4 else None  # camera frames
                        group.create_dataset(f"{part}/{key}", data=value, compression=compression)
                for key in ("actions", "rewards", "dones", "states"):
                    group.create_dataset(key, data=demo[key])

    write_atomically(path, write)


def load_hdf5(path, obs_keys, filter_key=None):
    """Read a robomimic hdf5 file: (env_args dict, list of episodes {"obs": {key: (T, ...)}, "actions": (T, D),
    "dones": (T,)}) in demo_N order, only the demos of mask/<filter_key> when given. Errors name the file and field."""
    import h5py

    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no robomimic dataset at {path}; record one with python envs/robomimic_expert.py "
                                f"--task toolhang|transport --out {path}")
    with h5py.File(path, "r") as h5:
        if "data" not in h5:
            raise ValueError(f"{path} has no 'data' group (robomimic's layout: data/demo_N/{{obs, actions, dones}})")
        data = h5["data"]
        if "env_args" not in data.attrs:
            raise ValueError(f"{path}: data has no 'env_args' attribute (the JSON that recreates the environment)")
        arguments = json.loads(data.attrs["env_args"])
        if filter_key is not None:
            if f"mask/{filter_key}" not in h5:
                raise ValueError(f"{path} has no mask/{filter_key}")
            names = [n.decode() if isinstance(n, bytes) else str(n) for n in h5[f"mask/{filter_key}"][:]]
        else:
            names = sorted((n for n in data if n.startswith("demo_")), key=lambda n: int(n.split("_")[1]))
        if not names:
            raise ValueError(f"{path}: data holds no demo_N group")
        episodes = []
        for name in names:
            demo = data[name]
            for field in ("actions", "dones", "obs"):
                if field not in demo:
                    raise ValueError(f"{path}: data/{name} has no {field!r}")
            missing = [k for k in obs_keys if k not in demo["obs"]]
            if missing:
                raise ValueError(f"{path}: data/{name}/obs has no {', '.join(missing)} (it has "
                                 f"{', '.join(demo['obs'])})")
            actions = np.asarray(demo["actions"][:], np.float64)
            obs = {k: np.asarray(demo["obs"][k][:]) for k in obs_keys}
            n = len(actions)
            bad = [k for k, v in obs.items() if len(v) != n]
            if actions.ndim != 2 or bad or len(demo["dones"]) != n:
                raise ValueError(f"{path}: data/{name} has {n} actions but obs {', '.join(bad) or ''} or dones of "
                                 "other lengths")
            episodes.append({"obs": obs, "actions": actions, "dones": np.asarray(demo["dones"][:])})
    return arguments, episodes


def windows(obs, actions, obs_horizon=To, horizon=Tp):
    """Every (observation stack, action chunk) of one episode, indices clamped to it (as envs/pusht.py):
    obs (T, ...), actions (T, D) -> (T, To, ...), (T, Tp, D)."""
    k = np.arange(len(actions))[:, None]
    last = len(actions) - 1
    return obs[np.clip(k + np.arange(1 - obs_horizon, 1), 0, last)], actions[np.clip(k + np.arange(horizon), 0, last)]


def _task_options(args):
    task = args.task
    data = getattr(args, "robomimic_data", "") or default_data(task)
    obs_type = getattr(args, "robomimic_obs", "state")
    if obs_type not in ("state", "image"):
        raise ValueError(f"robomimic_obs must be state or image, got {obs_type!r}")
    return task, pathlib.Path(data), obs_type


def training_data(args):
    """The windows of the demonstrations at args.robomimic_data (default data/<task>_expert.hdf5, recorded by the
    scripted expert on first use): obs (N, To, d), or with robomimic_obs="image" a dict {"state": (N, To, d),
    "<camera>_image": (N, To, H, W, 3) uint8}; chunks (N, Tp, D)."""
    task, path, obs_type = _task_options(args)
    if not path.exists() and str(path) == default_data(task):
        from envs import robomimic_expert
        robomimic_expert.generate(task, path, cameras=obs_type == "image")
    cams = camera_keys(task) if obs_type == "image" else []
    _, episodes = load_hdf5(path, state_keys(task) + cams)
    dim = 7 * TASKS[task]["arms"]
    if episodes[0]["actions"].shape[1] != dim:
        raise ValueError(f"{path}: actions have {episodes[0]['actions'].shape[1]} dimensions, {task} has {dim}")
    states, images, chunks = [], {k: [] for k in cams}, []
    for episode in episodes:
        state = np.concatenate([episode["obs"][k].astype(np.float64) for k in state_keys(task)], 1)
        o, a = windows(state, episode["actions"])
        states.append(o), chunks.append(a)
        for k in cams:
            images[k].append(windows(episode["obs"][k], episode["actions"])[0])
    chunks = np.concatenate(chunks)
    if not cams:
        return np.concatenate(states), chunks
    return {"state": np.concatenate(states), **{k: np.concatenate(v) for k, v in images.items()}}, chunks


def _stack(history, cams):
    """The last To observations of each live episode, as the policy takes them."""
    state = np.stack([np.stack([h["state"] for h in hist[-To:]]) for hist in history])
    if not cams:
        return state
    return {"state": state, **{k: np.stack([np.stack([h[k] for h in hist[-To:]]) for hist in history]) for k in cams}}


STAGES = {  # task -> stage name -> test on the robosuite environment; an episode reaches a stage at any step
    "toolhang": {"frame in stand": lambda env: env._check_frame_assembled()},
    "transport": {"trash in trash bin": lambda env: env.transport.trash_in_trash_bin,
                  "hammer in target bin": lambda env: env.transport.payload_in_target_bin},
}


def evaluate(policy, args):
    """Roll the policy out on args.episodes (default 50) episodes from seeds 100000 + i, args.batch (default 10)
    of them in lock step, at most 700 steps each: observe, ask for a chunk of Tp actions, execute its first Ta.
    Returns the success rate (%), per-episode successes and steps, and the share (%) of episodes that reached
    each of the task's STAGES at some step. args.horizon caps the episodes (tests)."""
    from tqdm import tqdm

    task, _, obs_type = _task_options(args)
    n = getattr(args, "episodes", 0) or EVAL_EPISODES
    batch = getattr(args, "batch", 0) or 10
    horizon = getattr(args, "horizon", 0) or HORIZON  # shorter only for tests and quick looks
    cams = camera_keys(task) if obs_type == "image" else []
    success, lengths = np.zeros(n, bool), np.zeros(n, int)
    stages = {name: np.zeros(n, bool) for name in STAGES[task]}
    bar = tqdm(total=n * horizon, desc=f"{task} rollouts", unit="step", leave=False)
    for first in range(0, n, batch):
        ids = list(range(first, min(n, first + batch)))
        envs = [RobomimicEnv(task, cameras=bool(cams)) for _ in ids]
        history = []
        for env, i in zip(envs, ids):
            obs = env.reset(seed=EVAL_SEED + i)
            history.append([{"state": env.state_vector(obs), **{k: obs[k] for k in cams}}] * To)
        live = list(range(len(ids)))
        for _ in range(0, horizon, Ta):
            chunk = policy(_stack([history[j] for j in live], cams))  # (B, Tp, D)
            for row, j in enumerate(list(live)):
                for action in chunk[row, :Ta]:
                    obs, _, done, _ = envs[j].step(action)
                    history[j].append({"state": envs[j].state_vector(obs), **{k: obs[k] for k in cams}})
                    history[j] = history[j][-To:]
                    lengths[ids[j]] += 1
                    for name, reached in STAGES[task].items():
                        stages[name][ids[j]] |= bool(reached(envs[j].env))
                    bar.update()
                    if done or lengths[ids[j]] >= horizon:
                        success[ids[j]] = done
                        live.remove(j)
                        bar.update(horizon - lengths[ids[j]])
                        break
            if not live:
                break
        for env in envs:
            env.env.close()
    bar.close()
    return {"success": float(100 * success.mean()), "per_episode": success.astype(int).tolist(),
            "steps": lengths.tolist(), "stages": {name: float(100 * r.mean()) for name, r in stages.items()}}


def table(name, results):
    """One row in the layout of Tables IV and V: success rate (%) per NFE; below it, the share (%) of episodes
    that reached each stage."""
    head = "Method    " + "".join(f"| NFE {r['nfe']:<4}" for r in results)
    rows = [f"{name:<10}" + "".join(f"| {r['success']:<8.1f}" for r in results)]
    for stage in results[0].get("stages", {}):
        rows.append(f"  {stage}: " + " ".join(f"{r['stages'][stage]:.1f}" for r in results))
    return "\n".join([head, *rows])
