"""Budget curves on Robomimic Tool Hang and Transport: success and the stages reached at NFE 1 and 10 against the
training steps, for RMF-v and RFM, beside the paper's values (its Tables IV and V, at its full budget).

    python -m benchmarks.robomimic_budget --task toolhang|transport [--epochs 3 9 27] [--episodes 10] [--jobs 2]
        [--methods rmfp-v rfmp] [--nfe 1 10] [--out runs/<task>_budget] [-- extra train.py options]

Each (method, epochs) pair is one run of train.py on the task's default demonstrations (recorded by the scripted
expert on first use, envs/experts/robomimic.py), with its own cosine schedule run to the end, then eval.py on the
evaluation episodes (seeds 100000 + i, 700 steps); finished runs are kept and unfinished ones resume
(benchmarks/runs.py). Prints the table, writes budget.json and budget.png (success and stages against steps, the
paper's values as dashed lines) to the output folder.
"""
import concurrent.futures
import dataclasses
import json
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent

import cli
from envs import robomimic
from policy import PAPER_NAMES
from benchmarks.robomimic_table import NFES, PAPER
from benchmarks.runs import train_and_eval


@dataclasses.dataclass
class Args:
    task: str = "toolhang"
    """toolhang or transport"""
    methods: tuple[str, ...] = ("rmfp-v", "rfmp")
    """methods to train"""
    epochs: tuple[int, ...] = (3, 9, 27)
    """the budgets: epochs per run, each with its own schedule"""
    nfe: tuple[int, ...] = (1, 10)
    """network evaluations per chunk at evaluation"""
    episodes: int = 10
    """evaluation episodes per point (the protocol's is 50)"""
    horizon: int = 0
    """steps per evaluation episode (0: the protocol's 700); shorter for tests only"""
    data: str = ""
    """demonstrations, robomimic hdf5; default data/<task>_expert.hdf5, recorded by the expert if missing"""
    seed: int = 0
    """seed of every run"""
    jobs: int = 1
    """parallel train-and-evaluate processes"""
    out: str = ""
    """folder of the runs, budget.json and budget.png; default runs/<task>_budget"""


def plot(path, task, points, paper, nfes):
    """Success (solid) and each stage (dotted) against training steps, one panel per NFE, the paper's success at
    its full budget dashed."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(nfes), figsize=(5 * len(nfes), 3.8), sharey=True, squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, nfe in zip(axes[0], nfes):
        for colour, (method, rows) in zip(colours, points.items()):
            steps = [r["steps"] for r in rows]
            name = PAPER_NAMES.get(method, method)
            ax.plot(steps, [r["success"][str(nfe)] for r in rows], "o-", color=colour, label=f"{name} success")
            for style, stage in zip((":", "-."), rows[0]["stages"][str(nfe)]):
                ax.plot(steps, [r["stages"][str(nfe)][stage] for r in rows], style, marker=".", color=colour,
                        label=f"{name}: {stage}")
            if method in paper and nfe in NFES:
                ax.axhline(paper[method][NFES.index(nfe)], color=colour, ls="--", lw=1,
                           label=f"{name}, paper (full budget)")
        ax.set(title=f"{task}, NFE {nfe}", xlabel="training steps (batch 64)", xscale="log", ylim=(-3, 103))
        ticks = sorted({r["steps"] for rows in points.values() for r in rows})
        ax.set_xticks(ticks, [str(t) for t in ticks])
        ax.minorticks_off()
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("% of episodes")
    axes[0][-1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    split = argv.index("--") if "--" in argv else len(argv)
    args, extra = cli.parse(Args, argv[:split], description=__doc__), argv[split + 1:]
    if args.task not in robomimic.ROBOSUITE:
        raise SystemExit(f"--task must be one of {', '.join(robomimic.ROBOSUITE)}, got {args.task!r}")
    data = ROOT / (args.data or robomimic.default_data(args.task))
    start = time.time()
    if not data.exists():
        from envs.experts.robomimic import generate
        generate(args.task, data)
    out = ROOT / (args.out or f"runs/{args.task}_budget")
    jobs = [(m, e) for e in sorted(args.epochs, reverse=True) for m in args.methods]  # the longest first
    horizon = ["--horizon", args.horizon] if args.horizon else []
    results = {}
    with concurrent.futures.ThreadPoolExecutor(args.jobs) as pool:
        futures = {pool.submit(train_and_eval, out / f"{m}-e{e}-seed{args.seed}",
                               ["--task", args.task, "--method", m, "--data", data, "--seed", args.seed, *extra],
                               ["--nfe", *args.nfe, "--episodes", args.episodes, *horizon], e): (m, e)
               for m, e in jobs}
        for i, future in enumerate(concurrent.futures.as_completed(futures), 1):
            results[futures[future]] = future.result()
            print(f"[{i}/{len(jobs)}] {futures[future]} done ({time.time() - start:.0f} s)", flush=True)
    points = {m: [] for m in args.methods}
    for m in args.methods:
        for e in sorted(args.epochs):
            scores, times = results[m, e]
            by_nfe = {str(r["nfe"]): r for r in scores["results"]}
            points[m].append({"epochs": e, "steps": scores["step"], "train_s": times.get("train_s"),
                              "eval_s": times.get("eval_s"),
                              "success": {n: by_nfe[n]["success"] for n in by_nfe},
                              "stages": {n: by_nfe[n]["stages"] for n in by_nfe}})
    paper = PAPER.get(args.task, {})
    print(f"\n{args.task}: success (%) over {args.episodes} episodes of {args.horizon or 700} steps per point, seed {args.seed} "
          f"({time.time() - start:.0f} s); paper's value at its full budget in brackets")
    for m, rows in points.items():
        name = PAPER_NAMES.get(m, m)
        for r in rows:
            cells = "  ".join(
                f"NFE {n}: {r['success'][str(n)]:5.1f}"
                + (f" ({paper[m][NFES.index(n)]:.0f})" if m in paper and n in NFES else "")
                + "".join(f", {s} {v:.0f}" for s, v in r["stages"][str(n)].items()) for n in args.nfe)
            times = f"train {r['train_s']:.0f} s, eval {r['eval_s']:.0f} s" if r["train_s"] else ""
            print(f"{name:<7} {r['epochs']:>3} epochs {r['steps']:>6} steps | {cells} | {times}")
    out.mkdir(parents=True, exist_ok=True)
    (out / "budget.json").write_text(json.dumps({"task": args.task, "episodes": args.episodes, "seed": args.seed,
                                                 "nfe": list(args.nfe), "points": points, "paper": paper}, indent=2))
    plot(out / "budget.png", args.task, points, paper, args.nfe)
    print(f"written: {out / 'budget.json'}, {out / 'budget.png'}")


if __name__ == "__main__":
    cli.run(main)
