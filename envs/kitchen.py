"""Franka Kitchen on R^3 x S^3 x R^2 (paper Sec. IV-A-1): end-effector pose control of gymnasium-robotics'
FrankaKitchen-v1 (MuJoCo 3.3.7), its demonstrations and its evaluation.

Simulator: FrankaKitchen-v1 (all seven subtasks, 280 steps of 0.08 s), headless. An episode is
a success when at least 4 of the 7 subtasks (microwave, kettle, bottom burner, top burner, light switch,
slide cabinet, hinge cabinet) are completed; a subtask is completed when its joints come within 0.3
(Euclidean norm) of its goal, and counts once it has been. The environment resets to fixed joint positions,
so every episode starts alike and a seed acts through the observation noise only (it enters the controller's
set point through the measured joints). MuJoCo 3.12 and later fail the environment's joint type check, hence the pin.

Observation noise: D4RL's and Diffusion Policy's ratio, NOISE_RATIO = 0.1, for the robot and the objects (v1
registers 0.01 and 0.0005). v1 adds ratio x amp x U(-1, 1) to each observed position, amp being franka_config.xml's
pos_noise_amp: 0.1 on the 9 robot joints, so +-0.01 rad (m for the fingers). For object qpos j (9..29) v1 takes
amp[j - 1] (`robot_pos_noise_amp[8:]`), where D4RL's adept_envs takes amp[j] (`robot_pos_noise_amp[-21:]` of 30,
scaled by its robot ratio too). Measured over 300 resets (observation minus qpos, largest |difference|): +-0.01 on
the joints (standard deviation 0.0054-0.0060, uniform's 0.0058), on qpos 9 (a burner knob), 21-23 (right hinge door,
microwave, kettle x) and 27-29 (kettle quaternion x, y, z); +-0.0005 on 10-11, 18-20, 24-26; +-0.00005 on 12-17.
D4RL's indexing gives +-0.01 to 20-22 and 26-28 instead, +-0.0005 to 9-10, 17-19, 23-25 and 29. Velocities (not in
D4RL's observation): +-0.01 on the joints, the objects' without the shift. v1 scores subtasks on the true positions,
D4RL's and Diffusion Policy's environment on the noisy ones.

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
Evaluation: 50 episodes from seeds 100000 + i, 280 steps each (the registered limit), all in lock step, their
simulators in RMFP_EVAL_WORKERS processes where that variable asks for them (envs/workers.py).

Demonstrations: envs/kitchen_data.py reads the minari, D4RL and Diffusion Policy files (joint space) and labels
their actions with end-effector poses; `training_data` makes its windows.
`python -m envs.experts.kitchen` generates our own, written in the same minari layout with the commanded poses as
actions; the default --data, data/kitchen_expert.hdf5, is recorded on first use.
KitchenPoseEnv.step's info["native"] is the joint action it sent; reset_to starts an episode from a recorded state.

The coordinates (to_action, from_action, pin_quaternions) and the observation's layout (STATE, VELOCITY,
state_observation) are envs/kitchen_data.py's, beside the demonstration files that use them.

Exports: TASKS (the "kitchen" Task), To, Tp, Ta, ACTION_MANIFOLD, EPOCHS, SUBTASKS, NOISE_RATIO, KitchenPoseEnv,
training_data, subtask_shares, Episode, evaluate, table.
"""
import functools

import gymnasium
import numpy as np

import envs
from envs.kitchen_control import PoseController
from envs.kitchen_data import STATE, episodes_to_arrays, from_action, load_demonstrations, state_observation
from envs.workers import rollouts
from manifolds import Euclidean, Product, Sphere

To, Tp, Ta = 2, 16, 8
ACTION_MANIFOLD = Product(Euclidean(3), Sphere(3), Euclidean(2))
EPOCHS = 60  # train.py's default budget here (9360 steps of batch 64), set by the CPU: at 20 the one-NFE entries
# were still climbing (RMF-x1-hemi 2 -> 10 %, RFM-hemi at NFE 10 24 -> 36 %: results/kitchen_budget.json)
SUBTASKS = ("microwave", "kettle", "bottom burner", "top burner", "light switch", "slide cabinet", "hinge cabinet")
SUCCESS_SUBTASKS = 4
EVAL_EPISODES, EVAL_STEPS, EVAL_SEED = 50, 280, 100_000
DEFAULT_DATA = "data/kitchen_expert.hdf5"
NOISE_RATIO = 0.1  # D4RL's and Diffusion Policy's robot and object observation noise ratios (v1 registers 0.01, 0.0005)
KETTLE_QUAT = np.s_[26:30]  # the kettle's free-joint quaternion in qpos


