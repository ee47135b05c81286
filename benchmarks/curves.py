"""The training curves of several runs side by side: each loss term and the learning rate against the step, one
line per run, from each run's curves.csv (curves.py, written by train.py every --log-every steps).

    python -m benchmarks.curves --runs runs/lasa-WShape-rmfp-x1-seed0 runs/lasa-WShape-rfmp-seed0 [--out curves.png]

A term that only some runs have (RFM's rcfm, RMF's anchor and semi) gets its own panel with those runs' lines.
"""
import dataclasses
import math
import pathlib
import sys

import cli
import curves


@dataclasses.dataclass
class Args:
    runs: tuple[str, ...] = ()
    """run folders (or their curves.csv files), one line each"""
    out: str = "curves.png"
    """the figure (PNG)"""
    x: str = "step"
    """the horizontal axis: step, or seconds (of training, as each run's file counts them)"""


def load(runs):
    """{run name: its rows}, in the order given; a run without curves is refused by name."""
    found = {}
    for run in runs:
        path = pathlib.Path(run)
        path = path if path.suffix == ".csv" else path / curves.FILE
        if not path.is_file():
            raise FileNotFoundError(f"{run}: no {curves.FILE} (train.py writes it in the run folder)")
        name = path.parent.name
        found[name if name not in found else str(path.parent)] = curves.read(path)
    return found


def draw(found, path, x="step"):
    """A panel per column (the loss terms in the order they first appear, then lr), a line per run."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = dict.fromkeys(k for rows in found.values() for row in rows for k in row)
    names = [k for k in columns if k not in ("step", "seconds", "lr")] + ["lr"] * ("lr" in columns)
    across = min(4, len(names))
    down = math.ceil(len(names) / across)
    fig, axes = plt.subplots(down, across, figsize=(3.6 * across, 3.0 * down + 0.4), squeeze=False)
    lines = {}  # a run's line in any panel, for the legend
    for ax, name in zip(axes.flat, names):
        for i, (run, rows) in enumerate(found.items()):
            points = [(row[x], row[name]) for row in rows if row.get(name) is not None]
            if points:
                lines[run], = ax.plot(*zip(*points), color=f"C{i}", lw=1.2)
        if all(line.get_ydata().min() > 0 for line in ax.get_lines()) and name != "lr" and ax.get_lines():
            ax.set_yscale("log")
        ax.set_title(name if name != "lr" else "learning rate", fontsize=10)
        ax.set_xlabel(x if x == "step" else "seconds of training")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(names):]:
        ax.set_visible(False)
    runs = [run for run in found if run in lines]
    fig.legend([lines[run] for run in runs], runs, loc="lower center", ncol=min(4, len(runs)), fontsize=8)
    fig.tight_layout(rect=(0, 0.4 / (3.0 * down + 0.4) * math.ceil(len(runs) / 4), 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    args = cli.parse(Args, sys.argv[1:] if argv is None else list(argv), description=__doc__)
    if not args.runs:
        raise ValueError("--runs: name at least one run folder")
    if args.x not in ("step", "seconds"):
        raise ValueError(f"--x must be step or seconds, got {args.x!r}")
    draw(load(args.runs), args.out, args.x)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    cli.run(main)
