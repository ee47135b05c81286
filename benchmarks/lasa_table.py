"""Table I of the paper: spherical LASA, ten characters, median DTW and Jerk at NFE 1, 2, 5 and 10.

    python -m benchmarks.lasa_table [--quick] [--jobs N] [--out runs/lasa_table]

Trains rfmp, rmfp-v and rmfp-x1 on each of the ten characters with train.py (seeded; an interrupted
table resumes where it stopped: finished runs are kept, unfinished ones continue from their
checkpoint), evaluates every run with eval.py, and prints the median over characters of each run's
median over starts, beside the paper's numbers. Runs go to parallel processes of one torch thread each.
Writes table.json and nfe_sweep.png to the output folder. The diffusion baselines are optional arms:
--methods rfmp rmfp-v rmfp-x1 rdp-eps rdp-x (and dp); the paper's Table I has no row for them. --quick trains each run for a fraction of the
default budget (a rough table in under 30 minutes on 2 cores); extra options after -- go to train.py.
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
from envs.lasa import BENCHMARK
from policy import PAPER_NAMES
from benchmarks.runs import train_and_eval

NFES = (1, 2, 5, 10)
PAPER = {  # Table I of the paper: (DTW, Jerk) at NFE 1, 2, 5, 10
    "rfmp": [(0.090, 857), (0.020, 153), (0.016, 83), (0.016, 59)],
    "rmfp-v": [(0.033, 317), (0.017, 96), (0.019, 86), (0.020, 82)],
    "rmfp-x1": [(0.022, 153), (0.022, 146), (0.026, 143), (0.024, 113)],
}


@dataclasses.dataclass
class Args:
    out: str = "runs/lasa_table"
    """folder of the runs, table.json and nfe_sweep.png"""
    methods: tuple[str, ...] = ("rfmp", "rmfp-v", "rmfp-x1")
    """methods to train and compare"""
    shapes: tuple[str, ...] = BENCHMARK
    """LASA characters of the table"""
    seed: int = 0
    """seed of every run"""
    epochs: int = 0
    """epochs per run (0: train.py's default, or a sixth of it with --quick)"""
    quick: bool = False
    """a short budget per run, for a rough table in under 30 minutes on 2 cores"""
    jobs: int = 0
    """parallel training processes (0: one per CPU core)"""


def default_epochs():
    from envs.lasa import EPOCHS
    return EPOCHS


def summarise(runs, methods):
    """{method: [(median DTW, median Jerk) over characters, per NFE]}."""
    table = {}
    for method in methods:
        per_shape = [r["results"] for (m, _), r in runs.items() if m == method]
        table[method] = [(float(np.median([res[i]["dtw"] for res in per_shape])),
                          float(np.median([res[i]["jerk"] for res in per_shape]))) for i in range(len(NFES))]
    return table


def format_table(table):
    cell = "| {:<6} {:<8} {:>5} {:<7}"
    lines = ["Method    " + "".join(f"| NFE {n:<25}" for n in NFES),
             "          " + "".join(cell.format("DTW", "(paper)", "Jerk", "(paper)") for _ in NFES)]
    for method, row in table.items():
        paper = [(f"({pd:.3f})", f"({pj:.0f})") for pd, pj in PAPER[method]] if method in PAPER else [("", "")] * len(NFES)
        lines.append(f"{PAPER_NAMES.get(method, method):<10}" + "".join(
            cell.format(f"{d:.3f}", pd, f"{j:.0f}", pj) for (d, j), (pd, pj) in zip(row, paper)))
    return "\n".join(lines)


def plot(table, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(8, 3.2))
    for method, row in table.items():
        for ax, k in zip(axes, range(2)):
            line, = ax.plot(NFES, [r[k] for r in row], marker="o", label=PAPER_NAMES.get(method, method))
            if method in PAPER:
                ax.plot(NFES, [p[k] for p in PAPER[method]], linestyle="--", color=line.get_color(), alpha=0.6)
    for ax, name in zip(axes, ("median DTW (rad)", "median Jerk (demonstration = 1)")):
        ax.set_xscale("log"), ax.set_yscale("log"), ax.set_xticks(NFES, [str(n) for n in NFES])
        ax.set_xlabel("NFE"), ax.set_ylabel(name), ax.grid(alpha=0.3)
    axes[0].legend(title="ours (solid), paper (dashed)", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    split = argv.index("--") if "--" in argv else len(argv)
    args, extra = cli.parse(Args, argv[:split], description=__doc__), argv[split + 1:]
    epochs = args.epochs or (max(1, default_epochs() // 6) if args.quick else default_epochs())
    if args.quick and "--warmup-steps" not in extra:
        extra = [*extra, "--warmup-steps", "100"]  # the paper's 500 would outlast a quick run
    out = ROOT / args.out
    jobs = [(m, s) for s in args.shapes for m in args.methods]
    start, runs = time.time(), {}
    with concurrent.futures.ThreadPoolExecutor(args.jobs or os.cpu_count()) as pool:
        futures = {pool.submit(train_and_eval, out / f"{s}-{m}-seed{args.seed}",
                               ["--task", "lasa", "--method", m, "--data", s, "--seed", args.seed, *extra],
                               ["--nfe", *NFES], epochs): (m, s) for m, s in jobs}
        for i, future in enumerate(concurrent.futures.as_completed(futures), 1):
            runs[futures[future]] = future.result()[0]
            print(f"[{i}/{len(jobs)}] {futures[future][1]} {futures[future][0]} done ({time.time() - start:.0f} s)", flush=True)
    table = summarise(runs, args.methods)
    text = format_table(table)
    print(f"\nTable I, spherical LASA, {len(args.shapes)} characters, {epochs} epochs per run, seed {args.seed} "
          f"({time.time() - start:.0f} s); ours, paper's in brackets:\n{text}")
    per_shape = {f"{s} {m}": [{k: r[k] for k in ("nfe", "dtw", "jerk")} for r in run["results"]]
                 for (m, s), run in sorted(runs.items(), key=lambda kv: kv[0][::-1])}
    (out / "table.json").write_text(json.dumps({"epochs": epochs, "seed": args.seed, "nfe": NFES, "table": table,
                                                "paper": PAPER, "runs": per_shape}, indent=2))
    plot(table, out / "nfe_sweep.png")
    print(f"written: {out / 'table.json'}, {out / 'nfe_sweep.png'}")


if __name__ == "__main__":
    cli.run(main)
