"""Tables IV and V of the paper: Robomimic Tool Hang (IV) and Transport (V), success rate (%) at NFE 1, 2, 5 and 10;
and the same table on Lift and Can, which the paper does not report, as the check that the pipeline can learn.

    python -m benchmarks.robomimic_table --task transport|toolhang|lift|can [--episodes 50] [--demos N] [--jobs N]
        [--seeds 0] [--nfe 1 2 5 10] [--recipe paper] [--out runs/<task>_table] [--results results]
        [-- extra train.py options]

Records the scripted expert's demonstrations if the dataset file is missing (python -m envs.experts.robomimic; --data
takes robomimic's own hdf5 instead), trains dp, rfmp, rmfp-v and rmfp-x1 on them with train.py (seeded; finished
runs are kept, unfinished ones resume), evaluates every run with eval.py on the evaluation episodes (seeds
100000 + i, the task's horizon: 400 steps on Lift and Can, 700 on the others) and prints the table beside the paper's numbers, with the expert's success rate on its
own recording as the ceiling. State observations (the paper's Transport row is from cameras and state; see
RESULTS.md). Below the table, the share of episodes that reached each stage of the task (envs/robomimic.py STAGES). Runs
go to --jobs parallel processes of one torch thread each; --seeds trains every method once per seed, and the table
gives the mean over them. Writes table.json to the output folder, and the result file (benchmarks/results.py:
table4_toolhang.json, table5_transport.json, lift.json or can.json) to --results. --nfe scores fewer NFEs (Tool
Hang's 700-step episodes at NFE 1 and 10 only, say); --recipe NAME trains the RMF methods under a recipe beyond the
paper (recipes.py) into <result>_NAME.json and table_NAME.json (benchmarks/runs.py's Recipe: a method it leaves at
the paper's recipe is the paper table's run).
"""
import dataclasses
import json
import math
import pathlib
import statistics
import time

import h5py

ROOT = pathlib.Path(__file__).resolve().parent.parent

import cli
from envs import robomimic
from policy import PAPER_NAMES
from benchmarks import results as result_files, runs as run_files
from benchmarks.runs import train_and_eval

NFES = (1, 2, 5, 10)
PAPER = {  # success rate (%) at NFE 1, 2, 5, 10
    "toolhang": {"dp": [0.0, 46.0, 64.0, 74.0], "rfmp": [60.0, 60.0, 60.0, 64.0],
                 "rmfp-v": [64.0, 76.0, 72.0, 74.0], "rmfp-x1": [48.0, 52.0, 60.0, 74.0]},  # Table IV
    "transport": {"dp": [0.0, 82.0, 96.0, 82.0], "rfmp": [94.0, 86.0, 88.0, 86.0],
                  "rmfp-v": [90.0, 92.0, 92.0, 92.0], "rmfp-x1": [94.0, 90.0, 92.0, 90.0]},  # Table V
}
TABLE_NAME = {"toolhang": "Table IV, Robomimic Tool Hang", "transport": "Table V, Robomimic Transport"}
RESULT_NAME = {"toolhang": "table4_toolhang", "transport": "table5_transport"}  # the others: the task's name
EXPERT_CODE = ["envs/experts/robomimic.py", "envs/experts/robomimic_pick.py", "envs/experts/robomimic_scripts.py"]


@dataclasses.dataclass
class Args:
    task: str = "transport"
    """transport (Table V), toolhang (Table IV), lift or can"""
    out: str = ""
    """folder of the runs and table.json; default runs/<task>_table"""
    methods: tuple[str, ...] = ("dp", "rfmp", "rmfp-v", "rmfp-x1")
    """methods to train and compare"""
    data: str = ""
    """demonstrations, robomimic hdf5; default data/<task>_expert.hdf5, recorded by the expert if missing"""
    demos: int = 0
    """expert episodes to record when the dataset file is missing (0: the expert's default, envs.experts.robomimic)"""
    seeds: tuple[int, ...] = (0,)
    """training seeds: one run per seed and method; the table gives the mean over seeds"""
    epochs: int = 0
    """epochs per run (0: the task's default)"""
    episodes: int = 50
    """evaluation episodes per NFE (the protocol's 50)"""
    horizon: int = 0
    """steps per evaluation episode (0: the task's horizon); shorter for quick looks only"""
    jobs: int = 1
    """parallel train-and-evaluate processes"""
    results: str = run_files.DEFAULT_RESULTS
    """folder of the result file (benchmarks/results.py)"""
    nfe: tuple[int, ...] = NFES
    """the NFEs each run is scored at"""
    recipe: str = "paper"
    """training recipe of the RMF methods (recipes.RECIPES); another than paper writes <result>_<recipe>.json"""


