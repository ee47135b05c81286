"""Spherical Push-T against the training budget: where more compute takes each method (Table II's protocol).

    python -m benchmarks.pusht_budget [--methods rmfp-v rfmp] [--epochs 5 20 30 60] [--seeds 0] [--jobs 2]
                                      [--recipe paper] [--out runs/pusht_budget] [--results results]

Trains each method at each budget (epochs of the training windows, each run with its own warm-up and cosine decay;
a run shorter than four warm-ups, 2000 steps at train.py's 500, warms up over a quarter of its steps; train.py,
seeded, once per --seeds, resumable, on the human
demonstrations where benchmarks/pusht_table.py finds them), evaluates each run on the 50 evaluation episodes at
NFE 1, 2, 5 and 10, prints coverage against training steps with the wall times, and draws coverage at NFE 1 and
10 against steps, the paper's Table II values beside, to budget.png. A budget
equal to the one of the Table II runs in --table reuses those runs (same folder, same evaluation), so the
curve's last point is Table II's entry. Writes budget.json and budget.png to the output folder, and the result
file pusht_budget.json to --results (benchmarks/results.py; the figure to docs/figures/pusht_budget.png, or beside
the result file when --results is another folder); options after -- go to train.py. --recipe NAME trains the RMF
methods under a recipe beyond the paper (recipes.py) into pusht_budget_NAME.json and budget_NAME.json
(benchmarks/runs.py's Recipe: a method it leaves at the paper's recipe is the paper curve's run).
"""
import dataclasses
import os
import statistics
import time

import cli
from benchmarks.pusht_table import HUMAN_DATA, NFES, PAPER, ROOT
from benchmarks import results as result_files, runs as run_files
from benchmarks.runs import train_and_eval
from envs import pusht
from policy import PAPER_NAMES


@dataclasses.dataclass
class Args:
    out: str = "runs/pusht_budget"
    """folder of the runs, budget.json and budget.png"""
    methods: tuple[str, ...] = ("rmfp-v", "rfmp")
    """methods to train at each budget"""
    epochs: tuple[int, ...] = (5, 20, 30, 60)
    """the budgets, in epochs of the training windows"""
    table: str = "runs/pusht_table"
    """the Table II folder whose runs are reused at its own budget (table.json's epochs)"""
    data: str = ""
    """demonstrations ('': the human ones if present, else the expert's, as benchmarks.pusht_table)"""
    seeds: tuple[int, ...] = (0,)
    """training seeds: one run per seed, method and budget; each point is the mean over seeds"""
    episodes: int = 50
    """evaluation episodes per NFE"""
    jobs: int = 2
    """parallel training processes"""
    results: str = run_files.DEFAULT_RESULTS
    """folder of the result file pusht_budget.json (benchmarks/results.py)"""
    recipe: str = "paper"
    """training recipe of the RMF methods (recipes.RECIPES); another than paper writes pusht_budget_<recipe>.json"""


def draw(results, path, episodes=50, recipe="paper"):
    """Coverage at NFE 1 and at NFE 10 against training steps, one line per method, the paper's entry dashed."""
    run_files.draw_budget(path, {PAPER_NAMES.get(m, m): runs for m, runs in results.items()}, "coverage",
                          {PAPER_NAMES.get(m, m): PAPER[m] for m in results if m in PAPER}, "coverage score (%)",
                          f"Spherical Push-T, {episodes} episodes per point"
                          + ("" if recipe == "paper" else f", RMF under --recipe {recipe}")
                          + "; dashed: the paper's Table II")


