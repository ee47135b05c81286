"""Benchmarks, one small file each, behind one interface: a `Task` (what train.py and eval.py call) and the
`Options` a user gives it (--data, --obs, --holdout; --episodes and --horizon at evaluation).

    task = envs.load("pusht")
    options = task.options(data=None, obs="image")        # None: the task's default
    obs, chunks = task.training_data(options)             # (N, To, o) or {"state": ..., camera: ...}, (N, Tp, D)
    scores = task.evaluate(policy, options)               # policy(obs (B, To, o)) -> (B, Tp, D) on A^Tp
    print(task.table("RMF-x1", [{"nfe": 1, **scores}]))

Every env module defines TASKS, a {name: Task} dict; `load(name)` imports only the module of that task, so
that one benchmark's simulator is not needed by another. A task's default demonstrations, when missing,
are recorded on first use by its scripted expert (`task.expert`, a module of envs/experts/, run as python -m envs.experts.X).
The shared pieces of the env modules live here too: `windows` (the training windows of episodes) and
`nfe_table` (the layout of the paper's tables, one column group per NFE).
"""
import dataclasses
import importlib
import pathlib
from typing import Callable

import numpy as np

MODULES = {"lasa": "lasa", "pusht": "pusht", "kitchen": "kitchen", "yam": "yam", "lift": "robomimic",
           "can": "robomimic", "toolhang": "robomimic", "transport": "robomimic", "lerobot": "lerobot"}  # task name -> module of envs/
TASK_NAMES = tuple(MODULES)
EXTRAS = {"pusht": "pusht", "kitchen": "kitchen", "lift": "robomimic", "can": "robomimic", "toolhang": "robomimic",
          "transport": "robomimic", "lerobot": "lerobot"}  # pip extras


@dataclasses.dataclass(frozen=True)
class Options:
    """A task's options, resolved: what its training_data and evaluate read."""
    data: str
    """the demonstrations: a file or folder (LASA: the shape's name)"""
    obs: str
    """the observation kind, one of the task's obs_kinds"""
    holdout: int = 0
    """episodes (the last recorded) left out of training, for an open-loop score (tasks with holdout only)"""
    episodes: int | None = None
    """evaluation episodes (None: the protocol's)"""
    horizon: int | None = None
    """steps per evaluation episode (None: the protocol's); shorter for quick looks only"""


@dataclasses.dataclass(frozen=True)
class Task:
    """One benchmark as train.py and eval.py see it."""
    name: str
    action_manifold: object
    """the action manifold A (manifolds.py); a chunk lives on A^Tp"""
    To: int
    """observation horizon: observations stacked per policy call"""
    Tp: int
    """prediction horizon: actions per chunk"""
    Ta: int
    """action horizon: actions of a chunk executed before the next call"""
    epochs: int
    """train.py's default number of passes over the training windows"""
    data: str
    """the default --data"""
    obs_kinds: tuple[str, ...]
    """the observation kinds --obs accepts; the first is the default"""
    windows: Callable
    """options -> (obs, chunks): every training window of the demonstrations"""
    evaluate: Callable
    """(policy, options) -> scores: closed-loop (or, for the arm, open-loop) scores of a policy"""
    table: Callable
    """(method name, [{"nfe": n, **scores}, ...]) -> the paper's table rows as text"""
    data_choices: tuple[str, ...] | None = None
    """the names --data accepts where it names a data set (LASA's shapes); None where it is a file or folder"""
    lambda_semi: float = 1.0
    """the weight of L_semi in Eq. (12) (Sec. III-C: 5 on spherical LASA, 1 elsewhere)"""
    prior: str = "wrapped"
    """the prior on spherical factors: wrapped, hemi or uni (priors.make_prior); the paper's default (Sec.
    III-C) is the wrapped Gaussian at the Frechet mean of the demonstrated actions"""
    weight_velocity: bool = False
    """rmfp-v: the pole weight w on the velocity head's losses too. The paper's Sec. III-B-2 weights the endpoint
    head only, which we follow but on Push-T, where the weight measured better at every NFE (`git show ae17340:RESULTS.md`)"""
    expert: str = ""
    """the module that records the default demonstrations when they are missing ('' for none)"""
    holdout: bool = False
    """whether --holdout applies (the arm's recordings)"""
    data_in_run_name: bool = False
    """whether the run folder's name carries --data (LASA's shape)"""
    save_figure: Callable | None = None
    """(results, path, title) -> None: eval.py's picture, or None for a task without one"""
    manifold_of: Callable | None = None
    """options -> the action manifold, for a task whose --data names it (LeRobot); None: action_manifold"""

    def options(self, data=None, obs=None, holdout=0, episodes=None, horizon=None):
        """Options with each None replaced by the task's default, checked against what the task accepts."""
        obs, data = self.obs_kinds[0] if obs is None else obs, self.data if data is None else data
        if self.data_choices is not None and data not in self.data_choices:
            raise ValueError(f"--data must be one of {', '.join(self.data_choices)} on {self.name}, got {data!r}")
        if obs not in self.obs_kinds:
            raise ValueError(f"--obs must be one of {', '.join(self.obs_kinds)} on {self.name}, got {obs!r}")
        if holdout and not self.holdout:
            raise ValueError(f"--holdout applies to recorded arm episodes (yam), not to {self.name}")
        if holdout < 0 or (episodes is not None and episodes < 1) or (horizon is not None and horizon < 1):
            raise ValueError(f"--holdout must be >= 0, --episodes and --horizon >= 1; got {holdout}, {episodes}, "
                             f"{horizon}")
        return Options(data, obs, holdout, episodes, horizon)

    def check_data(self, options):
        """A clear error, before any work, for demonstrations that are not there (and will not be recorded)."""
        recorded = self.expert and options.data == self.data
        if self.data_choices is None and not recorded and not pathlib.Path(options.data).exists():
            raise FileNotFoundError(f"--data {options.data}: no such file or folder")

    def training_data(self, options):
        """Every training window, (obs, chunks); the default demonstrations are recorded first if missing."""
        if self.expert and options.data == self.data and not pathlib.Path(options.data).exists():
            importlib.import_module(self.expert).record_default(self.name, options)
        return self.windows(options)

    def manifold(self, options):
        """The action manifold A of the task with these options."""
        return self.action_manifold if self.manifold_of is None else self.manifold_of(options)

    def run_name(self, options):
        return f"{self.name}-{options.data}" if self.data_in_run_name else self.name


