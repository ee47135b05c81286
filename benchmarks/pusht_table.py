"""Table II of the paper: spherical Push-T, coverage score (%) at NFE 1, 2, 5 and 10.

    python -m benchmarks.pusht_table [--quick] [--seeds 0 1 2] [--one-seed rdp-eps rdp-x] [--jobs N]
                                     [--episodes 50] [--episodes-extra 500] [--out runs/pusht_table] [--results results]

Trains rdp-eps, rdp-x, rfmp, rmfp-v and rmfp-x1 with train.py (seeded; finished runs are kept and unfinished
ones resume from their checkpoint) on Diffusion Policy's 206 human demonstrations, pusht_cchi_v7_replay.zarr
(docs/usage.md says where to download it), where HUMAN_DATA finds them or --data names them, else on the
scripted expert's (generated if missing, python -m envs.experts.pusht); evaluates every run with eval.py on the
50 evaluation episodes and prints the table beside the paper's numbers, with our scripted expert's coverage
score on the same episodes below. --seeds trains every method once per seed; the table gives the mean over them; --one-seed names methods trained at
the first seed only.
--episodes-extra N scores every run a second time, on N episodes (eval.py into the run's eval_<N>.json, kept once
written), and prints that table with the standard error across episodes. Runs go to parallel processes of one
torch thread each. Writes table.json to the output folder and the result file table2_pusht.json to --results
(benchmarks/results.py). --quick trains each run for a fifth of the default budget; extra options after -- go to
train.py. --recipe NAME trains the RMF methods under a recipe beyond the paper (recipes.py) into table2_pusht_NAME.json
and table_NAME.json (benchmarks/runs.py's Recipe: a method it leaves at the paper's recipe is the paper table's run).
"""
import dataclasses
import json
import math
import pathlib
import statistics
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent

import cli
from envs import pusht
from envs.experts.pusht import expert_episode, generate
from policy import PAPER_NAMES
from benchmarks import results, runs as run_files
from benchmarks.runs import evaluate_again, train_and_eval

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
    seeds: tuple[int, ...] = (0,)
    """training seeds: one run per seed and method; the table gives the mean over seeds"""
    one_seed: tuple[str, ...] = ()
    """methods trained at the first of --seeds only (their rows are that seed's)"""
    epochs: int = 0
    """epochs per run (0: the task's default, or a fifth of it with --quick)"""
    quick: bool = False
    """a fifth of the default budget per run, for a rough table"""
    episodes: int = 50
    """evaluation episodes per NFE (the protocol's 50)"""
    episodes_extra: int = 0
    """score every run a second time on this many episodes per NFE (500: a standard error across episodes a third
    of 50's), into the run's eval_<N>.json (0: no second evaluation)"""
    jobs: int = 0
    """parallel training processes (0: one per CPU core)"""
    recipe: str = "paper"
    """training recipe of the RMF methods (recipes.RECIPES); another than paper writes table2_pusht_<recipe>.json"""
    results: str = run_files.DEFAULT_RESULTS
    """folder of the result file table2_pusht.json (benchmarks/results.py)"""


def plan(args):
    """{method: its training seeds} and the (method, seed) runs in the order they start, the slowest first."""
    unknown = [m for m in args.one_seed if m not in args.methods]
    if unknown:
        raise SystemExit(f"--one-seed: {', '.join(unknown)} not among --methods ({', '.join(args.methods)})")
    seeds_of = {m: args.seeds[:1] if m in args.one_seed else args.seeds for m in args.methods}
    order = [(m, seed) for seed in args.seeds
             for m in sorted(args.methods, key=lambda m: not m.startswith("rmfp")) if seed in seeds_of[m]]
    return seeds_of, order


def expert_ceiling(episodes):
    """The expert's coverage score (%) on the evaluation episodes."""
    best = [expert_episode(pusht.EVAL_SEED + i, max_steps=pusht.EVAL_STEPS)[2] for i in range(episodes)]  # max coverage
    return 100 * float(np.mean([pusht.reward_of(c) for c in best]))


