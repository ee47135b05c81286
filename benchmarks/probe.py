"""Behaviour probes: what a result file's numbers depend on, measured, so that a table is stale when the behaviour
it was measured on moves, not when a file is touched.

A configuration is what a table trained and scored: a task, a method and the train.py options it was given (the
seed, the run folder and the thread count left out), and the NFEs it was scored at. Its probe is a short run on
one thread from seed 0 through the same code that a table's run goes through, kept as numbers (never hashes),
stage by stage (the options themselves are not kept: a new option that leaves the default as it was changes no
number, and a changed default changes the stages it acts on):

    windows    the task's horizons, the number of training windows and a fixed slice of them
    schedule   the learning-rate factor at the start, the middle and the end of the schedule
    init       the network's weights at initialisation
    draws      the times (and loss weights) the method draws for a batch, and a_0 from the prior
    train      train.py for 3 steps on the task's training windows: the losses on a fixed batch after them, the
               weights and their EMA, the learning rate reached
    sample     a chunk sampled from a fixed observation at each NFE of the configuration
    env        the observations of a short scored episode (the task's evaluate, 1 episode of a few chunks, from
               the trained policy at NFE 1) and the task's scores of it

A configuration without a method probes the task alone (its windows and env stages, the env
stepped by the demonstrated chunks). The training windows are the configuration's --data when it names a data set
or a file outside data/ (Push-T's human demonstrations); a file of data/, which the task's scripted expert
records on first use and which another machine may lack, is replaced by one episode of that expert from seed 0.
A file that is absent leaves its stages out, said so in the probe ("absent"), and those stages are then not
compared.

    probe(configuration) -> {stage: {name: [numbers] | str}}
    compare(recorded, now) -> [the names "stage/name" that moved]

Exports: Configuration, configuration_of, configuration_of_run, probe, compare, TOLERANCE, TRAINED.
"""
import contextlib
import dataclasses
import importlib
import inspect
import io
import os
import pathlib
import shlex
import tempfile

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
TOLERANCE = 1e-5
"""relative tolerance of a probe's numbers (and 1e-7 of the largest magnitude in the same list, absolute)"""
PROBE_STEPS = 3
"""optimiser steps of the probe's training"""
TRAINED = []
"""the Configurations that benchmarks.runs.train_and_eval trained or kept in this process, in order: what record()
probes by default"""
DROPPED = {"--seed": 1, "--out": 1, "--threads": 1, "--resume": 0, "--checkpoint-every": 1, "--max-steps": 1,
           "--log-every": 1}
"""train.py options that do not change what a run computes per step (the flag, then how many values follow)"""


@dataclasses.dataclass(frozen=True)
class Configuration:
    task: str
    """a task of envs.TASK_NAMES"""
    method: str | None = None
    """a method of policy.METHODS, or None for the task alone"""
    options: tuple[str, ...] = ()
    """train.py's options beyond --task and --method, as typed"""
    nfe: tuple[int, ...] = (1,)
    """the NFEs it was scored at"""

    def key(self):
        return " ".join([self.task, self.method or "(task)", *self.options, "| nfe", *map(str, self.nfe)])

    @classmethod
    def from_key(cls, key):
        words, nfe = key.split(" | nfe ")
        task, method, *options = shlex.split(words)
        return cls(task, None if method == "(task)" else method, tuple(options), tuple(int(n) for n in nfe.split()))


TASK_DEFAULTS = {"--epochs": lambda task: task.epochs, "--prior": lambda task: task.prior,
                 "--lambda-semi": lambda task: task.lambda_semi, "--data": lambda task: task.data,
                 "--obs": lambda task: task.obs_kinds[0]}
"""train.py's options whose default is the task's (envs.Task's fields)"""


def configuration_of(train_options, nfe=(1,)):
    """The Configuration of a train.py command line's options (a list of strings). An option given at its task's
    default is left out, as if the run had taken the default: a table script passes the task's epochs, and a
    changed default of its task is a change of what the table's command trains."""
    import envs
    options, task, method, words = [], "lasa", "rmfp-x1", list(map(str, train_options))
    while words:
        word = words.pop(0)
        if word in ("--task", "--method"):
            value = words.pop(0)
            task, method = (value, method) if word == "--task" else (task, value)
        elif word in DROPPED:
            del words[:DROPPED[word]]
        else:
            options.append(word)
    defaults, kept = envs.load(task), []
    while options:
        word = options.pop(0)
        if word in TASK_DEFAULTS and options and _same(options[0], TASK_DEFAULTS[word](defaults)):
            options.pop(0)
        else:
            kept.append(word)
    return Configuration(task, method, tuple(kept), tuple(sorted(set(int(n) for n in nfe))))


