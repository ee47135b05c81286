"""Robomimic Tool Hang and Transport (paper Sec. IV-A-1): robosuite's ToolHang and TwoArmTransport, the Euclidean
regime, where the Riemannian methods reduce to their Euclidean forms and DP is the diffusion baseline; and robomimic's
two easiest tasks, Lift (robosuite's Lift: pick the cube up) and Can (PickPlaceCan: the can from one bin into its
compartment of the other), which the paper does not report, as the check that the pipeline can learn at all.

Simulation: robosuite 1.5 on MuJoCo 3.3 (the `robomimic` extra), headless, with robomimic's settings: Panda arms
with their default grippers, control at 20 Hz, episodes of at most 400 steps (Lift, Can) or 700 (Tool Hang, Transport); Transport with two Pandas facing each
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
on Tool Hang, 41 on Transport, 10 on Lift, 14 on Can: 53, 59, 19 and 23 numbers in all); "image" adds robomimic's
cameras (ROBOSUITE: Tool Hang's side view and wrist at 240 x 240, Transport's two shoulder and two wrist cameras,
Lift's and Can's agent view and wrist at 84 x 84; offscreen
rendering, headless with MUJOCO_GL=egl, uint8 frames flipped upright). Chunks: Tp = 16 actions, the first
Ta = 8 executed. Success: robosuite's own check (Tool Hang: frame in the stand and tool hung on it; Transport:
payload in the target bin and trash in the trash bin; Lift: the cube 4 cm over the table; Can: the can in its
compartment). Evaluation: 50 episodes from seeds 100000 + i, at most the task's horizon, success if the check holds
at any step. Tool Hang's first observation: robosuite computes its object-to-hand entries of "object" before the
object poses they read from a cache that reset empties, so a bare reset gives 21 of them as zeros and every later
observation has them one step late; `reset` observes once more, the state unchanged, so that the first
observation has them as every later one does (a difference from robomimic's recordings, whose first observation
has the zeros).

Dataset layout: robomimic's hdf5 (h5py): group `data` with attribute `env_args` (JSON: env_name, env_version
(robosuite's version), type 1, env_kwargs that recreate the environment) and `total`; `data/demo_N` with
attributes `num_samples` and `model_file` (the episode's MJCF XML, which robomimic's playback loads before the
states) and datasets obs/<key>, next_obs/<key>, actions (T, D), rewards (T,), dones (T,), states (T, S) (MuJoCo's
flattened state); `mask/train` and `mask/valid`, the demo names (byte strings) of robomimic's 90/10 split (its
split_train_val.py). `load_hdf5` reads robomimic's own files (low-dim or image) and ours; `write_hdf5`
writes ours atomically (python -m envs.experts.robomimic records the demonstrations; the default --data,
data/<task>_expert.hdf5, is recorded on first use).

Exports: TASKS (the "lift", "can", "toolhang" and "transport" Tasks), ROBOSUITE, To, Tp, Ta, EPOCHS, state_keys, camera_keys,
default_data, env_args, env_kwargs, make_env, RobomimicEnv, load_hdf5, write_hdf5, training_data, Episode, evaluate,
table.
"""
import functools
import json
import pathlib

import numpy as np

import envs
from envs.workers import rollouts
from manifolds import Euclidean

To, Tp, Ta = 2, 16, 8
EPOCHS = 50  # train.py's default; see "Default budgets" in `git show ae17340:RESULTS.md`
CONTROL_HZ = 20
EVAL_EPISODES, EVAL_SEED, EVAL_BATCH = 50, 100_000, 10  # EVAL_BATCH episodes run in lock step
ARM_KEYS = ("eef_pos", "eef_quat", "gripper_qpos")
ROBOSUITE = {  # our task name -> robosuite environment, robots, extra kwargs, arms, robomimic's cameras and horizon
    "lift": {"env_name": "Lift", "robots": ["Panda"], "kwargs": {}, "arms": 1,
             "cameras": ["agentview", "robot0_eye_in_hand"], "image_size": 84, "horizon": 400},
    "can": {"env_name": "PickPlaceCan", "robots": ["Panda"], "kwargs": {}, "arms": 1,
            "cameras": ["agentview", "robot0_eye_in_hand"], "image_size": 84, "horizon": 400},
    "toolhang": {"env_name": "ToolHang", "robots": ["Panda"], "kwargs": {}, "arms": 1,
                 "cameras": ["sideview", "robot0_eye_in_hand"], "image_size": 240, "horizon": 700},
    "transport": {"env_name": "TwoArmTransport", "robots": ["Panda", "Panda"],
                  "kwargs": {"env_configuration": "opposed"}, "arms": 2,
                  "cameras": ["shouldercamera0", "shouldercamera1", "robot0_eye_in_hand", "robot1_eye_in_hand"],
                  "image_size": 84, "horizon": 700},
}


