"""Tables IV and V of the paper: Robomimic Tool Hang (IV) and Transport (V), success rate (%) at NFE 1, 2, 5 and 10;
and the same table on Lift and Can, which the paper does not report, as the check that the pipeline can learn.

    python -m benchmarks.robomimic_table --task transport|toolhang|lift|can [--episodes 50] [--demos N] [--jobs N]
        [--out runs/<task>_table] [-- extra train.py options]

Records the scripted expert's demonstrations if the dataset file is missing (python -m envs.experts.robomimic; --data
takes robomimic's own hdf5 instead), trains dp, rfmp, rmfp-v and rmfp-x1 on them with train.py (seeded; finished
runs are kept, unfinished ones resume), evaluates every run with eval.py on the evaluation episodes (seeds
100000 + i, the task's horizon: 400 steps on Lift and Can, 700 on the others) and prints the table beside the paper's numbers, with the expert's success rate on its
own recording as the ceiling. State observations (the paper's Transport row is from cameras and state; see
RESULTS.md). Below the table, the share of episodes that reached each stage of the task (envs/robomimic.py STAGES). Runs
go to --jobs parallel processes of one torch thread each. Writes table.json to the output folder.
"""
import concurrent.futures
import dataclasses
import json
import pathlib
import sys
import time

import h5py

ROOT = pathlib.Path(__file__).resolve().parent.parent

import cli
from envs import robomimic
from policy import PAPER_NAMES
from benchmarks.runs import train_and_eval

NFES = (1, 2, 5, 10)
PAPER = {  # success rate (%) at NFE 1, 2, 5, 10
    "toolhang": {"dp": [0.0, 46.0, 64.0, 74.0], "rfmp": [60.0, 60.0, 60.0, 64.0],
                 "rmfp-v": [64.0, 76.0, 72.0, 74.0], "rmfp-x1": [48.0, 52.0, 60.0, 74.0]},  # Table IV
    "transport": {"dp": [0.0, 82.0, 96.0, 82.0], "rfmp": [94.0, 86.0, 88.0, 86.0],
                  "rmfp-v": [90.0, 92.0, 92.0, 92.0], "rmfp-x1": [94.0, 90.0, 92.0, 90.0]},  # Table V
}
TABLE_NAME = {"toolhang": "Table IV, Robomimic Tool Hang", "transport": "Table V, Robomimic Transport"}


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
    seed: int = 0
    """seed of every run"""
    epochs: int = 0
    """epochs per run (0: the task's default)"""
    episodes: int = 50
    """evaluation episodes per NFE (the protocol's 50)"""
    horizon: int = 0
    """steps per evaluation episode (0: the task's horizon); shorter for quick looks only"""
    jobs: int = 1
    """parallel train-and-evaluate processes"""


def expert_ceiling(data):
    """The expert's success rate (%) on its own recording, from the dataset's attributes (None for other files)."""
    with h5py.File(data, "r") as h5:
        attrs = h5["data"].attrs
        if "expert_episodes" not in attrs:
            return None
        return 100.0 * int(attrs["expert_successes"]) / int(attrs["expert_episodes"])


def format_table(task, table, ceiling):
    cell = "| {:>5} {:<7}"
    lines = ["Method    " + "".join(f"| NFE {n:<10}" for n in NFES),
             "          " + "".join(cell.format("ours", "(paper)") for _ in NFES)]
    for method, row in table.items():
        paper = PAPER.get(task, {}).get(method, [float("nan")] * len(NFES))
        lines.append(f"{PAPER_NAMES.get(method, method):<10}" + "".join(
            cell.format(f"{c:.1f}", f"({p:.1f})" if p == p else "") for c, p in zip(row, paper)))  # nan: no paper value
    if ceiling is not None:
        lines.append(f"{'Expert':<10}" + "".join(cell.format(f"{ceiling:.1f}", "") for _ in NFES))
    return "\n".join(lines)


def format_stages(table_stages):
    """Per method and stage, the share (%) of episodes that reached it at NFE 1, 2, 5, 10 (runs evaluated before
    stages were recorded have none)."""
    lines = [f"  {PAPER_NAMES.get(m, m):<8} {name + ':':<22}" + " ".join(f"{v:5.1f}" for v in row)
             for m, stages in table_stages.items() for name, row in stages.items()]
    return "\n".join(["Stages reached (% of episodes) at NFE " + ", ".join(map(str, NFES)) + ":", *lines]) if lines else ""


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    split = argv.index("--") if "--" in argv else len(argv)
    args, extra = cli.parse(Args, argv[:split], description=__doc__), argv[split + 1:]
    if args.task not in robomimic.ROBOSUITE:
        raise SystemExit(f"--task must be one of {', '.join(robomimic.ROBOSUITE)}, got {args.task!r}")
    epochs = args.epochs or robomimic.EPOCHS
    data = ROOT / (args.data or robomimic.default_data(args.task))
    start = time.time()
    if not data.exists():
        from envs.experts.robomimic import generate
        generate(args.task, data, episodes=args.demos or None)
    out = ROOT / (args.out or f"runs/{args.task}_table")
    order = sorted(args.methods, key=lambda m: not m.startswith("rmfp"))  # the slowest runs first
    runs, times = {}, {}
    with concurrent.futures.ThreadPoolExecutor(args.jobs) as pool:
        futures = {pool.submit(train_and_eval, out / f"{m}-seed{args.seed}",
                               ["--task", args.task, "--method", m, "--data", data, "--seed", args.seed, *extra],
                               ["--nfe", *NFES, "--episodes", args.episodes,
                                *(["--horizon", args.horizon] if args.horizon else [])], epochs): m
                   for m in order}
        for i, future in enumerate(concurrent.futures.as_completed(futures), 1):
            method = futures[future]
            runs[method], times[method] = future.result()
            print(f"[{i}/{len(order)}] {method} done ({time.time() - start:.0f} s)", flush=True)
    table = {m: [r["success"] for r in runs[m]["results"]] for m in args.methods}
    stages = {m: {name: [r["stages"][name] for r in runs[m]["results"]] for name in runs[m]["results"][0]["stages"]}
              for m in args.methods if "stages" in runs[m]["results"][0]}
    ceiling = expert_ceiling(data)
    steps = {m: runs[m]["step"] for m in args.methods}
    horizon = args.horizon or robomimic.ROBOSUITE[args.task]["horizon"]
    budgets = ", ".join(f"{PAPER_NAMES.get(m, m)} {s} steps" for m, s in steps.items())
    print(f"\n{TABLE_NAME.get(args.task, args.task.capitalize())}, state observations, success rate (%) over {args.episodes} episodes of at most "
          f"{horizon} steps, {epochs} epochs per run ({budgets}), seed {args.seed} ({time.time() - start:.0f} s); "
          "ours, paper's in brackets" + ("; the expert on its recording:" if ceiling is not None else ":") + "\n"
          + format_table(args.task, table, ceiling))
    if stages:
        print(format_stages(stages))
    for m in args.methods:
        if times[m]:
            print(f"  {PAPER_NAMES.get(m, m)}: train {times[m]['train_s']:.0f} s, eval {times[m]['eval_s']:.0f} s")
    (out / "table.json").write_text(json.dumps({"task": args.task, "epochs": epochs, "seed": args.seed,
                                                "episodes": args.episodes, "horizon": horizon, "nfe": NFES,
                                                "table": table, "stages": stages, "paper": PAPER.get(args.task), "expert": ceiling,
                                                "steps": steps, "times": times}, indent=2))
    print(f"written: {out / 'table.json'}")


if __name__ == "__main__":
    cli.run(main)
