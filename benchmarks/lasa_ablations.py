"""Two choices the paper's text settles, measured on spherical LASA (Table I's ten characters, quick budget).

    python -m benchmarks.lasa_ablations [--seeds 0 1 2] [--jobs 2] [--out runs/lasa_ablations]

- The pole weight w on the velocity head. Sec. III-B-2 weights the endpoint head only ("velocity prediction
  has no denominator and does not" need w); --weight-velocity applies it to RMF-v too, as this code did
  before. RMF-v is trained both ways on each character with each seed.
- The DDIM grid of the diffusion baselines. Each of --diffusion is trained once per character (the first
  seed) and evaluated on both grids of rdp.py: "trailing" and Diffusion Policy's "leading" (the default).

Every run is train.py at a sixth of the task's epochs with 100 warm-up steps (as lasa_table.py --quick),
then eval.py at NFE 1, 2, 5 and 10; runs are kept and resumed as lasa_table.py's (benchmarks/runs.py).
Prints, per arm and NFE, the median over characters of each run's median DTW and Jerk over starts (for the
pole weight: each seed's, then their mean), and writes ablations.json to --out.
"""
import dataclasses
import json
import time

import numpy as np

import cli
from benchmarks.runs import ROOT, evaluate_again, run_jobs, train_and_eval
from envs.lasa import BENCHMARK, EPOCHS
from policy import PAPER_NAMES

NFES = (1, 2, 5, 10)


@dataclasses.dataclass
class Args:
    out: str = "runs/lasa_ablations"
    """folder of the runs and ablations.json"""
    shapes: tuple[str, ...] = BENCHMARK
    """LASA characters"""
    seeds: tuple[int, ...] = (0, 1, 2)
    """seeds of the pole-weight arms (the DDIM arms use the first)"""
    diffusion: tuple[str, ...] = ("dp", "rdp-eps")
    """diffusion methods evaluated on both DDIM grids"""
    epochs: int | None = None
    """epochs per run (default: a sixth of the task's, as lasa_table.py --quick)"""
    jobs: int | None = None
    """parallel runs of one thread each (default: one per CPU core)"""


def one_run(out, arm, shape, seed, epochs):
    # a diffusion run is trained (and first evaluated) with the trailing grid, then evaluated on the leading one
    method, extra = {"rmfp-v": ("rmfp-v", []), "rmfp-v-weighted": ("rmfp-v", ["--weight-velocity"])}.get(
        arm, (arm, ["--ddim-spacing", "trailing"]))
    folder = out / f"{shape}-{arm}-seed{seed}"
    options = ["--task", "lasa", "--method", method, "--data", shape, "--seed", seed, "--warmup-steps", 100, *extra]
    scores, _ = train_and_eval(folder, options, ["--nfe", *NFES], epochs)
    runs = {(arm, shape, seed): scores}
    if arm not in ("rmfp-v", "rmfp-v-weighted"):
        runs[(f"{arm} leading", shape, seed)] = evaluate_again(folder, "eval_leading", NFES,
                                                               options=["--ddim-spacing", "leading"])[0]
    return runs


def medians(runs, arm, seed):
    """[(median DTW, median Jerk) over characters, per NFE] of one arm and seed."""
    per_shape = [r["results"] for (a, _, s), r in runs.items() if a == arm and s == seed]
    return [(float(np.median([res[i]["dtw"] for res in per_shape])),
             float(np.median([res[i]["jerk"] for res in per_shape]))) for i in range(len(NFES))]


def label(arm):
    names = {"rmfp-v": "RMF-v (paper: no w)", "rmfp-v-weighted": "RMF-v with w"}
    if arm in names:
        return names[arm]
    method, _, grid = arm.partition(" ")
    return f"{PAPER_NAMES.get(method, method)} {grid or 'trailing'}"


def format_rows(rows):
    lines = [f"{'':<26}" + "".join(f"| NFE {n:<12}" for n in NFES), f"{'':<26}" + "| DTW    Jerk    " * len(NFES)]
    for name, row in rows:
        lines.append(f"{name:<26}" + "".join(f"| {d:<6.3f} {j:<7.0f} " for d, j in row))
    return "\n".join(lines)


def main(argv=None):
    args = cli.parse(Args, argv, description=__doc__)
    epochs = args.epochs or max(1, EPOCHS // 6)
    out = ROOT / args.out
    jobs = [(arm, shape, seed) for seed in args.seeds for arm in ("rmfp-v", "rmfp-v-weighted") for shape in args.shapes]
    jobs += [(arm, shape, args.seeds[0]) for arm in args.diffusion for shape in args.shapes]
    start, runs = time.time(), {}
    done = run_jobs(one_run, {job: (out, *job, epochs) for job in jobs}, args.jobs, start=start,
                    name=lambda job: " ".join(map(str, job)))
    for scores in done.values():
        runs.update(scores)
    table = {}
    for arm in ("rmfp-v", "rmfp-v-weighted"):
        per_seed = [medians(runs, arm, seed) for seed in args.seeds]
        table[arm] = {"per_seed": per_seed, "mean": np.mean(per_seed, 0).tolist()}
    for method in args.diffusion:
        for arm in (method, f"{method} leading"):
            table[arm] = {"per_seed": [medians(runs, arm, args.seeds[0])]}
    print(f"\nspherical LASA, {len(args.shapes)} characters, {epochs} epochs per run ({time.time() - start:.0f} s); "
          "median over characters of the median over starts")
    print(f"\nThe pole weight on the velocity head, seeds {', '.join(map(str, args.seeds))} (each seed, then the mean):")
    rows = [(f"{label(arm)} s{seed}", row) for arm in ("rmfp-v", "rmfp-v-weighted")
            for seed, row in zip(args.seeds, table[arm]["per_seed"])]
    rows += [(f"{label(arm)} mean", table[arm]["mean"]) for arm in ("rmfp-v", "rmfp-v-weighted")]
    print(format_rows(rows))
    print(f"\nThe DDIM grid, seed {args.seeds[0]}:")
    print(format_rows([(label(arm), table[arm]["per_seed"][0]) for m in args.diffusion for arm in (m, f"{m} leading")]))
    (out / "ablations.json").write_text(json.dumps({"epochs": epochs, "seeds": args.seeds, "nfe": NFES,
                                                    "shapes": args.shapes, "table": table}, indent=2))
    print(f"written: {out / 'ablations.json'}")


if __name__ == "__main__":
    cli.run(main)
