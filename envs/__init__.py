"""Benchmarks, one small file each. A task module offers:

    ACTION_MANIFOLD, To, Tp, Ta       the action manifold A and the observation/prediction/action horizons
    EPOCHS                            train.py's default number of epochs on the task
    training_data(args) -> (obs (N, To, obs_dim), chunks (N, Tp, D))   every training window, numpy
    evaluate(policy, args) -> dict    closed-loop scores of policy(obs (B, To, obs_dim)) -> (B, Tp, D)
    table(name, results), save_figure(results, path, title)   optional: eval.py's printout and picture

With cameras, obs is a dict {"state": (N, To, obs_dim), camera: (N, To, H, W, 3) uint8, ...} in both places
(policy.py and nets.VisionEncoder read it).

`load(task)` imports the module of a --task name, so that one benchmark's simulator is not needed by another;
a module that serves several tasks (robomimic.py: toolhang, transport) gives each its interface by for_task(task).
"""
import importlib

TASKS = ("lasa", "pusht", "kitchen", "yam", "toolhang", "transport")
MODULES = {"toolhang": "robomimic", "transport": "robomimic"}  # tasks that share a module


def load(task):
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; choose one of {', '.join(TASKS)}")
    module = importlib.import_module(f"envs.{MODULES.get(task, task)}")
    return module.for_task(task) if hasattr(module, "for_task") else module
