"""Evaluate a trained policy: python eval.py [--ckpt PATH | --task TASK] --nfe 1 [2 5 10] [--json PATH] [--figure PATH].

Rebuilds the policy from the checkpoint alone (the newest runs/*/ckpt.pt by default), rolls it out on
its task (envs/) with each NFE budget and the task options it was trained with, prints the scores in the
layout of the paper's table for the task, writes them as JSON and saves the task's picture of the rollouts,
where it has one (for LASA the paper's Fig. 1; for Push-T frames of the first episode at each NFE, and a
GIF of it at the last NFE beside the picture).
"""
import dataclasses
import json
import pathlib
import time

import numpy as np
import torch
from tqdm import tqdm

import cli
import envs
from policy import PAPER_NAMES, load_checkpoint, policy_from_checkpoint


@dataclasses.dataclass
class Args:
    ckpt: str | None = None
    """checkpoint file (default: the newest runs/*/ckpt.pt, of --task's runs if given)"""
    task: str | None = None
    """without --ckpt: take the newest checkpoint of this task's runs (runs/<task>-*/ckpt.pt)"""
    nfe: tuple[int, ...] = (1,)
    """NFE budgets to evaluate"""
    json: str | None = None
    """where to write the scores (default: eval.json beside the checkpoint)"""
    figure: str | None = None
    """where to save the picture (default: eval.png beside the checkpoint)"""
    seed: int = 0
    """seed of the prior samples drawn during the rollouts"""
    raw: bool = False
    """evaluate the raw weights instead of their exponential moving average"""
    threads: int | None = None
    """torch CPU threads (default: torch's)"""
    episodes: int | None = None
    """evaluation episodes of the closed-loop tasks (default: the protocol's, 50)"""
    horizon: int | None = None
    """steps per evaluation episode (default: the protocol's); shorter for quick looks only"""


def newest_checkpoint(task=""):
    pattern = f"{task}-*/ckpt.pt" if task else "*/ckpt.pt"
    found = sorted(pathlib.Path("runs").glob(pattern), key=lambda p: p.stat().st_mtime)
    if not found:
        raise FileNotFoundError(f"no checkpoint runs/{pattern}; train one with python train.py "
                                f"--task {task or 'TASK'}, or pass --ckpt")
    return found[-1]


def main(argv=None):
    args = cli.parse(Args, argv, description=__doc__)
    if args.threads:
        torch.set_num_threads(args.threads)
    ckpt_path = pathlib.Path(args.ckpt) if args.ckpt else newest_checkpoint(args.task or "")
    checkpoint = load_checkpoint(ckpt_path)
    config = checkpoint["config"]
    if args.task and config["task"] != args.task:
        raise ValueError(f"{ckpt_path} is a {config['task']} checkpoint, not {args.task}")
    policy = policy_from_checkpoint(checkpoint, ema=not args.raw)
    task = envs.load(config["task"])
    options = task.options(config["data"], config["obs"], config["holdout"], args.episodes, args.horizon)
    results = []
    for nfe in tqdm(args.nfe, desc="rollouts per NFE", leave=False):
        generator = torch.Generator().manual_seed(args.seed)
        start = time.time()
        scores = task.evaluate(lambda obs: policy(obs, nfe, generator), options)
        results.append({"nfe": nfe, **scores, "seconds": time.time() - start})
    name = PAPER_NAMES.get(config["method"], config["method"])
    print(f"{ckpt_path} ({task.run_name(options)}, step {checkpoint['step']})")
    print(task.table(name, results))

    json_path = pathlib.Path(args.json) if args.json else ckpt_path.with_name("eval.json")
    plain = [{k: v for k, v in r.items() if not isinstance(v, np.ndarray)} for r in results]  # no rollouts
    json_path.write_text(json.dumps({"checkpoint": str(ckpt_path), "step": checkpoint["step"], "config": config,
                                     "ema": not args.raw, "results": plain}, indent=2))
    figure_path = None
    if task.save_figure is not None:
        figure_path = pathlib.Path(args.figure) if args.figure else ckpt_path.with_name("eval.png")
        task.save_figure(results, figure_path, name)
    print(f"scores: {json_path}" + (f"; picture: {figure_path}" if figure_path else ""))
    return plain


if __name__ == "__main__":
    cli.run(main)
