"""What moves RMF's one-NFE entries on spherical Push-T: small ablations scored on 500 episodes.

    python -m benchmarks.pusht_ablation [--arms x1 x1-hemi v v-hemi ...] [--seeds 0] [--jobs 2]
                                        [--table runs/pusht_table] [--budget runs/pusht_budget]
                                        [--out runs/pusht_ablation] [--results results]
                                        [--epochs E] [--episodes 50] [--episodes-extra 500] [-- train.py options]

Each arm is one train.py run of RMF-x1 or RMF-v on the human demonstrations (where benchmarks/pusht_table.py finds
them) at the task's default budget, with one option changed (ARMS: the prior, its scale, the pole weight on the
velocity head, lambda_semi, the budget), scored as `pusht_table --episodes-extra 500` scores its runs: eval.py
on the protocol's 50 episodes at NFE 1, 2, 5 and 10, then on 500 (the standard error across episodes a third of
50's). The arms that change nothing ("x1", "v") are Table II's runs of that seed in --table's folder, and the
-longer arms are the Push-T budget curve's runs at that budget in --budget's folder (the same train.py and eval.py
commands): trained once, shared by the scripts. A budget other than Table II's (--epochs 20, at which the committed
ablation ran) takes the runs without an option from the budget curve's folder too.
Runs are seeded and resumable (finished runs are kept), in parallel processes of one torch thread each. Prints
coverage at each NFE on 500 episodes with its standard error, and writes ablation.json to --out and the result
file pusht_ablation.json to --results (benchmarks/results.py). The pole weight's eps and the endpoint head's
projection onto the manifold are not train.py options, so no arm changes them.
"""
import dataclasses
import json

import cli
from benchmarks import results, runs as run_files
from benchmarks.pusht_table import HUMAN_DATA, NFES, PAPER, ROOT, standard_error
from benchmarks.runs import evaluate_again, train_and_eval
from envs import pusht
from policy import PAPER_NAMES

# arm -> (method, train.py options beside the defaults, what the arm changes)
ARMS = {
    "x1": ("rmfp-x1", [], "the defaults (wrapped Gaussian prior of scale 1 at the Frechet mean)"),
    "x1-hemi": ("rmfp-x1", ["--prior", "hemi"], "prior: uniform on the hemisphere of the mean"),
    "v": ("rmfp-v", [], "the defaults (wrapped Gaussian prior, pole weight on the velocity head)"),
    "v-hemi": ("rmfp-v", ["--prior", "hemi"], "prior: uniform on the hemisphere of the mean"),
    "x1-scale0.5": ("rmfp-x1", ["--prior-scale", "0.5"], "prior: wrapped Gaussian of scale 0.5"),
    "v-scale0.5": ("rmfp-v", ["--prior-scale", "0.5"], "prior: wrapped Gaussian of scale 0.5"),
    "v-unweighted": ("rmfp-v", ["--no-weight-velocity"], "no pole weight on the velocity head (the paper's)"),
    "x1-semi5": ("rmfp-x1", ["--lambda-semi", "5"], "lambda_semi 5 (LASA's)"),
    "v-semi5": ("rmfp-v", ["--lambda-semi", "5"], "lambda_semi 5 (LASA's)"),
    "x1-longer": ("rmfp-x1", [], "1.5 times the epochs (30 at 20, 45 at the default 30)"),
    "v-longer": ("rmfp-v", [], "1.5 times the epochs (30 at 20, 45 at the default 30)"),
}
LONGER = 1.5  # the -longer arms' budget over the others'



@dataclasses.dataclass
class Args:
    arms: tuple[str, ...] = ("x1", "x1-hemi", "v", "v-hemi")
    """the arms to run, in this order (ARMS lists them all)"""
    seeds: tuple[int, ...] = (0,)
    """training seeds: one run per arm and seed"""
    data: str = ""
    """demonstrations ('': the human ones at pusht_table's HUMAN_DATA if present, else the task's default)"""
    epochs: int = 0
    """epochs per run (0: the task's default); the -longer arms train LONGER times as many"""
    episodes: int = 50
    """the first evaluation's episodes per NFE (the protocol's 50)"""
    episodes_extra: int = 500
    """the second evaluation's episodes per NFE, the ablation's score"""
    jobs: int = 0
    """parallel runs (0: one per CPU core)"""
    table: str = "runs/pusht_table"
    """pusht_table.py's output folder, where the arms that change nothing are Table II's runs"""
    budget: str = "runs/pusht_budget"
    """pusht_budget.py's output folder, where the -longer arms are the budget curve's runs at their epochs"""
    out: str = "runs/pusht_ablation"
    """folder of the other arms' runs and ablation.json"""
    results: str = run_files.DEFAULT_RESULTS
    """folder of the result file pusht_ablation.json (benchmarks/results.py)"""


