"""Wall time of one evaluation with its simulators in this process and in worker processes, side by side.

    python -m benchmarks.eval_workers [--task toolhang] [--episodes 4] [--workers 2] [--horizon H] [--repeats 2]
                                      [--results results]
    python -m benchmarks.eval_workers --task kitchen --episodes 50

The same evaluation (the task's evaluate: --episodes episodes from the evaluation's seeds; envs/robomimic.py's in
one batch of lock-step episodes when they fit in EVAL_BATCH, envs/kitchen.py's all in one) runs serially (workers=0, what RMFP_EVAL_WORKERS=0 gives) and
with --workers processes (envs/workers.py), the two alternating --repeats times, so that drift of the machine hits
both alike; the medians and their ratio, the speed-up, are printed. Every run must give the same per-episode
results (successes, steps, stages), or the script fails. The policy is the real Policy class at train.py's
default network on the task's state observation, RMF-x1 at NFE 1 with random weights (seed 0) and its prior drawn
from a generator seeded afresh for each run: its chunks fail the task, so each episode runs the whole horizon
(--horizon, default the task's: 700 steps on Tool Hang, 280 on Kitchen), the costly case of an evaluation; on
Kitchen its prior is uniform on S^3 (-uni: it needs no demonstrations). A worker's start (a fresh interpreter's
imports) counts in its run's time, as it does in eval.py's. Writes eval_workers.json (Tool Hang) or
eval_workers_<task>.json to --results (benchmarks/results.py).
"""
import dataclasses
import statistics
import sys
import time

import torch
from tqdm import tqdm

import cli
import envs
from benchmarks import results, runs as run_files
from envs import kitchen, robomimic
from manifolds import Power
from policy import Normalizer, Policy, build_net, make_method
from priors import make_prior
from train import NetArgs


@dataclasses.dataclass
class Args:
    task: str = "toolhang"
    """the task: lift, can, toolhang, transport (robomimic) or kitchen"""
    episodes: int = 4
    """evaluation episodes per run"""
    workers: int = 2
    """worker processes of the parallel runs"""
    horizon: int | None = None
    """steps per episode (default: the task's protocol horizon)"""
    repeats: int = 2
    """timed runs of each kind, alternating"""
    threads: int = 1
    """torch threads of this process, where the policy runs (eval.py's default while other work keeps the cores
    busy)"""
    results: str = run_files.DEFAULT_RESULTS
    """folder of the result file eval_workers.json (benchmarks/results.py)"""


def module_of(task):
    """The env module whose evaluate runs the task."""
    return kitchen if task == "kitchen" else robomimic


def random_policy(task):
    """RMF-x1 with random weights (seed 0) on the task's state observation, train.py's default network."""
    if task == "kitchen":
        obs_dim = len(kitchen.STATE)
    else:
        episode = robomimic.Episode(task, False, 1)
        obs_dim = episode.reset(robomimic.EVAL_SEED)["state"].shape[0]
        episode.close()
    module, action = module_of(task), envs.load(task).action_manifold
    method = make_method("rmfp-x1", Power(action, module.Tp), 1.0, 1.0, [])
    spec = {"action_dim": action.ambient_dim, "obs_dim": obs_dim, "obs_horizon": module.To,
            "n_times": method.n_times, **dataclasses.asdict(NetArgs())}
    torch.manual_seed(0)
    return Policy(build_net(spec), method, make_prior(action, sphere="uni", means=[]),
                  Normalizer(torch.zeros(obs_dim), torch.ones(obs_dim)), module.Tp)


def timed_evaluation(task, policy, options, workers):
    """(seconds, scores) of one evaluation, the prior's generator seeded afresh."""
    generator = torch.Generator().manual_seed(0)
    start = time.perf_counter()

    def chunks(obs):
        return policy(obs, 1, generator)
    if task == "kitchen":
        scores = kitchen.evaluate(chunks, options, workers=workers)
    else:
        scores = robomimic.evaluate(task, chunks, options, workers=workers)
    return time.perf_counter() - start, scores


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    args = cli.parse(Args, argv, description=__doc__)
    if args.task not in (*robomimic.ROBOSUITE, "kitchen"):
        raise ValueError(f"--task must be one of {', '.join(robomimic.ROBOSUITE)} or kitchen, got {args.task!r}")
    if args.workers < 2 or args.repeats < 1:
        raise ValueError(f"--workers must be at least 2 and --repeats at least 1, got {args.workers}, {args.repeats}")
    torch.set_num_threads(args.threads)
    options = envs.load(args.task).options(episodes=args.episodes, horizon=args.horizon)
    horizon = options.horizon or (kitchen.EVAL_STEPS if args.task == "kitchen"
                                  else robomimic.ROBOSUITE[args.task]["horizon"])
    kinds = {"serial": 0, f"{args.workers} workers": args.workers}
    with results.LoadSampler() as load:
        policy = random_policy(args.task)
        seconds, scores = {kind: [] for kind in kinds}, {}
        for _ in tqdm(range(args.repeats), desc="serial and parallel runs", leave=False):
            for kind, workers in kinds.items():
                elapsed, scores[kind] = timed_evaluation(args.task, policy, options, workers)
                seconds[kind].append(elapsed)
                if scores[kind] != scores["serial"]:
                    raise AssertionError(f"{kind} gave other per-episode results than the serial loop:\n"
                                         f"{scores[kind]}\n{scores['serial']}")
    median = {kind: statistics.median(t) for kind, t in seconds.items()}
    speedup = median["serial"] / median[f"{args.workers} workers"]
    print(f"{args.task}, {args.episodes} episodes of {horizon} steps; median of {args.repeats} runs, s")
    for kind in kinds:
        print(f"{kind:<10}| {median[kind]:7.1f} | " + " ".join(f"{t:.1f}" for t in seconds[kind]))
    print(f"speed-up: {speedup:.2f}x, the per-episode results equal")
    rows = [{"method": kind, "nfe": None, "seconds": median[kind], "seconds_runs": seconds[kind],
             "speedup": median["serial"] / median[kind]} for kind in kinds]
    budget = (f"{args.task}, {args.episodes} episodes of {horizon} steps in one evaluation, RMF-x1 at NFE 1 with "
              f"random weights (seed 0) on {args.threads} torch thread(s); median of {args.repeats} runs each, "
              "alternating")
    notes = [("{workers} worker processes ran the evaluation {speedup:.2f} times as fast as the serial loop, with "
              "the same per-episode results.")]
    name = "eval_workers" if args.task == "toolhang" else f"eval_workers_{args.task}"
    path = results.record(
        name, rows=rows, metrics=[results.Metric("seconds", "seconds", ".1f"),
                                            results.Metric("speedup", "speed-up", ".2f")],
        commands=[run_files.command_line("eval_workers", argv)], seeds=[0], budget=budget,
        code=["envs/workers.py", f"envs/{'kitchen' if args.task == 'kitchen' else 'robomimic'}.py", "benchmarks/eval_workers.py"],
        episodes=args.episodes,
        timing=load.summary(), notes=notes, results=run_files.results_folder(args.results),
        extra={"task": args.task, "workers": args.workers, "horizon": horizon, "speedup": speedup,
               "scores": scores["serial"]})
    print(f"written: {path}")


if __name__ == "__main__":
    cli.run(main)