def format_table(table, ceiling, errors=None):
    """The table beside the paper's; with errors ({method: per NFE}), each value ± its error; ceiling (None: no
    row): the expert's."""
    cell = "| {:>5} {:<7}" if errors is None else "| {:>10} {:<7}"
    lines = ["Method    " + "".join(f"| NFE {n:<{10 if errors is None else 15}}" for n in NFES),
             "          " + "".join(cell.format("ours", "(paper)") for _ in NFES)]
    for method, row in table.items():
        paper = PAPER.get(method, [float("nan")] * len(NFES))
        spread = [f" ± {e:.1f}" for e in errors[method]] if errors is not None else [""] * len(NFES)
        lines.append(f"{PAPER_NAMES.get(method, method):<10}" + "".join(
            cell.format(f"{c:.1f}{e}", f"({p:.1f})") for c, e, p in zip(row, spread, paper)))
    if ceiling is not None:
        lines.append(f"{'Expert':<10}" + "".join(cell.format(f"{ceiling:.1f}", "") for _ in NFES))
    return "\n".join(lines)


def standard_error(per_seed_scores):
    """The standard error (%) across episodes of a mean over seeds of per-episode scores (eval.py's per_episode, 0..1
    each): the seeds' episode sets taken as independent."""
    variances = [statistics.variance(scores) / len(scores) if len(scores) > 1 else float("nan")
                 for scores in per_seed_scores]
    return 100 * math.sqrt(sum(variances)) / len(variances)


def summarise(runs, methods, seeds):
    """{method: coverage (%) per NFE, the mean over seeds}, {method: [coverage per NFE, one list per seed]},
    {method: standard error across episodes per NFE}; seeds: {method: its seeds}."""
    per_seed = {m: [[r["coverage"] for r in runs[m, s]["results"]] for s in seeds[m]] for m in methods}
    table = {m: [statistics.fmean(column) for column in zip(*per_seed[m])] for m in methods}
    errors = {m: [standard_error([runs[m, s]["results"][i]["per_episode"] for s in seeds[m]])
                  for i in range(len(NFES))] for m in methods}
    return table, per_seed, errors


def record(args, argv, epochs, runs, summaries, ceiling, example, load):
    """results/table2_pusht.json: a row per method and NFE, the coverage (mean over seeds) with the standard error
    across episodes, and the second evaluation's where there is one."""
    _, per_seed, errors = summaries[0]
    extra = summaries[1] if len(summaries) > 1 else None  # the second evaluation's
    rows, paper = [], []
    for method in args.methods:
        name = PAPER_NAMES.get(method, method)
        for i, nfe in enumerate(NFES):
            row = run_files.seeded_row(name, nfe, coverage=[c[i] for c in per_seed[method]])
            row["coverage_se"] = errors[method][i]
            if extra is not None:
                row.update({k.replace("coverage", f"coverage_{args.episodes_extra}"): v for k, v in
                            run_files.seeded_row(name, nfe, coverage=[c[i] for c in extra[1][method]]).items()
                            if k.startswith("coverage")})
                row[f"coverage_{args.episodes_extra}_se"] = extra[2][method][i]
            rows.append(row)
            if method in PAPER:
                paper.append({"method": name, "nfe": nfe, "coverage": PAPER[method][i]})
    metrics = [results.Metric("coverage", f"coverage % ({args.episodes} ep.)", ".1f")]
    if extra is not None:
        metrics += [results.Metric(f"coverage_{args.episodes_extra}", f"coverage % ({args.episodes_extra} ep.)", ".1f"),
                    results.Metric(f"coverage_{args.episodes_extra}_se", "s.e.", ".1f")]
    human = args.data.endswith(".zarr")
    budget = run_files.budget_of(list(runs.values()), data=args.data)
    notes = ["Our scripted expert on the same {episodes} evaluation episodes: {expert:.1f}% coverage."]
    if extra is not None:
        notes.append("s.e.: the standard error across the {episodes_extra} episodes of the second evaluation"
                     + (" (of the mean over seeds, their episode sets taken as independent)."
                        if len(args.seeds) > 1 else "."))
    if args.one_seed and len(args.seeds) > 1:
        notes.append(f"{', '.join(PAPER_NAMES.get(m, m) for m in args.one_seed)}: seed {args.seeds[0]} only.")
    recipe = run_files.Recipe(args.recipe)
    notes += recipe.notes(args.methods, epochs, PAPER_NAMES, "table2_pusht", args.results,
                          keys=["coverage", *([f"coverage_{args.episodes_extra}"] if extra is not None else [])])
    return run_files.record(
        recipe.result("table2_pusht"), "pusht_table", argv, example, load, args.results, rows=rows, paper=paper,
        metrics=metrics, episodes=args.episodes, seeds=args.seeds, budget=budget,
        code=["envs/pusht.py", "envs/experts/pusht.py", *recipe.code()],
        notes=notes, extra={"expert": ceiling, "episodes_extra": args.episodes_extra or None, "epochs": epochs,
               "human_demonstrations": human, "one_seed": list(args.one_seed) or None})