def load(name):
    """The Task of a --task name."""
    if name not in MODULES:
        raise ValueError(f"unknown task {name!r}; choose one of {', '.join(TASK_NAMES)}")
    try:
        module = importlib.import_module(f"envs.{MODULES[name]}")
    except ModuleNotFoundError as missing:
        if name not in EXTRAS or (missing.name or "").split(".")[0] in ("envs", "manifolds"):
            raise
        raise ModuleNotFoundError(f"--task {name} needs its extra: pip install -e \".[{EXTRAS[name]}]\" "
                                  f"({missing})", name=missing.name) from missing
    return module.TASKS[name]


def windows(obs, actions, episode_ends, obs_horizon, horizon):
    """Every (observation stack, action chunk) of consecutive episodes: at step k the observations k-To+1..k and
    the actions k..k+Tp-1 (the action at k is the one commanded after observing k), indices clamped to the
    episode (its first or last step repeated). obs (N, ...) or a dict of them, actions (N, D), episode_ends (E,)
    rising to N -> (N, To, ...) (or the dict of them), (N, Tp, D)."""
    starts = np.concatenate([[0], episode_ends[:-1]])
    obs_index, act_index = [], []
    for start, end in zip(starts, episode_ends):
        k = np.arange(start, end)[:, None]
        obs_index.append(np.clip(k + np.arange(1 - obs_horizon, 1), start, end - 1))
        act_index.append(np.clip(k + np.arange(horizon), start, end - 1))
    obs_index, act_index = np.concatenate(obs_index), np.concatenate(act_index)
    if isinstance(obs, dict):
        return {k: v[obs_index] for k, v in obs.items()}, actions[act_index]
    return obs[obs_index], actions[act_index]


def nfe_table(name, results, columns, name_width=10):
    """The paper's table layout: a column group per NFE. columns: ((label, key, width, format), ...) of one
    group; a second header row names the columns when a group has several."""
    group = sum(width for _, _, width, _ in columns) + len(columns) - 1
    head = " " * name_width + "".join(f"| NFE {r['nfe']:<{group - 4}}" for r in results)
    rows = [("Method" + head[6:])]
    if len(columns) > 1:
        rows.append(" " * name_width + "".join("| " + " ".join(f"{label:<{w}}" for label, _, w, _ in columns)
                                                for _ in results))
    rows.append(f"{name:<{name_width}}" + "".join(
        "| " + " ".join(f"{format(r[key], fmt):<{w}}" for _, key, w, fmt in columns) for r in results))
    return "\n".join(rows)