def state_keys(task):
    """robomimic's low-dimensional observation keys of a task, in the order they are concatenated."""
    return [f"robot{i}_{k}" for i in range(ROBOSUITE[task]["arms"]) for k in ARM_KEYS] + ["object"]


def camera_keys(task):
    return [f"{c}_image" for c in ROBOSUITE[task]["cameras"]]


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
    spec = ROBOSUITE[task]
    size = spec["image_size"]
    return {"robots": spec["robots"], **spec["kwargs"], "controller_configs": controller_config(),
            "control_freq": CONTROL_HZ, "horizon": spec["horizon"], "ignore_done": True, "reward_shaping": False,
            "use_object_obs": True, "has_renderer": False, "has_offscreen_renderer": cameras,
            "use_camera_obs": cameras, "camera_names": spec["cameras"] if cameras else [],
            "camera_heights": size, "camera_widths": size, "hard_reset": True}  # rebuilt from the seed at each reset


def make_env(task, cameras=False):
    """A robosuite environment of a task (headless; offscreen cameras only if asked for)."""
    if task not in ROBOSUITE:
        raise ValueError(f"unknown robomimic task {task!r}; choose one of {', '.join(ROBOSUITE)}")
    import robosuite

    return robosuite.make(ROBOSUITE[task]["env_name"], **env_kwargs(task, cameras))


def env_args(task, cameras=False):
    """robomimic's `env_args` attribute: what recreates the environment of a dataset, and the robosuite version
    that recorded it (robomimic warns when it differs from the installed one)."""
    import robosuite

    return {"env_name": ROBOSUITE[task]["env_name"], "env_version": robosuite.__version__, "type": 1,
            "env_kwargs": env_kwargs(task, cameras)}


class RobomimicEnv:
    """One episode at a time of a task: reset(seed) -> obs; step(action (D,)) -> (obs, reward, success, info).
    obs is a dict of robomimic's keys (state keys, and camera keys with cameras=True); `state_vector(obs)` gives
    the concatenated state observation. info holds "success" and the simulator's flattened "state"."""

    def __init__(self, task, cameras=False):
        self.task, self.cameras = task, cameras
        self.env = make_env(task, cameras)
        self.action_dim = 7 * ROBOSUITE[task]["arms"]

    def reset(self, seed=None):
        if seed is not None:
            np.random.seed(seed)  # robosuite's placements and joint noise come from numpy's global generator
        self.steps = 0
        self.env.reset()
        # robosuite lists Tool Hang's object-to-hand sensors before the object-pose sensors they read from the
        # observation cache, which reset empties: its first observation has them at zero (21 entries of
        # "object"), and every later one has them from the step before. A second pass over the sensors, the
        # state unchanged, fills them as every later observation has them.
        return self._observation(self.env._get_observations(force_update=True))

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

    def model_xml(self):
        """The MJCF XML of the current episode's scene, as robosuite's data collection stores it (`model_file`)."""
        return self.env.sim.model.get_xml()

    def _observation(self, raw):
        obs = {k: np.asarray(raw["object-state" if k == "object" else k], np.float64) for k in state_keys(self.task)}
        if self.cameras:
            obs.update({k: raw[k][::-1].copy() for k in camera_keys(self.task)})  # OpenGL frames are upside down
        return obs

    def state_vector(self, obs):
        return np.concatenate([obs[k] for k in state_keys(self.task)])


