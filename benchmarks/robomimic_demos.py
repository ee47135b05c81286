"""How many demonstrations a Robomimic task needs: one method trained at one budget on each of several demonstration
files, success and the stages reached at NFE 1 and 10.

    python -m benchmarks.robomimic_demos --task toolhang --data data/toolhang_expert_50.hdf5 data/toolhang_expert.hdf5
        [--steps 5000] [--method rmfp-v] [--episodes 20] [--nfe 1 10] [--jobs 2] [--out runs/<task>_demos]
        [--budget-out runs/<task>_budget] [--results results] [-- extra train.py options]

The budget is in training steps, the same for every file: a file of N windows (one per recorded step) has
N // batch steps an epoch, so it is trained for round(steps / that) epochs (at least one), each run with its own
warm-up and cosine decay to the end, then evaluated by eval.py on the evaluation episodes (seeds 100000 + i, 700
steps). A file's run lives in out/<file's stem>/<method>-e<E>-seed<S>; the task's default recording's
(data/<task>_expert.hdf5) lives in the budget curve's folder instead, budget-out/<method>-e<E>-seed<S>
(benchmarks/robomimic_budget.py), so that one run is a point of both. Finished runs are kept and unfinished ones
resume (benchmarks/runs.py). Prints the table and writes the result file <task>_demos.json to --results
(benchmarks/results.py).
"""
import dataclasses
import pathlib
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent

import cli
from envs import robomimic
from policy import PAPER_NAMES
from benchmarks import results as result_files, runs as run_files
from benchmarks.robomimic_table import EXPERT_CODE, check_task, expert_ceiling
from benchmarks.runs import train_and_eval

BATCH = 64  # train.py's default batch


@dataclasses.dataclass
class Args:
    task: str = "toolhang"
    """a Robomimic task: lift, can, toolhang or transport"""
    data: tuple[str, ...] = ()
    """the demonstration files to compare (robomimic hdf5), at least one"""
    steps: int = 5000
    """the training budget of every run, in steps of batch 64 (rounded to whole epochs of each file)"""
    method: str = "rmfp-v"
    """the method to train"""
    seed: int = 0
    """training seed"""
    nfe: tuple[int, ...] = (1, 10)
    """network evaluations per chunk at evaluation"""
    episodes: int = 20
    """evaluation episodes per score (the protocol's is 50)"""
    horizon: int = 0
    """steps per evaluation episode (0: the protocol's 700); shorter for tests only"""
    jobs: int = 1
    """parallel train-and-evaluate processes"""
    out: str = ""
    """folder of the runs; default runs/<task>_demos"""
    budget_out: str = ""
    """the budget curve's folder, where the default recording's run lives; default runs/<task>_budget"""
    results: str = run_files.DEFAULT_RESULTS
    """folder of the result file <task>_demos.json (benchmarks/results.py)"""


def demonstrations(task, path):
    """(episodes, windows) of a demonstration file: its demos and their recorded steps."""
    _, episodes = robomimic.load_hdf5(path, robomimic.state_keys(task))
    return len(episodes), sum(len(e["actions"]) for e in episodes)


def epochs_for(steps, windows, batch=BATCH):
    """Whole epochs of `windows` windows at `batch` nearest to `steps` steps, at least one."""
    per_epoch = windows // batch
    if per_epoch < 1:
        raise ValueError(f"{windows} windows make no batch of {batch}")
    return max(1, round(steps / per_epoch))


def run_folder(args, path, epochs):
    """Where the run on demonstration file `path` at `epochs` lives (see the module docstring)."""
    default = path.resolve() == (ROOT / robomimic.default_data(args.task)).resolve()
    budget = (ROOT / (args.budget_out or f"runs/{args.task}_budget") if default
              else ROOT / (args.out or f"runs/{args.task}_demos") / path.stem)
    return run_files.shared_folder(budget, args.method, epochs, args.seed)


