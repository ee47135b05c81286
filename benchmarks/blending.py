"""Chunks executed as they come, blended on M, or chosen among K prior draws: LASA (DTW, Jerk) and Push-T (coverage).

    python -m benchmarks.blending --lasa runs/deploy-lasa-WShape-rmfp-x1 --pusht runs/pusht_budget/rmfp-v-e30-seed0

Each policy runs at NFE 1 through blending.ChunkExecutor in four ways: plain (each chunk's first Ta actions,
the protocol of the tables), blend (the overlap with the previous chunk's continuation blended on the
geodesics of M), nearest of K (K prior samples a_0 per call, the candidate nearest the previous continuation
in geodesic distance) and both. LASA is rolled out by its task's evaluate (seven starts; median DTW and Jerk,
Jerk normalised by the demonstration's). Push-T is rolled out as envs/pusht.evaluate does (episodes from seeds
100000 + i, at most 300 steps, the best coverage), except that finished episodes stay in the batch, their
chunks unused, so that the executor's rows remain the same episodes. Every figure is the mean over --seeds of
the prior draws; --out writes them as JSON.
"""
import dataclasses
import json
import time

import numpy as np
import torch
from tqdm import tqdm

import cli
import envs
from deploy.blending import ChunkExecutor
from checkpoint import load_checkpoint
from manifolds import manifold_from_repr
from policy import PAPER_NAMES, policy_from_checkpoint


@dataclasses.dataclass
class Args:
    lasa: str = ""
    """a LASA checkpoint or run folder ('' to skip LASA)"""
    pusht: str = ""
    """a Push-T checkpoint or run folder ('' to skip Push-T)"""
    candidates: int = 4
    """K, the prior draws per call of the nearest-candidate rows"""
    seeds: tuple[int, ...] = (0, 1, 2)
    """seeds of the prior draws; each figure is their mean"""
    episodes: int = 50
    """Push-T episodes"""
    out: str = ""
    """write the table as JSON here ('' for none)"""


def modes(k):
    """(label, blend, candidates) of the four ways of executing chunks."""
    return [("plain", False, 1), ("blend on M", True, 1), (f"nearest of {k}", False, k),
            (f"nearest of {k} + blend", True, k)]


def pusht_coverage(policy, episodes):
    """envs/pusht.evaluate's score with a fixed batch: the mean best coverage (%) of `episodes` episodes."""
    from envs import pusht

    sims = [pusht.PushTEnv("state", max_steps=pusht.EVAL_STEPS) for _ in range(episodes)]
    history = [[e.reset(seed=pusht.EVAL_SEED + i)[0]] * pusht.To for i, e in enumerate(sims)]
    best, done = np.zeros(episodes), np.zeros(episodes, bool)
    for _ in range(0, pusht.EVAL_STEPS, pusht.Ta):
        chunk = policy(pusht.batch([pusht.stack(h[-pusht.To:]) for h in history]))  # (episodes, Tp, 3)
        for i in np.flatnonzero(~done):
            for target in chunk[i, :pusht.Ta]:
                obs, reward, terminated, truncated, _ = sims[i].step(target)
                history[i].append(obs)
                best[i] = max(best[i], reward)
                if terminated or truncated:
                    done[i] = True
                    break
        if done.all():
            break
    return {"coverage": float(100 * best.mean())}


def measure(path, task_name, args):
    checkpoint = load_checkpoint(path)
    config = checkpoint["config"]
    if config["task"] != task_name:
        raise ValueError(f"--{task_name} {path} is a {config['task']} checkpoint")
    if config["obs"] != "state":
        raise ValueError(f"{path} sees {config['obs']}; this benchmark runs state policies")
    task = envs.load(task_name)
    options = task.options(config["data"], config["obs"], config["holdout"], args.episodes if task_name == "pusht" else None)
    policy = policy_from_checkpoint(checkpoint)
    action = manifold_from_repr(checkpoint["manifold"])
    rows = []
    for label, blend, k in tqdm(modes(args.candidates), desc=f"{task_name} executions", leave=False):
        scores, start = [], time.time()
        for seed in args.seeds:
            executor = ChunkExecutor(policy, action, checkpoint["horizons"]["action"], blend, k, nfe=1,
                                     generator=torch.Generator().manual_seed(seed))
            if task_name == "lasa":
                scores.append({key: value for key, value in task.evaluate(executor, options).items()
                               if key in ("dtw", "jerk")})
            else:
                scores.append(pusht_coverage(executor, args.episodes))
        mean = {key: float(np.mean([s[key] for s in scores])) for key in scores[0]}
        rows.append({"execution": label, **mean, "per_seed": scores, "seconds": time.time() - start})
    name = f"{PAPER_NAMES.get(config['method'], config['method'])}, NFE 1, step {checkpoint['step']}"
    return {"task": task_name, "checkpoint": str(path), "policy": name, "rows": rows}


def print_table(result):
    keys = [k for k in ("dtw", "jerk", "coverage") if k in result["rows"][0]]
    print(f"\n{result['task']} ({result['policy']}; mean over seeds {result['seeds']})")
    print(f"{'execution':<22}| " + " | ".join(f"{k:>8}" for k in keys) + " | seconds")
    for row in result["rows"]:
        print(f"{row['execution']:<22}| " + " | ".join(f"{row[k]:8.4g}" for k in keys) + f" | {row['seconds']:.0f}")


def main(argv=None):
    args = cli.parse(Args, argv, description=__doc__)
    if not (args.lasa or args.pusht):
        raise ValueError("give --lasa and/or --pusht: the checkpoints to measure")
    if args.candidates < 2:
        raise ValueError(f"--candidates must be at least 2 (1 is plain execution), got {args.candidates}")
    torch.set_num_threads(1)
    results = []
    for task_name, path in (("lasa", args.lasa), ("pusht", args.pusht)):
        if path:
            result = {**measure(path, task_name, args), "seeds": list(args.seeds)}
            print_table(result)
            results.append(result)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=1)
    return results


if __name__ == "__main__":
    cli.run(main)