def write_hdf5(path, demos, env_arguments, attrs=None, valid_ratio=0.1):
    """Demonstrations in robomimic's layout, atomically. demos: a list of dicts with "obs" {key: (T, ...)},
    "next_obs", "actions" (T, D), "rewards" (T,), "dones" (T,), "states" (T, S), optional "attrs" (stored on the
    demo; robomimic's playback needs "model_file"); attrs are stored on `data`. mask/valid holds
    int(valid_ratio * len(demos)) demos drawn with a fixed seed, mask/train the others, as split_train_val.py
    splits them."""
    import h5py

    from atomic import write_atomically

    names = [f"demo_{i}" for i in range(len(demos))]
    valid = set(np.random.default_rng(0).choice(len(demos), int(valid_ratio * len(demos)), replace=False).tolist())

    def write(f):
        with h5py.File(f, "w") as h5:
            data = h5.create_group("data")
            data.attrs["env_args"] = json.dumps(env_arguments)
            data.attrs["total"] = int(sum(len(d["actions"]) for d in demos))
            for name, value in (attrs or {}).items():
                data.attrs[name] = value
            for name, demo in zip(names, demos):
                group = data.create_group(name)
                group.attrs["num_samples"] = len(demo["actions"])
                for key, value in demo.get("attrs", {}).items():
                    group.attrs[key] = value
                for part in ("obs", "next_obs"):
                    for key, value in demo[part].items():
                        compression = "gzip" if value.ndim == 4 else None  # camera frames
                        group.create_dataset(f"{part}/{key}", data=value, compression=compression)
                for key in ("actions", "rewards", "dones", "states"):
                    group.create_dataset(key, data=demo[key])
            for split, keep in (("train", False), ("valid", True)):
                h5[f"mask/{split}"] = np.array([n for i, n in enumerate(names) if (i in valid) == keep], dtype="S")

    write_atomically(path, write)


def load_hdf5(path, obs_keys, filter_key=None):
    """Read a robomimic hdf5 file: (env_args dict, list of episodes {"obs": {key: (T, ...)}, "actions": (T, D),
    "dones": (T,)}) in demo_N order, only the demos of mask/<filter_key> when given. Errors name the file and field."""
    import h5py

    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no robomimic dataset at {path}; record one with python -m envs.experts.robomimic "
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


def training_data(task, options):
    """The windows of the demonstrations at options.data: obs (N, To, d), or with options.obs = "image" a dict
    {"state": (N, To, d), "<camera>_image": (N, To, H, W, 3) uint8}; chunks (N, Tp, D)."""
    path = pathlib.Path(options.data)
    cams = camera_keys(task) if options.obs == "image" else []
    _, episodes = load_hdf5(path, state_keys(task) + cams)
    dim = 7 * ROBOSUITE[task]["arms"]
    if episodes[0]["actions"].shape[1] != dim:
        raise ValueError(f"{path}: actions have {episodes[0]['actions'].shape[1]} dimensions, {task} has {dim}")
    state = np.concatenate([np.concatenate([e["obs"][k].astype(np.float64) for k in state_keys(task)], 1)
                            for e in episodes])
    obs = {"state": state, **{k: np.concatenate([e["obs"][k] for e in episodes]) for k in cams}} if cams else state
    actions, ends = np.concatenate([e["actions"] for e in episodes]), np.cumsum([len(e["actions"]) for e in episodes])
    return envs.windows(obs, actions, ends, To, Tp)


def _stack(history, cams):
    """The last To observations of each live episode, as the policy takes them."""
    state = np.stack([np.stack([h["state"] for h in hist[-To:]]) for hist in history])
    if not cams:
        return state
    return {"state": state, **{k: np.stack([np.stack([h[k] for h in hist[-To:]]) for hist in history]) for k in cams}}


def _grasping(env, body):
    """Whether the arm's fingers hold the object whose body is named (robosuite's own grasp test)."""
    return env._check_grasp(gripper=env.robots[0].gripper, object_geoms=body)