def check_task(task):
    if task not in robomimic.ROBOSUITE:
        raise SystemExit(f"--task must be one of {', '.join(robomimic.ROBOSUITE)}, got {task!r}")


def task_paths(args, kind):
    """A Robomimic script's task, checked, and its (demonstrations, output folder): --data or the task's default
    recording, --out or runs/<task>_<kind>."""
    check_task(args.task)
    return ROOT / (args.data or robomimic.default_data(args.task)), ROOT / (args.out or f"runs/{args.task}_{kind}")


def expert_ceiling(data):
    """The expert's success rate (%) on its own recording, from the dataset's attributes (None for other files)."""
    with h5py.File(data, "r") as h5:
        attrs = h5["data"].attrs
        if "expert_episodes" not in attrs:
            return None
        return 100.0 * int(attrs["expert_successes"]) / int(attrs["expert_episodes"])


def paper_value(task, method, nfe):
    """The paper's success rate of `method` at `nfe` (nan where it reports none)."""
    values = PAPER.get(task, {}).get(method)
    return values[NFES.index(nfe)] if values and nfe in NFES else float("nan")


def format_table(task, table, ceiling, nfes=NFES):
    cell = "| {:>5} {:<7}"
    lines = ["Method    " + "".join(f"| NFE {n:<10}" for n in nfes),
             "          " + "".join(cell.format("ours", "(paper)") for _ in nfes)]
    for method, row in table.items():
        paper = [paper_value(task, method, n) for n in nfes]
        lines.append(f"{PAPER_NAMES.get(method, method):<10}" + "".join(
            cell.format(f"{c:.1f}", f"({p:.1f})" if p == p else "") for c, p in zip(row, paper)))  # nan: no paper value
    if ceiling is not None:
        lines.append(f"{'Expert':<10}" + "".join(cell.format(f"{ceiling:.1f}", "") for _ in nfes))
    return "\n".join(lines)


def format_stages(table_stages, nfes=NFES):
    """Per method and stage, the share (%) of episodes that reached it at each NFE (runs evaluated before stages
    were recorded have none)."""
    lines = [f"  {PAPER_NAMES.get(m, m):<8} {name + ':':<22}" + " ".join(f"{v:5.1f}" for v in row)
             for m, stages in table_stages.items() for name, row in stages.items()]
    head = "Stages reached (% of episodes) at NFE " + ", ".join(map(str, nfes)) + ":"
    return "\n".join([head, *lines]) if lines else ""


def record(args, argv, data, runs, ceiling, example, load):
    """results/<table>.json: a row per method and NFE, the success rate and the share of episodes that reached each
    of the task's stages (means over seeds)."""
    rows, paper, stage_names = [], [], {}
    for method in args.methods:
        name = PAPER_NAMES.get(method, method)
        for i, nfe in enumerate(args.nfe):
            evaluations = [runs[method, seed]["results"][i] for seed in args.seeds]
            stages = {run_files.key_of(stage): [e.get("stages", {}).get(stage) for e in evaluations]
                      for stage in evaluations[0].get("stages", {})}
            stage_names.update({run_files.key_of(stage): stage for stage in evaluations[0].get("stages", {})})
            rows.append(run_files.seeded_row(name, nfe, success=[e["success"] for e in evaluations], **stages))
            value = paper_value(args.task, method, nfe)
            if not math.isnan(value):
                paper.append({"method": name, "nfe": nfe, "success": value})
    metrics = [result_files.Metric("success", "success %", ".1f"),
               *(result_files.Metric(key, f"{stage} %", ".1f") for key, stage in stage_names.items())]
    horizon = args.horizon or robomimic.ROBOSUITE[args.task]["horizon"]
    budget = (run_files.budget_of([runs[key] for key in runs], data=data)
              + f"; state observations; evaluation episodes of at most {horizon} steps")
    notes = (["The scripted expert succeeded in {expert_success:.0f}% of its recording's episodes."]
             if ceiling is not None else [])
    recipe, name = run_files.Recipe(args.recipe), RESULT_NAME.get(args.task, args.task)
    notes += recipe.notes(args.methods, args.epochs or robomimic.EPOCHS, PAPER_NAMES, name, args.results)
    return run_files.record(
        recipe.result(name), "robomimic_table", argv, example, load, args.results, rows=rows,
        paper=paper, metrics=metrics, episodes=args.episodes, seeds=args.seeds, budget=budget,
        code=["envs/robomimic.py", *(EXPERT_CODE if ceiling is not None else []), *recipe.code()], notes=notes,
        extra={"task": args.task, "expert_success": ceiling, "horizon": horizon})


