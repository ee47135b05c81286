"""The training recipes beyond the paper (recipes.py) screened on spherical LASA at equal compute.

    python -m benchmarks.lasa_recipes [--shapes WShape L-multimodal ...] [--seeds 0 1] [--heads rmfp-v rmfp-x1]
        [--arms paper ema-target legs4 adaptive skip ...] [--jobs 2] [--out runs/lasa_recipes]

An arm is a recipe of recipes.RECIPES, `skip` (the paper's recipe with --velocity-skip, RMF-v only), or several
joined by "+" (ema-target+skip). Every arm is trained on each character with each seed and head at the compute of
the paper's recipe at LASA's default epochs: the epochs are divided by the arm's step cost (recipes.step_cost: a
step of legs4 evaluates the network 10 units where the paper's evaluates 8; benchmarks/train_step.py measures the
ratios), then scored by eval.py at NFE 1, 2, 5 and 10. The arm `paper` is Table I's configuration (the same
runs, by the same commands). Prints and records, per head, arm and NFE, the median over characters of each run's
median DTW and Jerk, the mean over seeds with their standard deviation, into results/lasa_recipes.json.
"""
import concurrent.futures
import dataclasses
import os
import pathlib
import statistics
import sys

import cli
import recipes
from envs.lasa import EPOCHS
from policy import PAPER_NAMES
from benchmarks import results, runs as run_files
from benchmarks.runs import train_and_eval

NFES = (1, 2, 5, 10)


@dataclasses.dataclass
class Args:
    out: str = "runs/lasa_recipes"
    """folder of the runs"""
    shapes: tuple[str, ...] = ("WShape", "L-multimodal", "Angle", "Sshape")
    """LASA characters (the multimodal one among them)"""
    seeds: tuple[int, ...] = (0, 1)
    """training seeds"""
    heads: tuple[str, ...] = ("rmfp-v", "rmfp-x1")
    """RMF heads"""
    arms: tuple[str, ...] = ("paper", "ema-target", "legs4", "adaptive", "skip")
    """recipes (recipes.RECIPES), skip or skip-gaussian (--velocity-skip and its law), or several joined by + (the
    skips apply to rmfp-v only)"""
    jobs: int = 0
    """parallel runs (0: one per CPU core)"""
    results: str = run_files.DEFAULT_RESULTS
    """folder of the result file lasa_recipes.json"""


def arm_options(arm, head):
    """(train.py options, step cost) of an arm on a head; None where the arm does not apply to the head."""
    parts, options, recipe = arm.split("+"), [], recipes.RECIPES["paper"]
    for part in parts:
        if part in ("skip", "skip-gaussian"):
            if head != "rmfp-v":
                return None
            options += ["--velocity-skip", *(["--velocity-skip-law", "gaussian"] if part == "skip-gaussian" else [])]
        elif part in recipes.RECIPES:
            recipe = _merged(recipe, recipes.RECIPES[part])
        else:
            raise ValueError(f"--arms: unknown arm part {part!r}; choose among {', '.join(recipes.RECIPES)}, skip")
    if not recipes.is_paper(recipe):
        options += ["--recipe", recipe.name]
    return options, recipes.step_cost(recipe)


def _merged(a, b):
    """The recipe with every field that b changes from the paper's, over a (a combination must be registered)."""
    if recipes.is_paper(a):
        return b
    fields = {f.name: getattr(b, f.name) for f in dataclasses.fields(b)
              if f.name != "name" and getattr(b, f.name) != getattr(recipes.Recipe(), f.name)}
    wanted = dataclasses.replace(a, **fields)
    for recipe in recipes.RECIPES.values():
        if dataclasses.replace(recipe, name=wanted.name) == wanted:
            return recipe
    raise ValueError(f"--arms: no recipe of recipes.RECIPES combines {a.name} and {b.name}; add it there")


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    args = cli.parse(Args, argv, description=__doc__)
    grid = [(head, arm, shape, seed) for head in args.heads for arm in args.arms for shape in args.shapes
            for seed in args.seeds if arm_options(arm, head) is not None]
    out = pathlib.Path(args.out)

    def run(head, arm, shape, seed):
        options, cost = arm_options(arm, head)
        epochs = round(EPOCHS / cost)
        folder = out / f"{shape}-{head}-{arm}-seed{seed}"
        scores, times = train_and_eval(folder, ["--task", "lasa", "--method", head, "--data", shape, *options,
                                                "--seed", seed], ["--nfe", *NFES], epochs)
        return scores, times, epochs

    with results.LoadSampler() as load, concurrent.futures.ThreadPoolExecutor(args.jobs or os.cpu_count()) as pool:
        done = dict(zip(grid, pool.map(lambda g: run(*g), grid)))

    rows = []
    for head in args.heads:
        for arm in args.arms:
            keys = [g for g in grid if g[:2] == (head, arm)]
            if not keys:
                continue
            for nfe in NFES:
                row = {"method": f"{PAPER_NAMES[head]} {arm}", "nfe": nfe, "epochs": done[keys[0]][2]}
                for metric in ("dtw", "jerk"):
                    per_seed = [statistics.median(next(r[metric] for r in done[(head, arm, shape, seed)][0]["results"]
                                                       if r["nfe"] == nfe) for shape in args.shapes)
                                for seed in args.seeds]
                    row[metric], row[f"{metric}_seeds"] = statistics.fmean(per_seed), per_seed
                rows.append(row)
                print(f"{row['method']:<28} NFE {nfe:>2}: DTW {row['dtw']:.4f}  Jerk {row['jerk']:.1f}")
    train_s = sum(done[g][1].get("train_s", 0.0) for g in grid)
    results.record(
        "lasa_recipes", rows=rows, metrics=[results.Metric("dtw", "DTW", ".4f"), results.Metric("jerk", "Jerk", ".0f")],
        commands=[run_files.command_line("lasa_recipes", argv)], seeds=args.seeds,
        budget=f"the paper recipe's compute at {EPOCHS} epochs (2100 steps of batch 64): epochs / step cost per arm; "
               f"characters {', '.join(args.shapes)}", code=["recipes.py", "envs/lasa.py", "benchmarks/lasa_recipes.py"],
        timing=load.summary(), extra={"train_s": train_s},
        notes=["Each value is the median over the characters of each run's median over the seven starts, then the mean "
               "over the seeds (± their standard deviation); {train_s:.0f} s of training in all."])


if __name__ == "__main__":
    main()