def record(args, argv, data, results, per_seed_of, scores, example, load, figure):
    """results/pusht_budget.json: a row per method, budget and NFE ("RMF-v 720 steps"), the coverage (mean over
    seeds); the paper's Table II values (at its full budget) in paper_full_budget and a note."""
    rows = []
    for method, runs in results.items():
        name = PAPER_NAMES.get(method, method)
        distinct = len({r["steps"] for r in runs}) == len(runs)  # else (--max-steps) the epochs tell them apart
        for r in runs:
            epochs = f"{r['epochs']} epoch{'s' * (r['epochs'] != 1)}"
            label = f"{name} {r['steps']} steps" if distinct else f"{name} {epochs}, {r['steps']} steps"
            for i, nfe in enumerate(NFES):
                rows.append({**run_files.seeded_row(label, nfe,
                                                    coverage=[c[i] for c in per_seed_of[method, r["epochs"]]]),
                             "steps": r["steps"], "epochs": r["epochs"]})
    full = {PAPER_NAMES.get(m, m): PAPER[m] for m in args.methods if m in PAPER}
    recipe = run_files.Recipe(args.recipe)
    notes = run_files.full_budget_note("Table II", NFES, full) + recipe.notes(args.methods, args.epochs, PAPER_NAMES)
    budget = run_files.budget_of(scores, data=data, per="") + run_files.OWN_SCHEDULE
    return run_files.record(
        recipe.result("pusht_budget"), "pusht_budget", argv, example, load, args.results, rows=rows,
        episodes=args.episodes,
        metrics=[result_files.Metric("coverage", "coverage %", ".1f")], seeds=args.seeds, budget=budget,
        code=["envs/pusht.py", *([] if data.endswith(".zarr") else ["envs/experts/pusht.py"]),  # the expert's data
              "benchmarks/pusht_table.py", *recipe.code()], figure=figure, notes=notes,
        extra={"paper_full_budget": full})


def main(argv=None):
    argv, args, extra = run_files.parse(Args, argv, __doc__)
    data = args.data or (HUMAN_DATA if (ROOT / HUMAN_DATA).exists() else pusht.DEFAULT_DATA)
    out, recipe = ROOT / args.out, run_files.Recipe(args.recipe)
    jobs = {}
    for method in args.methods:
        for epochs in args.epochs:
            for seed in args.seeds:
                name, train, run_epochs = recipe.run(method, method, ["--task", "pusht", "--method", method, "--data",
                                                                      data, "--seed", seed, *extra], epochs)
                folder = run_files.shared_folder(out, name, epochs, seed, table=ROOT / args.table)
                jobs[(method, epochs, seed)] = (folder, train, run_files.eval_options(NFES, args.episodes), run_epochs)
    order = sorted(jobs, key=lambda job: -job[1])  # the longest runs first
    several = len(args.seeds) > 1
    with result_files.LoadSampler() as load:
        start = time.time()
        done = run_files.run_jobs(train_and_eval, {job: jobs[job] for job in order}, args.jobs, start=start,
                                  name=lambda job: f"{job[0]} at {job[1]} epochs"
                                  + (f", seed {job[2]}," if several else ""))
        results, per_seed_of = {}, {}
        for m in args.methods:
            results[m] = []
            for e in sorted(args.epochs):
                per_seed = per_seed_of[m, e] = [[r["coverage"] for r in done[(m, e, s)][0]["results"]]
                                                for s in args.seeds]
                first = done[(m, e, args.seeds[0])]
                results[m].append({"epochs": e, "steps": first[0]["step"], "train_s": first[1].get("train_s"),
                                   "coverage": [statistics.fmean(c) for c in zip(*per_seed)],
                                   **({"coverage_seeds": per_seed} if several else {})})
        lines = [f"Spherical Push-T against the training budget, trained on {data}, "
                 f"{run_files.seeds_text(args.seeds)}, coverage (%) over {args.episodes} episodes "
                 f"({time.time() - start:.0f} s; load average {os.getloadavg()[0]:.1f})",
                 "Method    epochs  steps  train s " + "".join(f"| NFE {n:<3}" for n in NFES)]
        for method, runs in results.items():
            for r in runs:
                train = "kept" if r["train_s"] is None else f"{r['train_s']:.0f}"
                lines.append(f"{PAPER_NAMES.get(method, method):<10}{r['epochs']:>6} {r['steps']:>6} {train:>8} "
                             + "".join(f"| {c:<7.1f}" for c in r["coverage"]))
            if method in PAPER:
                lines.append(f"{'  paper':<10}{'':>6} {'':>6} {'':>8} "
                             + "".join(f"| {c:<7.1f}" for c in PAPER[method]))
        print("\n".join(lines))
        summary = {"data": data, **run_files.seed_keys(args.seeds), "episodes": args.episodes, "nfe": NFES,
                   "results": results, "paper": PAPER}
        figure = run_files.write_summary(
            out / f"budget{recipe.suffix()}.json", summary, out / f"budget{recipe.suffix()}.png",
            lambda path: draw(results, path, args.episodes, args.recipe), recipe.result("pusht_budget"), args.results)
    example = run_files.example_commands(*jobs[order[0]])
    path = record(args, argv, data, results, per_seed_of, [done[job][0] for job in order], example, load, figure)
    print(f"written: {path}")


if __name__ == "__main__":
    cli.run(main)