def main(argv=None):
    argv, args, extra = run_files.parse(Args, argv, __doc__)
    recipe = run_files.Recipe(args.recipe)
    epochs = args.epochs or (max(1, pusht.EPOCHS // 5) if args.quick else pusht.EPOCHS)
    args.data = args.data or (HUMAN_DATA if (ROOT / HUMAN_DATA).exists() else pusht.DEFAULT_DATA)
    data = ROOT / args.data
    out = ROOT / args.out
    seeds_of, order = plan(args)

    def options(m, seed):
        name, train, run_epochs = recipe.run(m, m, ["--task", "pusht", "--method", m, "--data", args.data], epochs)
        return (out / f"{name}-seed{seed}", [*train, "--seed", seed, *extra],
                run_files.eval_options(NFES, args.episodes), run_epochs)

    def label(m, seed):
        return m if seed == args.seeds[0] else f"{m}-seed{seed}"

    with results.LoadSampler() as load:
        start = time.time()
        if not data.exists():  # once here, not in every parallel run
            generate(data)
        done = run_files.run_jobs(train_and_eval, {job: options(*job) for job in order}, args.jobs, start=start,
                                  name=lambda job: label(*job))
        runs, times = {job: r[0] for job, r in done.items()}, {label(*job): r[1] for job, r in done.items()}
        summaries = [summarise(runs, args.methods, seeds_of)]
        if args.episodes_extra:
            name = f"eval_{args.episodes_extra}"
            again = run_files.run_jobs(evaluate_again, {job: (options(*job)[0], name, NFES, args.episodes_extra)
                                                        for job in order}, args.jobs, start=start,
                                       name=lambda job: label(*job), verb=f"scored on {args.episodes_extra} episodes")
            for job, (_, seconds) in again.items():
                times[label(*job)][f"{name}_s"] = seconds
            summaries.append(summarise({job: r[0] for job, r in again.items()}, args.methods, seeds_of))
        table, per_seed, _ = summaries[0]
        ceiling = expert_ceiling(args.episodes)
        steps = {m: runs[m, args.seeds[0]]["step"] for m in args.methods}
        seeds = run_files.seeds_text(args.seeds) + (
            f" ({', '.join(PAPER_NAMES.get(m, m) for m in args.one_seed)}: seed {args.seeds[0]} only)"
            if args.one_seed and len(args.seeds) > 1 else "")
        print(f"\nTable II, spherical Push-T, coverage (%) over {args.episodes} episodes, trained on {args.data}, "
              f"{epochs} epochs per run "
              f"({', '.join(f'{PAPER_NAMES.get(m, m)} {s} steps' for m, s in steps.items())}), {seeds} "
              f"({time.time() - start:.0f} s); ours, paper's in brackets; the expert on the same episodes:\n"
              + format_table(table, ceiling))
        run_files.print_times([(PAPER_NAMES.get(m, m) + (f" seed {seed}" if len(args.seeds) > 1 else ""),
                                times[label(m, seed)]) for m, seed in order])
        second = {}
        if args.episodes_extra:
            table_extra, per_seed_extra, errors_extra = summaries[1]
            print(f"\nThe same runs scored on {args.episodes_extra} episodes: coverage (%) ± the standard error "
                  "across episodes, paper's in brackets:\n" + format_table(table_extra, None, errors_extra))
            second = {"extra": {"episodes": args.episodes_extra, "table": table_extra, "se": errors_extra,
                                **({"table_seeds": per_seed_extra} if len(args.seeds) > 1 else {})}}
        summary = out / f"table{recipe.suffix()}.json"
        summary.write_text(json.dumps({"data": args.data, "epochs": epochs,
                                                    **run_files.seed_keys(args.seeds, table_seeds=per_seed),
                                                    "episodes": args.episodes, "nfe": NFES, "table": table,
                                                    "paper": PAPER, "expert": ceiling, "steps": steps, "times": times,
                                                    **second}, indent=2))
        print(f"written: {summary}")
    example = run_files.example_commands(*options(*order[0]))
    path = record(args, argv, epochs, runs, summaries, ceiling, example, load)
    print(f"written: {path}")


if __name__ == "__main__":
    cli.run(main)