STAGES = {  # task -> stage name -> test on the robosuite environment; an episode reaches a stage at any step
    "lift": {"cube grasped": lambda env: _grasping(env, env.cube)},
    "can": {"can grasped": lambda env: _grasping(env, env.objects[env.object_id]),
            "can lifted": lambda env: env.sim.data.body_xpos[env.obj_body_id["Can"]][2] > env.bin1_pos[2] + 0.1},
    "toolhang": {"frame in stand": lambda env: env._check_frame_assembled()},
    "transport": {"trash in trash bin": lambda env: env.transport.trash_in_trash_bin,
                  "hammer in target bin": lambda env: env.transport.payload_in_target_bin},
}


class Episode:
    """One evaluation episode in its own simulator, as envs/workers.py runs it: reset(seed) -> the first observation
    record; advance(actions (Ta, D)) -> (a record per step executed, finished: success or the horizon reached);
    result() -> its success, steps and the STAGES it reached at some step. A record holds "state" (the state
    vector) and, with cameras, the camera frames."""

    def __init__(self, task, cameras, horizon):
        self.task, self.cams, self.horizon = task, camera_keys(task) if cameras else [], horizon
        self.env = RobomimicEnv(task, cameras=cameras)

    def reset(self, seed):
        self.steps, self.success, self.stages = 0, False, dict.fromkeys(STAGES[self.task], False)
        return self._record(self.env.reset(seed=seed))

    def advance(self, actions):
        records = []
        for action in actions:
            obs, _, done, _ = self.env.step(action)
            records.append(self._record(obs))
            self.steps += 1
            for name, reached in STAGES[self.task].items():
                self.stages[name] |= bool(reached(self.env.env))
            if done or self.steps >= self.horizon:
                self.success = done
                return records, True
        return records, False

    def result(self):
        return {"success": self.success, "steps": self.steps, "stages": self.stages}

    def close(self):
        self.env.env.close()

    def _record(self, obs):
        return {"state": self.env.state_vector(obs), **{k: obs[k] for k in self.cams}}


def evaluate(task, policy, options, batch=EVAL_BATCH, workers=None):
    """Roll the policy out on options.episodes (default 50) episodes from seeds 100000 + i, `batch` of them in
    lock step, at most 700 steps each: observe, ask for a chunk of Tp actions, execute its first Ta.
    Returns the success rate (%), per-episode successes and steps, and the share (%) of episodes that reached
    each of the task's STAGES at some step. options.horizon caps the episodes (tests, quick looks).
    The simulators run in `workers` processes (None: the environment variable RMFP_EVAL_WORKERS, default 0: in
    this process; envs/workers.py), the policy in this one, its calls the same whatever the number: a seeded
    policy gives the same per-episode results."""
    n = EVAL_EPISODES if options.episodes is None else options.episodes
    horizon = ROBOSUITE[task]["horizon"] if options.horizon is None else options.horizon
    cams = camera_keys(task) if options.obs == "image" else []
    results = rollouts(functools.partial(Episode, task, bool(cams), horizon), [EVAL_SEED + i for i in range(n)],
                       policy, functools.partial(_stack, cams=cams), action_horizon=Ta, horizon=horizon, keep=To,
                       batch=batch, workers=workers, desc=f"{task} rollouts")
    success = np.array([r["success"] for r in results], bool)
    return {"success": float(100 * success.mean()), "per_episode": success.astype(int).tolist(),
            "steps": [r["steps"] for r in results],
            "stages": {name: float(100 * np.mean([r["stages"][name] for r in results])) for name in STAGES[task]}}


def table(name, results):
    """One row in the layout of Tables IV and V: success rate (%) per NFE; below it, the share (%) of episodes
    that reached each stage."""
    rows = [envs.nfe_table(name, results, (("success", "success", 8, ".1f"),))]
    for stage in results[0]["stages"]:
        rows.append(f"  {stage}: " + " ".join(f"{r['stages'][stage]:.1f}" for r in results))
    return "\n".join(rows)


TASKS = {task: envs.Task(
    task, Euclidean(7 * spec["arms"]), To, Tp, Ta, EPOCHS, data=default_data(task), obs_kinds=("state", "image"),
    windows=functools.partial(training_data, task), evaluate=functools.partial(evaluate, task), table=table,
    expert="envs.experts.robomimic") for task, spec in ROBOSUITE.items()}
