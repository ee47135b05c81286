"""Budget curves on Robomimic Tool Hang and Transport: success and the stages reached at NFE 1 and 10 against the
training steps, for RMF-v and RFM, beside the paper's values (its Tables IV and V, at its full budget).

    python -m benchmarks.robomimic_budget --task toolhang|transport [--epochs 3 9 27] [--episodes 10] [--jobs 2]
        [--methods rmfp-v rfmp] [--largest rmfp-x1] [--nfe 1 10] [--seeds 0] [--out runs/<task>_budget]
        [--results results] [-- extra train.py options]

Each (method, epochs, seed) is one run of train.py on the task's default demonstrations (recorded by the scripted
expert on first use, envs/experts/robomimic.py), with its own warm-up and cosine schedule run to the end (a run
shorter than four warm-ups, 2000 steps at train.py's 500, warms up over a quarter of its steps), then eval.py on the
evaluation episodes (seeds 100000 + i, 700 steps); a --largest method is trained at the largest budget only, one
point beside the curves; finished runs are kept and unfinished ones resume
(benchmarks/runs.py). Each point is the mean over --seeds. Prints the table, writes budget.json and budget.png
(success and stages against steps, the paper's values as dashed lines) to the output folder, and the result file
<task>_budget.json to --results (benchmarks/results.py; the figure to docs/figures/<task>_budget.png, or beside the
result file when --results is another folder).
"""
import dataclasses
import statistics
import time

import cli
from policy import PAPER_NAMES
from benchmarks import results as result_files, runs as run_files
from benchmarks.robomimic_table import EXPERT_CODE, NFES, PAPER, expert_ceiling, task_paths
from benchmarks.runs import train_and_eval


@dataclasses.dataclass
class Args:
    task: str = "toolhang"
    """toolhang or transport"""
    methods: tuple[str, ...] = ("rmfp-v", "rfmp")
    """methods to train"""
    epochs: tuple[int, ...] = (3, 9, 27)
    """the budgets: epochs per run, each with its own schedule"""
    largest: tuple[str, ...] = ()
    """methods trained at the largest budget only, a point each beside the curves (e.g. rmfp-x1)"""
    nfe: tuple[int, ...] = (1, 10)
    """network evaluations per chunk at evaluation"""
    episodes: int = 10
    """evaluation episodes per point (the protocol's is 50)"""
    horizon: int = 0
    """steps per evaluation episode (0: the protocol's 700); shorter for tests only"""
    data: str = ""
    """demonstrations, robomimic hdf5; default data/<task>_expert.hdf5, recorded by the expert if missing"""
    seeds: tuple[int, ...] = (0,)
    """training seeds: one run per seed, method and budget; each point is the mean over seeds"""
    jobs: int = 1
    """parallel train-and-evaluate processes"""
    out: str = ""
    """folder of the runs, budget.json and budget.png; default runs/<task>_budget"""
    results: str = run_files.DEFAULT_RESULTS
    """folder of the result file <task>_budget.json (benchmarks/results.py)"""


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


def budgets(args, method):
    """The epochs `method` is trained at, smallest first: all of --epochs, or the largest for a --largest one."""
    return [max(args.epochs)] if method in args.largest and method not in args.methods else sorted(args.epochs)


def every_method(args):
    return list(dict.fromkeys([*args.methods, *args.largest]))


def record(args, argv, data, results, example, load, figure):
    """results/<task>_budget.json: a row per method, budget and NFE ("RMF-v 720 steps"), the success rate and the
    stages' shares (means over seeds); the paper's values (at its full budget) in paper_full_budget and a note."""
    rows, stage_names = [], {}
    for m in every_method(args):
        name = PAPER_NAMES.get(m, m)
        steps = [results[m, e, args.seeds[0]][0]["step"] for e in budgets(args, m)]
        for e, step in zip(budgets(args, m), steps):
            epochs = f"{e} epoch{'s' * (e != 1)}"
            label = f"{name} {step} steps" if len(set(steps)) == len(steps) else f"{name} {epochs}, {step} steps"
            for nfe in args.nfe:
                evaluations = [next(r for r in results[m, e, s][0]["results"] if r["nfe"] == nfe) for s in args.seeds]
                stages = {run_files.key_of(stage): [x["stages"].get(stage) for x in evaluations]
                          for stage in evaluations[0]["stages"]}
                stage_names.update({run_files.key_of(stage): stage for stage in evaluations[0]["stages"]})
                rows.append({**run_files.seeded_row(label, nfe, success=[x["success"] for x in evaluations], **stages),
                             "steps": step, "epochs": e})
    paper = PAPER.get(args.task, {})
    shown = [n for n in args.nfe if n in NFES]
    full = {PAPER_NAMES.get(m, m): [paper[m][NFES.index(n)] for n in shown] for m in every_method(args) if m in paper}
    notes = run_files.full_budget_note("success", shown, full, unit="%")
    budget = (run_files.budget_of([results[key][0] for key in results], data=data, per="") + run_files.OWN_SCHEDULE
              + f"; evaluation episodes of at most {args.horizon or 700} steps")
    ceiling = expert_ceiling(data)
    return run_files.record(
        f"{args.task}_budget", "robomimic_budget", argv, example, load, args.results, rows=rows,
        episodes=args.episodes, seeds=args.seeds, budget=budget,
        metrics=[result_files.Metric("success", "success %", ".1f"),
                 *(result_files.Metric(key, f"{stage} %", ".1f") for key, stage in stage_names.items())],
        code=["envs/robomimic.py", *(EXPERT_CODE if ceiling is not None else []), "benchmarks/robomimic_table.py"],
        figure=figure, notes=notes, extra={"task": args.task, "paper_full_budget": full, "expert_success": ceiling})


