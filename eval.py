"""Evaluate a trained policy: python eval.py [--ckpt PATH | --task TASK] --nfe 1 [2 5 10] [--json PATH] [--figure PATH].

Rebuilds the policy from the checkpoint alone (the newest runs/*/ckpt by default), rolls it out on
its task (envs/) with each NFE budget and the task options it was trained with, prints the scores in the
layout of the paper's table for the task, writes them as JSON and saves the task's picture of the rollouts,
where it has one (for LASA the paper's Fig. 1; for Push-T frames of the first episode at each NFE, and a
GIF of it at the last NFE beside the picture). eval.json keeps an earlier call's scores of other NFEs when
it scored the same checkpoint step with the same settings, so `--nfe 1` then `--nfe 10` leave both.
"""
import dataclasses
import json
import pathlib
import sys
import time

import numpy as np
import torch
from tqdm import tqdm

import cli
import envs
from atomic import write_atomically
from checkpoint import find_checkpoint, load_checkpoint
from policy import PAPER_NAMES, policy_from_checkpoint
from rdp import SPACINGS
from run_control import set_threads


@dataclasses.dataclass
class Args:
    ckpt: str | None = None
    """checkpoint: a ckpt folder, a run folder or a former ckpt.pt (default: the newest runs/*/ckpt, of --task's
    runs if given)"""
    task: str | None = None
    """without --ckpt: take the newest checkpoint of this task's runs (runs/<task>-*/ckpt)"""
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
    """torch CPU threads (default: as train.py's, 1 while other work keeps the cores busy, else torch's)"""
    episodes: int | None = None
    """evaluation episodes of the closed-loop tasks (default: the protocol's, 50)"""
    horizon: int | None = None
    """steps per evaluation episode (default: the protocol's); shorter for quick looks only"""
    ddim_spacing: str | None = None
    """rdp-eps, rdp-x, dp: sample on this DDIM grid, trailing or leading (default: the checkpoint's; see rdp.py)"""
    device: str = "cpu"
    """where the policy runs: cpu, or cuda (the simulators stay on the CPU; the prior's draws are made on the CPU,
    so a seed gives the same rollouts on either, up to the device's arithmetic)"""


def newest_checkpoint(task=""):
    pattern = f"{task}-*/ckpt" if task else "*/ckpt"
    found = sorted(pathlib.Path("runs").glob(pattern), key=lambda p: p.stat().st_mtime)
    found = found or sorted(pathlib.Path("runs").glob(pattern + ".pt"), key=lambda p: p.stat().st_mtime)
    if not found:
        raise FileNotFoundError(f"no checkpoint runs/{pattern}; train one with python train.py "
                                f"--task {task or 'TASK'}, or pass --ckpt")
    return found[-1]


def checkpoint_path(args):
    """--ckpt (a checkpoint, or a run folder holding one), or the newest checkpoint."""
    return find_checkpoint(args.ckpt) if args.ckpt else newest_checkpoint(args.task or "")


def merged(json_path, record):
    """The scores to write: an earlier file's NFEs are kept where it scored the same checkpoint step with the same
    evaluation settings (this call's NFEs replace their own); otherwise this call's alone."""
    if not json_path.exists():
        return record
    try:
        earlier = json.loads(json_path.read_text())
    except ValueError:
        return record
    same = ("checkpoint", "step", "ema", "seed", "episodes", "horizon", "ddim_spacing")
    if any(earlier.get(k) != record[k] for k in same):
        print(f"{json_path}: its scores of another checkpoint step or other settings are replaced", file=sys.stderr)
        return record
    mine = {r["nfe"] for r in record["results"]}
    results = [r for r in earlier["results"] if r["nfe"] not in mine] + record["results"]
    return {**record, "results": sorted(results, key=lambda r: r["nfe"])}


def main(argv=None):
    args = cli.parse(Args, argv, description=__doc__)
    if min(args.nfe) < 1:
        raise ValueError(f"--nfe must be at least 1 (network evaluations per chunk), got {min(args.nfe)}")
    if args.threads is not None and args.threads < 1:
        raise ValueError(f"--threads must be at least 1, got {args.threads}")
    if args.ddim_spacing not in (None, *SPACINGS):
        raise ValueError(f"--ddim-spacing must be one of {', '.join(SPACINGS)}, got {args.ddim_spacing!r}")
    ckpt_path = checkpoint_path(args)
    checkpoint = load_checkpoint(ckpt_path, training=args.raw)
    config = checkpoint["config"]
    if args.task and config["task"] != args.task:
        raise ValueError(f"{ckpt_path} is a {config['task']} checkpoint, not {args.task}")
    task = envs.load(config["task"])
    options = task.options(config["data"], config["obs"], config["holdout"], args.episodes, args.horizon)
    set_threads(args.threads)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device {args.device}: torch sees no CUDA device (torch {torch.__version__})")
    policy = policy_from_checkpoint(checkpoint, ema=not args.raw, spacing=args.ddim_spacing).to(args.device)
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
    record = merged(json_path, {"checkpoint": str(ckpt_path), "step": checkpoint["step"], "config": config,
                                "ema": not args.raw, "seed": args.seed, "episodes": args.episodes,
                                "horizon": args.horizon, "ddim_spacing": args.ddim_spacing or config["ddim_spacing"],
                                "results": plain})
    write_atomically(json_path, lambda f: f.write(json.dumps(record, indent=2).encode()))
    figure_path = None
    if task.save_figure is not None:
        figure_path = pathlib.Path(args.figure) if args.figure else ckpt_path.with_name("eval.png")
        task.save_figure(results, figure_path, name)
    print(f"scores: {json_path}" + (f"; picture: {figure_path}" if figure_path else ""))
    return plain


if __name__ == "__main__":
    cli.run(main)
