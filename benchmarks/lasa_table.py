"""Table I of the paper: spherical LASA, ten characters, median DTW and Jerk at NFE 1, 2, 5 and 10.

    python -m benchmarks.lasa_table [--quick] [--seeds 0 1 2] [--jobs N] [--out runs/lasa_table] [--results results]

Trains rfmp, rmfp-v and rmfp-x1 on each of the ten characters with train.py, once per seed (seeded; an
interrupted table resumes where it stopped: finished runs are kept, unfinished ones continue from their
checkpoint), evaluates every run with eval.py, and prints the median over characters of each run's
median over starts (the mean of those medians over the seeds), beside the paper's numbers. Runs go to parallel
processes of one torch thread each. Writes table.json and nfe_sweep.png to the output folder, and the result file
table1_lasa.json to --results (benchmarks/results.py; the figure to docs/figures/table1_lasa.png, or beside the
result file when --results is another folder). The diffusion baselines are optional arms:
--methods rfmp rmfp-v rmfp-x1 rdp-eps rdp-x (and dp); the paper's Table I has no row for them. --quick trains each run
for a sixth of the default budget (a rough table in under 30 minutes on 2 cores; a run that short warms up over a
quarter of its steps, train.py's warmup_cosine); extra options after -- go to train.py. --recipe NAME trains the RMF
methods under a recipe beyond the paper (recipes.py) at the paper's compute (the epochs divided by its step cost) into
table1_lasa_NAME.json; a method that the recipe leaves at the paper's recipe (RFM, a head it does not change) is the
paper table's run itself, in the same folder.
"""
import dataclasses
import pathlib
import statistics
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent

import cli
from envs.lasa import BENCHMARK
from policy import PAPER_NAMES
from benchmarks import results, runs as run_files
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
    seeds: tuple[int, ...] = (0,)
    """training seeds: one run per seed, character and method; the table gives the mean over seeds"""
    epochs: int = 0
    """epochs per run (0: train.py's default, or a sixth of it with --quick)"""
    quick: bool = False
    """a short budget per run, for a rough table in under 30 minutes on 2 cores"""
    jobs: int = 0
    """parallel training processes (0: one per CPU core)"""
    recipe: str = "paper"
    """training recipe of the RMF methods (recipes.RECIPES); another than paper writes table1_lasa_<recipe>.json"""
    results: str = run_files.DEFAULT_RESULTS
    """folder of the result file table1_lasa.json (benchmarks/results.py)"""


def default_epochs():
    from envs.lasa import EPOCHS
    return EPOCHS


def summarise(runs, methods, seeds):
    """({method: [(median DTW, median Jerk) over characters, per NFE]}, the mean over seeds; {method: {seed: the
    same, of that seed's runs}})."""
    per_seed = {}
    for method in methods:
        per_seed[method] = {}
        for seed in seeds:
            per_shape = [r["results"] for (m, _, s), r in runs.items() if m == method and s == seed]
            per_seed[method][seed] = [(float(np.median([res[i]["dtw"] for res in per_shape])),
                                       float(np.median([res[i]["jerk"] for res in per_shape])))
                                      for i in range(len(NFES))]
    table = {method: [tuple(statistics.fmean(per_seed[method][seed][i][k] for seed in seeds) for k in range(2))
                      for i in range(len(NFES))] for method in methods}
    return table, per_seed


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


def record(args, argv, epochs, per_seed, runs, example, load, figure):
    """results/table1_lasa.json: a row per method and NFE, the mean over seeds of the median DTW and Jerk."""
    rows, paper = [], []
    for method in args.methods:
        name = PAPER_NAMES.get(method, method)
        for i, nfe in enumerate(NFES):
            rows.append(run_files.seeded_row(name, nfe, dtw=[per_seed[method][s][i][0] for s in args.seeds],
                                             jerk=[per_seed[method][s][i][1] for s in args.seeds]))
            if method in PAPER:
                paper.append({"method": name, "nfe": nfe, "dtw": PAPER[method][i][0], "jerk": PAPER[method][i][1]})
    characters = f"{len(args.shapes)} character{'s' * (len(args.shapes) != 1)}"
    budget = run_files.budget_of(list(runs.values())) + f"; {characters}, one run each per method and seed"
    recipe = run_files.Recipe(args.recipe)
    return run_files.record(
        recipe.result("table1_lasa"), "lasa_table", argv, example, load, args.results, rows=rows, paper=paper,
        metrics=[results.Metric("dtw", "DTW", ".3f"), results.Metric("jerk", "Jerk", ".0f")], seeds=args.seeds,
        budget=budget, code=["envs/lasa.py", *recipe.code()], figure=figure,
        notes=recipe.notes(args.methods, epochs, PAPER_NAMES, "table1_lasa", args.results),
        extra={"shapes": list(args.shapes), "epochs": epochs})


def main(argv=None):
    argv, args, extra = run_files.parse(Args, argv, __doc__)
    recipe = run_files.Recipe(args.recipe)
    epochs = args.epochs or (max(1, default_epochs() // 6) if args.quick else default_epochs())
    out = ROOT / args.out
    jobs = [(m, s, seed) for seed in args.seeds for s in args.shapes for m in args.methods]

    def options(m, s, seed):
        name, train, run_epochs = recipe.run(f"{s}-{m}", m, ["--task", "lasa", "--method", m, "--data", s], epochs)
        return out / f"{name}-seed{seed}", [*train, "--seed", seed, *extra], run_files.eval_options(NFES), run_epochs

    with results.LoadSampler() as load:
        start = time.time()
        done = run_files.run_jobs(train_and_eval, {job: options(*job) for job in jobs}, args.jobs, start=start,
                                  name=lambda j: f"{j[1]} {j[0]}" + (f" seed {j[2]}" if len(args.seeds) > 1 else ""))
        runs = {job: r[0] for job, r in done.items()}
        table, per_seed = summarise(runs, args.methods, args.seeds)
        text = format_table(table)
        print(f"\nTable I, spherical LASA, {len(args.shapes)} characters, {epochs} epochs per run, "
              f"{run_files.seeds_text(args.seeds)} "
              f"({time.time() - start:.0f} s); ours, paper's in brackets:\n{text}")
        per_shape = {f"{s} {m}" + (f" seed{seed}" if len(args.seeds) > 1 else ""):
                     [{k: r[k] for k in ("nfe", "dtw", "jerk")} for r in run["results"]]
                     for (m, s, seed), run in sorted(runs.items(), key=lambda kv: (kv[0][2], kv[0][1], kv[0][0]))}
        summary = {"epochs": epochs, **run_files.seed_keys(args.seeds, per_seed=per_seed), "nfe": NFES,
                   "table": table, "paper": PAPER, "runs": per_shape}
        tail = recipe.suffix()
        figure = run_files.write_summary(out / f"table{tail}.json", summary, out / f"nfe_sweep{tail}.png",
                                         lambda path: plot(table, path), recipe.result("table1_lasa"), args.results)
    example = run_files.example_commands(*options(*jobs[0]))
    path = record(args, argv, epochs, per_seed, runs, example, load, figure)
    print(f"written: {path}")


if __name__ == "__main__":
    cli.run(main)