def main(argv=None):
    argv, args, extra = run_files.parse(Args, argv, __doc__)
    data, out = task_paths(args, "table")
    epochs, recipe = args.epochs or robomimic.EPOCHS, run_files.Recipe(args.recipe)
    order = [(m, seed) for seed in args.seeds
             for m in sorted(args.methods, key=lambda m: not m.startswith("rmfp"))]  # the slowest runs first
    several = len(args.seeds) > 1

    def options(m, seed):
        name, train, run_epochs = recipe.run(m, m, ["--task", args.task, "--method", m, "--data", data, "--seed",
                                                    seed, *extra], epochs)
        return (out / f"{name}-seed{seed}", train, run_files.eval_options(args.nfe, args.episodes, args.horizon),
                run_epochs)

    def named(m, seed):  # table.json's times: a method's run by its name, its other seeds' by name and seed
        return m if seed == args.seeds[0] else f"{m}-seed{seed}"

    with result_files.LoadSampler() as load:
        start = time.time()
        if not data.exists():
            from envs.experts.robomimic import generate
            generate(args.task, data, episodes=args.demos or None)
        runs = run_files.run_jobs(train_and_eval, {job: options(*job) for job in order}, args.jobs, start=start,
                                  name=lambda job: named(*job))
        runs, times = {job: r[0] for job, r in runs.items()}, {named(*job): r[1] for job, r in runs.items()}
        per_seed = {m: [[r["success"] for r in runs[m, s]["results"]] for s in args.seeds] for m in args.methods}
        table = {m: [statistics.fmean(c) for c in zip(*per_seed[m])] for m in args.methods}
        stages = {m: {name: [statistics.fmean(runs[m, s]["results"][i]["stages"][name] for s in args.seeds)
                             for i in range(len(args.nfe))]
                      for name in runs[m, args.seeds[0]]["results"][0]["stages"]}
                  for m in args.methods if all("stages" in runs[m, s]["results"][0] for s in args.seeds)}
        ceiling = expert_ceiling(data)
        steps = {m: runs[m, args.seeds[0]]["step"] for m in args.methods}
        horizon = args.horizon or robomimic.ROBOSUITE[args.task]["horizon"]
        budgets = ", ".join(f"{PAPER_NAMES.get(m, m)} {s} steps" for m, s in steps.items())
        print(f"\n{TABLE_NAME.get(args.task, args.task.capitalize())}, state observations, success rate (%) over "
              f"{args.episodes} episodes of at most {horizon} steps, {epochs} epochs per run ({budgets}), "
              f"{run_files.seeds_text(args.seeds)} "
              f"({time.time() - start:.0f} s); ours, paper's in brackets"
              + ("; the expert on its recording:" if ceiling is not None else ":") + "\n"
              + format_table(args.task, table, ceiling, args.nfe))
        if stages:
            print(format_stages(stages, args.nfe))
        run_files.print_times([(PAPER_NAMES.get(m, m) + (f" seed {seed}" if several else ""), times[named(m, seed)])
                               for m, seed in order])
        summary = out / f"table{recipe.suffix()}.json"
        summary.write_text(json.dumps({"task": args.task, "epochs": epochs,
                                       **run_files.seed_keys(args.seeds, table_seeds=per_seed),
                                       "episodes": args.episodes, "horizon": horizon, "nfe": args.nfe,
                                       "table": table, "stages": stages, "paper": PAPER.get(args.task),
                                       "expert": ceiling, "steps": steps, "times": times}, indent=2))
        print(f"written: {summary}")
    example = run_files.example_commands(*options(*order[0]))
    path = record(args, argv, data, runs, ceiling, example, load)
    print(f"written: {path}")


if __name__ == "__main__":
    cli.run(main)