def configuration_of_run(config, nfe=(1,)):
    """The Configuration of a trained run from its checkpoint's config (train.py's Args as a dict): every option
    that differs from train.py's default, as a command line would give it."""
    import train

    flat = lambda d: {**{k: v for k, v in d.items() if k != "net"}, **d.get("net", {})}  # noqa: E731
    resolved = train.resolve(train.Args(task=config["task"], method=config["method"]))[0]
    defaults, options = flat(dataclasses.asdict(resolved)), []
    for name, value in flat(config).items():
        same = name in defaults and (list(value) == list(defaults[name]) if isinstance(value, (list, tuple))
                                     else value == defaults[name])
        if name in ("task", "method") or name not in defaults or same or value is None:
            continue
        flag = "--" + name.replace("_", "-")
        if isinstance(value, bool):
            options.append(flag if value else "--no-" + name.replace("_", "-"))
        elif isinstance(value, (list, tuple)):
            options += [flag, *map(str, value)]
        else:
            options += [flag, str(value)]
    return configuration_of(["--task", config["task"], "--method", config["method"], *options], nfe)


def _same(given, default):
    try:
        return float(given) == float(default)
    except (TypeError, ValueError):
        return given == str(default)


def numbers(x, head=4):
    """A tensor or array kept as [sum, sum of |x|, sum of x^2, its first `head` values], 9 significant digits."""
    x = np.asarray(x.detach().double().cpu() if hasattr(x, "detach") else x, dtype=np.float64).ravel()
    values = [x.sum(), np.abs(x).sum(), (x * x).sum(), *x[:head]]
    return [float(f"{v:.9g}") for v in values]


def _weights(module):
    import torch
    return numbers(torch.cat([p.detach().flatten() for p in module.parameters()]))


_RECORDINGS = {}
"""task name -> the folder of its expert's probe recording, made once per process"""


def _expert_recording(task):
    """One episode of the task's scripted expert from seed 0, written once per process to a temporary folder (in
    the format of the task's default)."""
    if task.name not in _RECORDINGS:
        _RECORDINGS[task.name] = tempfile.TemporaryDirectory()
    path = pathlib.Path(_RECORDINGS[task.name].name) / f"{task.name}-probe{pathlib.Path(task.data).suffix}"
    if not path.exists():
        generate = importlib.import_module(task.expert).generate
        first = next(iter(inspect.signature(generate).parameters))
        with contextlib.redirect_stderr(io.StringIO()):
            generate(*([task.name] if first == "task" else []), path, episodes=1, seed=0, progress=False)
    return path


def _probe_data(task, options):
    """The --data the probe trains on (see the module's docstring), or None where it is absent."""
    if task.data_choices is not None:
        return options.data
    path = pathlib.Path(options.data)
    if task.expert and (path.parts[:1] == ("data",) or options.data == task.data):
        return str(_expert_recording(task))
    return options.data if path.exists() else None


class _Observed:
    """A policy that remembers the observations it is asked about."""

    def __init__(self, policy):
        self.policy, self.seen = policy, []

    def __call__(self, obs):
        self.seen.append(obs["state"] if isinstance(obs, dict) else obs)
        return self.policy(obs)


def _env_stage(task, options, policy):
    horizon = 3 * task.Ta
    observed = _Observed(policy)
    with contextlib.redirect_stderr(io.StringIO()):
        scores = task.evaluate(observed, dataclasses.replace(options, episodes=1, horizon=horizon))
    stage = {"observations": numbers(np.concatenate([np.asarray(o, np.float64).ravel() for o in observed.seen]))}
    for name, value in sorted(scores.items()):
        if isinstance(value, (bool, int, float)) and not isinstance(value, bool):
            stage[f"score {name}"] = [float(f"{value:.9g}")]
        elif isinstance(value, np.ndarray) and value.dtype.kind in "fiu":
            stage[f"score {name}"] = numbers(value)
    return stage


