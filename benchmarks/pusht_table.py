"""Table II of the paper: spherical Push-T, coverage score (%) at NFE 1, 2, 5 and 10.

    python -m benchmarks.pusht_table [--quick] [--jobs N] [--episodes 50] [--out runs/pusht_table]

Trains rdp-eps, rdp-x, rfmp, rmfp-v and rmfp-x1 with train.py (seeded; finished runs are kept and unfinished
ones resume from their checkpoint) on Diffusion Policy's 206 human demonstrations, pusht_cchi_v7_replay.zarr,
where ../shared/data/pusht holds them (or --data names them), else on the scripted expert's (generated if
missing, python -m envs.experts.pusht); evaluates every run with eval.py on the 50 evaluation episodes and
prints the table beside the paper's numbers, with our scripted expert's coverage score on the same
episodes below. Runs go to parallel processes of one torch thread each. Writes
table.json to the output folder. --quick trains each run for a fifth of the default budget; extra
options after -- go to train.py.
"""
import concurrent.futures
import dataclasses
import json
import os
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent

import cli
from envs import pusht
from envs.experts.pusht import expert_episode, generate
from policy import PAPER_NAMES
from benchmarks.runs import train_and_eval

NFES = (1, 2, 5, 10)
HUMAN_DATA = "../shared/data/pusht/pusht_cchi_v7_replay.zarr"  # relative to the repository root
PAPER = {  # Table II of the paper: coverage (%) at NFE 1, 2, 5, 10
    "rdp-eps": [15.0, 51.8, 83.9, 81.6],
    "rdp-x": [73.1, 74.0, 76.0, 74.4],
    "rfmp": [67.9, 77.2, 84.7, 83.9],
    "rmfp-v": [78.5, 81.0, 85.7, 84.1],
    "rmfp-x1": [76.0, 78.3, 81.7, 85.0],
}


@dataclasses.dataclass
class Args:
    out: str = "runs/pusht_table"
    """folder of the runs and table.json"""
    methods: tuple[str, ...] = ("rdp-eps", "rdp-x", "rfmp", "rmfp-v", "rmfp-x1")
    """methods to train and compare"""
    data: str = ""
    """demonstrations ('': the human ones at HUMAN_DATA if present, else the expert's, generated if missing)"""
    seed: int = 0
    """seed of every run"""
    epochs: int = 0
    """epochs per run (0: the task's default, or a fifth of it with --quick)"""
    quick: bool = False
    """a fifth of the default budget per run, for a rough table"""
    episodes: int = 50
    """evaluation episodes per NFE (the protocol's 50)"""
    jobs: int = 0
    """parallel training processes (0: one per CPU core)"""


def expert_ceiling(episodes):
    """The expert's coverage score (%) on the evaluation episodes."""
    best = [expert_episode(pusht.EVAL_SEED + i, max_steps=pusht.EVAL_STEPS)[2] for i in range(episodes)]  # max coverage
    return 100 * float(np.mean([pusht.reward_of(c) for c in best]))


def format_table(table, ceiling):
    cell = "| {:>5} {:<7}"
    lines = ["Method    " + "".join(f"| NFE {n:<10}" for n in NFES),
             "          " + "".join(cell.format("ours", "(paper)") for _ in NFES)]
    for method, row in table.items():
        paper = PAPER.get(method, [float("nan")] * len(NFES))
        lines.append(f"{PAPER_NAMES.get(method, method):<10}" + "".join(
            cell.format(f"{c:.1f}", f"({p:.1f})") for c, p in zip(row, paper)))
    lines.append(f"{'Expert':<10}" + "".join(cell.format(f"{ceiling:.1f}", "") for _ in NFES))
    return "\n".join(lines)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    split = argv.index("--") if "--" in argv else len(argv)
    args, extra = cli.parse(Args, argv[:split], description=__doc__), argv[split + 1:]
    epochs = args.epochs or (max(1, pusht.EPOCHS // 5) if args.quick else pusht.EPOCHS)
    args.data = args.data or (HUMAN_DATA if (ROOT / HUMAN_DATA).exists() else pusht.DEFAULT_DATA)
    data = ROOT / args.data
    start = time.time()
    if not data.exists():  # once here, not in every parallel run
        generate(data)
    out = ROOT / args.out
    order = sorted(args.methods, key=lambda m: not m.startswith("rmfp"))  # the slowest runs first
    runs, times = {}, {}
    with concurrent.futures.ThreadPoolExecutor(args.jobs or os.cpu_count()) as pool:
        futures = {pool.submit(train_and_eval, out / f"{m}-seed{args.seed}",
                               ["--task", "pusht", "--method", m, "--data", args.data, "--seed", args.seed, *extra],
                               ["--nfe", *NFES, "--episodes", args.episodes], epochs): m for m in order}
        for i, future in enumerate(concurrent.futures.as_completed(futures), 1):
            method = futures[future]
            runs[method], times[method] = future.result()
            print(f"[{i}/{len(order)}] {method} done ({time.time() - start:.0f} s)", flush=True)
    table = {m: [r["coverage"] for r in runs[m]["results"]] for m in args.methods}
    ceiling = expert_ceiling(args.episodes)
    steps = {m: runs[m]["step"] for m in args.methods}
    print(f"\nTable II, spherical Push-T, coverage (%) over {args.episodes} episodes, trained on {args.data}, "
          f"{epochs} epochs per run "
          f"({', '.join(f'{PAPER_NAMES.get(m, m)} {s} steps' for m, s in steps.items())}), seed {args.seed} "
          f"({time.time() - start:.0f} s); ours, paper's in brackets; the expert on the same episodes:\n"
          + format_table(table, ceiling))
    for m in args.methods:
        if times[m]:
            print(f"  {PAPER_NAMES.get(m, m)}: train {times[m]['train_s']:.0f} s, eval {times[m]['eval_s']:.0f} s")
    (out / "table.json").write_text(json.dumps({"data": args.data, "epochs": epochs, "seed": args.seed, "episodes": args.episodes,
                                                "nfe": NFES, "table": table, "paper": PAPER, "expert": ceiling,
                                                "steps": steps, "times": times}, indent=2))
    print(f"written: {out / 'table.json'}")


if __name__ == "__main__":
    cli.run(main)