class KitchenPoseEnv(gymnasium.Env):
    """FrankaKitchen-v1 driven by end-effector poses. reset(seed) -> (obs (30,), info); step(action (9,) on A)
    -> (obs, reward, terminated, truncated, info); info["completed"] lists the subtasks done so far."""

    def __init__(self, max_steps=EVAL_STEPS, robot_noise_ratio=NOISE_RATIO, object_noise_ratio=NOISE_RATIO):
        import gymnasium_robotics

        gymnasium.register_envs(gymnasium_robotics)
        self.env = gymnasium.make("FrankaKitchen-v1", max_episode_steps=max_steps, disable_env_checker=True,
                                  robot_noise_ratio=robot_noise_ratio, object_noise_ratio=object_noise_ratio)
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
        return state_observation(self.raw), reward, terminated, truncated, {"completed": self.completed,
                                                                           "native": native}

    def reset_to(self, qpos, qvel=None, seed=None):
        """reset(seed), then a recorded start: joint and object positions qpos (30,) and velocities qvel (29,; zero
        where None) set in the simulator and observed as they are (the kettle's quaternion normalised)."""
        self.reset(seed=seed)
        qpos = np.array(qpos, float)
        qpos[KETTLE_QUAT] /= np.linalg.norm(qpos[KETTLE_QUAT])
        qvel = np.zeros(self.model.nv) if qvel is None else np.asarray(qvel, float)
        self.kitchen.robot_env.set_state(qpos, qvel)
        self.kitchen.robot_env._last_robot_qpos = qpos[:9].copy()  # the measurement the next native action adds to
        self.raw = np.concatenate([qpos[:9], qvel[:9], qpos[9:], qvel[9:]])
        return state_observation(self.raw), {"completed": []}

    @property
    def qpos(self):
        return self.data.qpos.copy()

    def site(self, name):
        """The world position (3,) of a site of the model, e.g. 'microhandle_site'."""
        return self.data.site(name).xpos.copy()

    def ee_pose(self):
        """The `end_effector` site's true position (3,) and quaternion (4,)."""
        return self.controller.forward(self.data.qpos[:9])


def training_data(options):
    """The windows of the demonstrations at options.data (envs/kitchen_data.py reads them)."""
    obs, actions, ends = episodes_to_arrays(load_demonstrations(options.data))
    return envs.windows(obs, actions, ends, To, Tp)


def subtask_shares(counts):
    """{"p1": .., "p7": ..}: the share (%) of episodes with at least k subtasks done, Diffusion Policy's p_k
    (its kitchen runner: np.mean(n_completed >= k) for k = 1..7, as a fraction)."""
    counts = np.asarray(counts)
    return {f"p{k}": float(100 * np.mean(counts >= k)) for k in range(1, len(SUBTASKS) + 1)}


class Episode:
    """One evaluation episode in its own KitchenPoseEnv, as envs/workers.py runs it: reset(seed) -> the first
    observation (30,); advance(poses (Ta, 9)) -> (the observation after each step, finished: `horizon` steps run);
    result() -> the subtasks it completed, in order."""

    def __init__(self, horizon):
        self.horizon, self.env = horizon, KitchenPoseEnv(max_steps=horizon)

    def reset(self, seed):
        self.steps = 0
        return self.env.reset(seed=seed)[0]

    def advance(self, actions):
        records = []
        for action in actions:
            records.append(self.env.step(action)[0])
            self.steps += 1
            if self.steps >= self.horizon:
                return records, True
        return records, False

    def result(self):
        return {"completed": list(self.env.completed)}

    def close(self):
        self.env.env.close()


def _stack(histories):
    """The live episodes' last To observations (B, To, 30), as the policy takes them."""
    return np.stack([np.stack(history) for history in histories])


def evaluate(policy, options, workers=None):
    """Roll the policy out on options.episodes (default 50) episodes from seeds 100000 + i, all in lock step, 280
    steps each: observe, ask for a chunk of Tp poses, execute its first Ta through the controller.
    Returns the success rate (%, >= 4 subtasks: p4), the mean number of subtasks (7 x Diffusion Policy's
    mean_score), p1..p7 (subtask_shares), the per-episode counts and the subtasks each completed.
    The simulators run in `workers` processes (None: the environment variable RMFP_EVAL_WORKERS, default 0: in
    this process; envs/workers.py), the policy in this one, its calls the same whatever the number: a seeded
    policy gives the same per-episode results."""
    n = EVAL_EPISODES if options.episodes is None else options.episodes
    steps = EVAL_STEPS if options.horizon is None else options.horizon
    results = rollouts(functools.partial(Episode, steps), [EVAL_SEED + i for i in range(n)], policy, _stack,
                       action_horizon=Ta, horizon=steps, keep=To, batch=n, workers=workers, desc="kitchen rollouts")
    completed = [r["completed"] for r in results]
    counts = np.array([len(c) for c in completed])
    return {"success": float(100 * np.mean(counts >= SUCCESS_SUBTASKS)), "subtasks": float(counts.mean()),
            **subtask_shares(counts), "per_episode": counts.tolist(), "completed": completed}


def table(name, results):
    """One row in the layout of Table III per NFE: the success rate (%, which is p4), p1..p3 (%) and the mean
    number of subtasks (p_k from the per-episode counts where an older result lacks them)."""
    rows = [{**subtask_shares(r["per_episode"]), **r} for r in results]
    columns = (("succ%", "success", 5, ".1f"), *((f"p{k}", f"p{k}", 3, ".0f") for k in (1, 2, 3)),
               ("tasks", "subtasks", 6, ".2f"))
    return envs.nfe_table(name, rows, columns, name_width=13)


TASKS = {"kitchen": envs.Task(
    "kitchen", ACTION_MANIFOLD, To, Tp, Ta, EPOCHS, data=DEFAULT_DATA, obs_kinds=("state",), windows=training_data,
    evaluate=evaluate, table=table, prior="hemi", expert="envs.experts.kitchen")}  # Table III's -uni and -hemi rows