def main(argv=None):
    argv, args, extra = run_files.parse(Args, argv, __doc__)
    data, out = task_paths(args, "budget")
    jobs = [(m, e, seed) for e in sorted(args.epochs, reverse=True) for seed in args.seeds
            for m in every_method(args) if e in budgets(args, m)]  # the longest first
    several = len(args.seeds) > 1

    def options(m, e, seed):
        return (run_files.shared_folder(out, m, e, seed),
                ["--task", args.task, "--method", m, "--data", data, "--seed", seed, *extra],
                run_files.eval_options(args.nfe, args.episodes, args.horizon), e)

    with result_files.LoadSampler() as load:
        start = time.time()
        if not data.exists():
            from envs.experts.robomimic import generate
            generate(args.task, data)
        results = run_files.run_jobs(train_and_eval, {job: options(*job) for job in jobs}, args.jobs, start=start,
                                     name=lambda job: job if several else job[:2])
        points = {m: [] for m in every_method(args)}
        for m in every_method(args):
            for e in budgets(args, m):
                by_seed = [{str(r["nfe"]): r for r in results[m, e, s][0]["results"]} for s in args.seeds]
                nfes = list(by_seed[0])
                scores, times = results[m, e, args.seeds[0]]
                point = {"epochs": e, "steps": scores["step"], "train_s": times.get("train_s"),
                         "eval_s": times.get("eval_s"),
                         "success": {n: statistics.fmean(b[n]["success"] for b in by_seed) for n in nfes},
                         "stages": {n: {stage: statistics.fmean(b[n]["stages"][stage] for b in by_seed)
                                        for stage in by_seed[0][n]["stages"]} for n in nfes}}
                if several:
                    point["success_seeds"] = {n: [b[n]["success"] for b in by_seed] for n in nfes}
                points[m].append(point)
        paper = PAPER.get(args.task, {})
        print(f"\n{args.task}: success (%) over {args.episodes} episodes of {args.horizon or 700} steps per point, "
              f"{run_files.seeds_text(args.seeds)} ({time.time() - start:.0f} s); paper's value at its full budget in "
              "brackets")
        for m, rows in points.items():
            name = PAPER_NAMES.get(m, m)
            for r in rows:
                cells = "  ".join(
                    f"NFE {n}: {r['success'][str(n)]:5.1f}"
                    + (f" ({paper[m][NFES.index(n)]:.0f})" if m in paper and n in NFES else "")
                    + "".join(f", {s} {v:.0f}" for s, v in r["stages"][str(n)].items()) for n in args.nfe)
                times = f"train {r['train_s']:.0f} s, eval {r['eval_s']:.0f} s" if r["train_s"] else ""
                print(f"{name:<7} {r['epochs']:>3} epochs {r['steps']:>6} steps | {cells} | {times}")
        summary = {"task": args.task, "episodes": args.episodes, **run_files.seed_keys(args.seeds),
                   "nfe": list(args.nfe), "points": points, "paper": paper}
        figure = run_files.write_summary(out / "budget.json", summary, out / "budget.png",
                                         lambda path: plot(path, args.task, points, paper, args.nfe),
                                         f"{args.task}_budget", args.results)
    example = run_files.example_commands(*options(*jobs[0]))
    path = record(args, argv, data, results, example, load, figure)
    print(f"written: {path}")


if __name__ == "__main__":
    cli.run(main)
