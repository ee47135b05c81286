"""Spherical Push-T against the training budget: where more compute takes each method (Table II's protocol).

    python -m benchmarks.pusht_budget [--methods rmfp-v rfmp] [--epochs 5 10 20] [--jobs 2] [--out runs/pusht_budget]

Trains each method at each budget (epochs of the training windows; train.py, seeded, resumable, on the human
demonstrations where ../shared/data holds them, as benchmarks/pusht_table.py), evaluates each run on the 50
evaluation episodes at NFE 1, 2, 5 and 10, prints coverage against training steps with the wall times, and
draws coverage at NFE 1 and 10 against steps, the paper's Table II values beside, to budget.png. A budget
equal to the one of the Table II runs in --table reuses those runs (same folder, same evaluation), so the
curve's last point is Table II's entry. Writes budget.json and budget.png to the output folder; options
after -- go to train.py.
"""
import concurrent.futures
import dataclasses
import json
import os
import sys
import time

import cli
from benchmarks.pusht_table import HUMAN_DATA, NFES, PAPER, ROOT
from benchmarks.runs import train_and_eval
from envs import pusht
from policy import PAPER_NAMES


@dataclasses.dataclass
class Args:
    out: str = "runs/pusht_budget"
    """folder of the runs, budget.json and budget.png"""
    methods: tuple[str, ...] = ("rmfp-v", "rfmp")
    """methods to train at each budget"""
    epochs: tuple[int, ...] = (5, 10, 20)
    """the budgets, in epochs of the training windows"""
    table: str = "runs/pusht_table"
    """the Table II folder whose runs are reused at its own budget (table.json's epochs)"""
    data: str = ""
    """demonstrations ('': the human ones if present, else the expert's, as benchmarks.pusht_table)"""
    seed: int = 0
    """seed of every run"""
    episodes: int = 50
    """evaluation episodes per NFE"""
    jobs: int = 2
    """parallel training processes"""


def draw(results, path):
    """Coverage at NFE 1 and at NFE 10 against training steps, one line per method, the paper's entry dashed."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), sharey=True)
    for ax, nfe in zip(axes, (1, 10)):
        for i, (method, runs) in enumerate(results.items()):
            color = f"C{i}"
            steps = [r["steps"] for r in runs]
            ax.plot(steps, [r["coverage"][NFES.index(nfe)] for r in runs], "o-", color=color,
                    label=PAPER_NAMES.get(method, method))
            if method in PAPER:
                ax.axhline(PAPER[method][NFES.index(nfe)], color=color, ls="--", lw=1,
                           label=f"{PAPER_NAMES.get(method, method)}, paper")
        ax.set_title(f"NFE {nfe}")
        ax.set_xlabel("training steps (batch 64)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("coverage score (%)")
    axes[1].legend(fontsize=8, loc="lower right")
    fig.suptitle("Spherical Push-T, 50 episodes per point; dashed: the paper's Table II", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    split = argv.index("--") if "--" in argv else len(argv)
    args, extra = cli.parse(Args, argv[:split], description=__doc__), argv[split + 1:]
    data = args.data or (HUMAN_DATA if (ROOT / HUMAN_DATA).exists() else pusht.DEFAULT_DATA)
    table_file = ROOT / args.table / "table.json"
    table_epochs = json.loads(table_file.read_text())["epochs"] if table_file.exists() else None
    out = ROOT / args.out
    start = time.time()
    jobs = {}
    for method in args.methods:
        for epochs in args.epochs:
            reused = epochs == table_epochs
            folder = ROOT / args.table / f"{method}-seed{args.seed}" if reused else out / f"{method}-e{epochs}-seed{args.seed}"
            jobs[(method, epochs)] = folder
    order = sorted(jobs, key=lambda job: -job[1])  # the longest runs first
    done = {}
    with concurrent.futures.ThreadPoolExecutor(args.jobs or os.cpu_count()) as pool:
        futures = {pool.submit(train_and_eval, jobs[job], ["--task", "pusht", "--method", job[0], "--data", data,
                                                           "--seed", args.seed, *extra],
                               ["--nfe", *NFES, "--episodes", args.episodes], job[1]): job for job in order}
        for i, future in enumerate(concurrent.futures.as_completed(futures), 1):
            done[futures[future]] = future.result()
            print(f"[{i}/{len(order)}] {futures[future][0]} at {futures[future][1]} epochs done "
                  f"({time.time() - start:.0f} s)", flush=True)
    results = {m: [{"epochs": e, "steps": done[(m, e)][0]["step"], "train_s": done[(m, e)][1].get("train_s"),
                    "coverage": [r["coverage"] for r in done[(m, e)][0]["results"]]}
                   for e in sorted(args.epochs)] for m in args.methods}
    lines = [f"Spherical Push-T against the training budget, trained on {data}, seed {args.seed}, coverage (%) over "
             f"{args.episodes} episodes ({time.time() - start:.0f} s; load average {os.getloadavg()[0]:.1f})",
             "Method    epochs  steps  train s " + "".join(f"| NFE {n:<3}" for n in NFES)]
    for method, runs in results.items():
        for r in runs:
            train = "kept" if r["train_s"] is None else f"{r['train_s']:.0f}"
            lines.append(f"{PAPER_NAMES.get(method, method):<10}{r['epochs']:>6} {r['steps']:>6} {train:>8} "
                         + "".join(f"| {c:<7.1f}" for c in r["coverage"]))
        if method in PAPER:
            lines.append(f"{'  paper':<10}{'':>6} {'':>6} {'':>8} " + "".join(f"| {c:<7.1f}" for c in PAPER[method]))
    print("\n".join(lines))
    out.mkdir(parents=True, exist_ok=True)
    draw(results, out / "budget.png")
    (out / "budget.json").write_text(json.dumps({"data": data, "seed": args.seed, "episodes": args.episodes,
                                                "nfe": NFES, "results": results, "paper": PAPER}, indent=2))
    print(f"written: {out / 'budget.json'}, {out / 'budget.png'}")


if __name__ == "__main__":
    cli.run(main)