def probe(configuration):
    """The probe of a Configuration: {stage: {name: [numbers] or text}} (the module's docstring)."""
    import torch

    import cli
    import presets
    import train
    from checkpoint import load_checkpoint
    from policy import as_observation, build_net, policy_from_checkpoint, select

    threads, state, cwd = torch.get_num_threads(), torch.get_rng_state(), os.getcwd()
    torch.set_num_threads(1)
    os.chdir(ROOT)  # the options' paths are the repository's, as a table's commands run them
    try:
        c = configuration
        argv = ["--task", c.task, "--method", c.method or "rfmp", *c.options]
        args, task, options = train.resolve(presets.apply(cli.parse(train.Args, argv), cli.given(train.Args, argv)))
        stages = {}
        with tempfile.TemporaryDirectory() as folder:
            data = _probe_data(task, options)
            if data is None:
                stages["absent"] = {"data": options.data}
                return stages
            options = dataclasses.replace(options, data=data)
            obs, chunks = task.training_data(options)
            obs, chunks = as_observation(obs), torch.as_tensor(chunks, dtype=torch.float32)
            fixed = torch.linspace(0, chunks.shape[0] - 1, 16).long()  # a fixed slice of the training windows
            stages["windows"] = {"horizons": [float(task.To), float(task.Tp), float(task.Ta)],
                                 "count": [float(chunks.shape[0])], "chunks": numbers(chunks[fixed]),
                                 "observations": numbers(select(obs, fixed)["state"] if isinstance(obs, dict)
                                                         else obs[fixed])}
            if c.method is None:
                replay = iter(chunks[fixed].double().numpy())
                stages["env"] = _env_stage(task, options, lambda o: np.stack([next(replay)] * len(o)))
                return stages
            total = args.epochs * 100
            factor = train.warmup_cosine(args.warmup_steps, total)
            stages["schedule"] = {"lr": [float(f"{args.lr * factor(k):.9g}") for k in (0, total // 2, total - 1)]}

            run = pathlib.Path(folder) / "run"
            with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
                train.main([*argv, "--data", data, "--seed", "0", "--threads", "1", "--out", str(run),
                            "--max-steps", str(PROBE_STEPS), "--checkpoint-every", str(PROBE_STEPS)])
            checkpoint = load_checkpoint(run, training=True)
            policy = policy_from_checkpoint(checkpoint, ema=False)
            torch.manual_seed(0)
            stages["init"] = {"weights": _weights(build_net(checkpoint["net"]))}

            method, prior, horizon = policy.method, policy.prior, checkpoint["horizons"]["prediction"]
            shape = (16, horizon, chunks.shape[-1])
            torch.manual_seed(0)
            draws = method.draw(shape)
            stages["draws"] = {name: numbers(value) for name, value in sorted(draws.items())}
            weight = getattr(method, "weight", None)
            for name in ("s_anchor", "r"):
                if weight is not None and name in draws and weight(draws[name]) is not None:
                    stages["draws"][f"weight({name})"] = numbers(weight(draws[name]))
            a0 = method.initial_point(prior, shape[:2], torch.Generator().manual_seed(0))
            stages["draws"]["a0"] = numbers(a0)

            with torch.no_grad():
                batch_obs = policy.normalizer(select(obs, fixed))
                loss, parts = method.loss(policy.net, a0, chunks[fixed], policy.net.encode(batch_obs), draws)
            stages["train"] = {"loss": numbers(loss), **{name: numbers(v) for name, v in sorted(parts.items())},
                               "weights": _weights(policy.net),
                               "ema": _weights(policy_from_checkpoint(checkpoint, ema=True).net),
                               "lr": [float(f"{v:.9g}") for v in checkpoint["scheduler"]["_last_lr"]]}

            ema_policy = policy_from_checkpoint(checkpoint, ema=True)
            one = select(obs, fixed[:4])
            stages["sample"] = {f"nfe {n}": numbers(ema_policy(one, n, torch.Generator().manual_seed(0)))
                                for n in c.nfe}
            generator = torch.Generator().manual_seed(0)
            stages["env"] = _env_stage(task, options, lambda o: ema_policy(o, 1, generator))
        return stages
    finally:
        os.chdir(cwd)
        torch.set_num_threads(threads)
        torch.set_rng_state(state)


def _close(a, b):
    if isinstance(a, str) or isinstance(b, str):
        return a == b
    if len(a) != len(b):
        return False
    scale = max([abs(v) for v in a + b] + [0.0])
    return all(abs(x - y) <= TOLERANCE * max(abs(x), abs(y)) + 1e-7 * scale for x, y in zip(a, b))


def compare(recorded, now):
    """The "stage/name" entries of a recorded probe that moved in `now` (or are gone, or new). The stages of data
    that is absent on either side are not compared."""
    if "absent" in recorded or "absent" in now:
        return []
    moved = []
    for stage in dict.fromkeys([*recorded, *now]):  # in the order of a run
        mine, theirs = recorded.get(stage, {}), now.get(stage, {})
        for name in dict.fromkeys([*mine, *theirs]):
            if name not in mine or name not in theirs or not _close(mine[name], theirs[name]):
                moved.append(f"{stage}/{name}")
    return moved