def run_options(args, arm, seed, extra=()):
    """(folder, train options, eval options, epochs) of one arm's run, pusht_table.py's own for the default arms."""
    method, options, _ = ARMS[arm]
    epochs = args.epochs or pusht.EPOCHS
    longer = arm.endswith("-longer")
    epochs = round(LONGER * epochs) if longer else epochs
    if longer or not options:  # a run of Table II at its budget, else of the budget curve at its own
        folder = run_files.shared_folder(ROOT / args.budget, method, epochs, seed, table=ROOT / args.table,
                                         without_table=not longer)
    else:
        folder = ROOT / args.out / f"{arm}-seed{seed}"
    train = ["--task", "pusht", "--method", method, "--data", args.data, "--seed", seed, *extra, *options]
    return folder, train, run_files.eval_options(NFES, args.episodes), epochs


def run_arm(args, arm, seed, extra):
    """Train and score one run; returns (eval JSON of --episodes, of --episodes-extra, times)."""
    folder, train, evaluate, epochs = run_options(args, arm, seed, extra)
    scores, times = train_and_eval(folder, train, evaluate, epochs)
    name = f"eval_{args.episodes_extra}"
    again, seconds = evaluate_again(folder, name, NFES, args.episodes_extra)
    return scores, again, {**times, f"{name}_s": seconds}


def main(argv=None):
    argv, args, extra = run_files.parse(Args, argv, __doc__)
    unknown = [a for a in args.arms if a not in ARMS]
    if unknown:
        raise SystemExit(f"--arms: unknown {', '.join(unknown)}; one of {', '.join(ARMS)}")
    args.data = args.data or (HUMAN_DATA if (ROOT / HUMAN_DATA).exists() else pusht.DEFAULT_DATA)
    jobs = [(arm, seed) for seed in args.seeds for arm in args.arms]
    with results.LoadSampler() as load:
        done = run_files.run_jobs(run_arm, {job: (args, *job, extra) for job in jobs}, args.jobs,
                                  name=lambda job: f"{job[0]} seed {job[1]}")
    n = args.episodes_extra
    rows, lines = [], [f"RMF on spherical Push-T, coverage (%) on {n} episodes ± the standard error across "
                       f"episodes ({args.episodes} episodes in brackets), trained on {args.data}"]
    for arm in args.arms:
        method, _, change = ARMS[arm]
        per_seed = [done[arm, s] for s in args.seeds]
        cells = []
        for i, nfe in enumerate(NFES):
            row = run_files.seeded_row(
                arm, nfe, coverage_extra=[again["results"][i]["coverage"] for _, again, _ in per_seed],
                coverage=[scores["results"][i]["coverage"] for scores, _, _ in per_seed])
            row["coverage_extra_se"] = standard_error([again["results"][i]["per_episode"] for _, again, _ in per_seed])
            row.update(method_name=PAPER_NAMES.get(method, method), change=change)
            rows.append(row)
            cells.append(f"{row['coverage_extra']:5.1f} ± {row['coverage_extra_se']:.1f} ({row['coverage']:5.1f})")
        lines.append(f"{arm:<13} NFE " + " | ".join(f"{n}: {c}" for n, c in zip(NFES, cells)) + f"  [{change}]")
    print("\n".join(lines))
    out = ROOT / args.out
    out.mkdir(parents=True, exist_ok=True)
    (out / "ablation.json").write_text(json.dumps(
        {"data": args.data, "seeds": list(args.seeds), "rows": rows,
         "times": {f"{a}-seed{s}": t for (a, s), (_, _, t) in done.items()}}, indent=2))
    paper = [{"method": arm, "nfe": nfe, "coverage_extra": PAPER[ARMS[arm][0]][i]}
             for arm in args.arms for i, nfe in enumerate(NFES)]
    scored = [scores for scores, _, _ in done.values()]
    example = run_files.example_commands(*run_options(args, args.arms[0], args.seeds[0], extra))
    path = run_files.record(
        "pusht_ablation", "pusht_ablation", argv, example, load, args.results, rows=rows, paper=paper, episodes=n,
        metrics=[results.Metric("coverage_extra", f"coverage % ({n} ep.)", ".1f"),
                 results.Metric("coverage_extra_se", "s.e.", ".1f"),
                 results.Metric("coverage", f"coverage % ({args.episodes} ep.)", ".1f")], seeds=args.seeds,
        budget=run_files.budget_of(scored, data=args.data), code=["envs/pusht.py", "benchmarks/pusht_table.py"],
        notes=[f"{arm}: {ARMS[arm][0]}, {ARMS[arm][2]}" for arm in args.arms]
              + ["The paper's values in brackets are its Table II entries of the arm's method (its runs use the "
                 "defaults of its Sec. III-C); s.e.: the standard error across the {episodes} episodes."])
    print(f"written: {path}")


if __name__ == "__main__":
    cli.run(main)