def main(argv=None):
    argv, args, extra = run_files.parse(Args, argv, __doc__)
    check_task(args.task)
    if not args.data:
        raise SystemExit("--data: give at least one demonstration file")
    files = [ROOT / d for d in args.data]
    for path in files:
        if not path.exists():
            raise SystemExit(f"--data: {path} does not exist (record it with python -m envs.experts.robomimic "
                             f"--task {args.task} --episodes N --out {path})")
    batch = int(extra[extra.index("--batch-size") + 1]) if "--batch-size" in extra else BATCH
    sizes = {path: demonstrations(args.task, path) for path in files}
    epochs = {path: epochs_for(args.steps, sizes[path][1], batch) for path in files}

    def options(path):
        return (run_folder(args, path, epochs[path]),
                ["--task", args.task, "--method", args.method, "--data", path, "--seed", args.seed, *extra],
                run_files.eval_options(args.nfe, args.episodes, args.horizon), epochs[path])

    with result_files.LoadSampler() as load:
        start = time.time()
        # the largest file first: its epochs are the longest to load and shuffle, the steps alike
        largest_first = sorted(files, key=lambda p: -sizes[p][1])
        results = run_files.run_jobs(train_and_eval, {p: options(p) for p in largest_first}, args.jobs, start=start,
                                     name=lambda path: path.name)
    name = PAPER_NAMES.get(args.method, args.method)
    print(f"\n{args.task}, {name}: success (%) over {args.episodes} episodes of {args.horizon or 700} steps, "
          f"seed {args.seed} ({time.time() - start:.0f} s)")
    rows, stage_names = [], {}
    for path in files:
        scores, times = results[path]
        demos, windows = sizes[path]
        label = f"{name}, {demos} demonstrations"
        cells = []
        for nfe in args.nfe:
            r = next(r for r in scores["results"] if r["nfe"] == nfe)
            stage_names.update({run_files.key_of(stage): stage for stage in r["stages"]})
            rows.append({"method": label, "nfe": nfe, "success": r["success"],
                         **{run_files.key_of(stage): v for stage, v in r["stages"].items()},
                         "demonstrations": demos, "windows": windows, "epochs": epochs[path], "steps": scores["step"],
                         "data": run_files._shown(path), "expert_success": expert_ceiling(path)})
            cells.append(f"NFE {nfe}: {r['success']:5.1f}" + "".join(f", {s} {v:.0f}" for s, v in r["stages"].items()))
        spent = f"train {times['train_s']:.0f} s, eval {times['eval_s']:.0f} s" if times.get("train_s") else ""
        print(f"{label:<28} {windows:>6} windows {epochs[path]:>3} epochs {scores['step']:>6} steps | "
              + "  ".join(cells) + f" | {spent}")
    budget = (run_files.budget_of([results[p][0] for p in files], per="")
              + f"; about {args.steps} steps on every file (whole epochs of each), one run per file with its own "
              f"warm-up and cosine decay; evaluation episodes of at most {args.horizon or 700} steps; demonstrations "
              + "; ".join(f"{run_files._shown(p)} ({sizes[p][0]} episodes, {sizes[p][1]} windows)" for p in files))
    example = run_files.example_commands(*options(files[0]))
    path = run_files.record(
        f"{args.task}_demos", "robomimic_demos", argv, example, load, args.results, rows=rows, episodes=args.episodes,
        metrics=[result_files.Metric("success", "success %", ".1f"),
                 *(result_files.Metric(key, f"{stage} %", ".1f") for key, stage in stage_names.items()),
                 result_files.Metric("steps", "steps", "d")], seeds=[args.seed], budget=budget,
        code=["envs/robomimic.py", *EXPERT_CODE, "benchmarks/robomimic_table.py"],
        extra={"task": args.task, "method": args.method})
    print(f"written: {path}")


if __name__ == "__main__":
    cli.run(main)
