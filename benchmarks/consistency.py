"""How far a trained flow map's one jump lags the field that the same network learned, on its task's training
windows (no simulator).

    python -m benchmarks.consistency --runs RUN [RUN ...] [--jumps 1 2 4 8 16] [--windows 256] [--name consistency]

For each run (a train.py run folder; its EMA weights), on `--windows` training windows spread over the
demonstrations, from one a_0 ~ rho_0 per window: the chunk of K flow-map jumps for each K of --jumps, and per
chunk point the distance on the action manifold A (geodesic; the norm of the factors' distances on a product)
between the one-jump chunk and the K-jump chunk, and between each chunk and the demonstrated one. The one jump's
distance to the 16-jump chunk is how much of the flow map is still to learn where the field (many short jumps)
has it; the distances to the demonstrations say how good either is. Records results/<name>.json (rows: a run and
K, the mean and the median over points) and the figure: distance against K, one line per run.

    jump_gap(method, net, a0, cond, jumps) -> {K: the per-point distance (B, Tp) of the one-jump chunk to the K-jump one}

(recipes.jump_gap) is what train.py's curves log on a fixed batch.

Exports: jump_gap, distances, Args, main.
"""
import dataclasses
import json
import pathlib
import sys
import tempfile

import numpy as np
import torch

import cli
import envs
from recipes import jump_gap  # noqa: F401 (exported: the gap of a fixed batch, which train.py logs)
from checkpoint import load_checkpoint
from manifolds import manifold_from_repr
from policy import PAPER_NAMES, as_observation, policy_from_checkpoint, select
from benchmarks import probe, results, runs as run_files


@torch.no_grad()
def chunks_by_jumps(method, net, a0, cond, jumps):
    """{K: the chunk of K flow-map jumps from a0} (method.sample with nfe = K)."""
    return {k: method.sample(net, a0, cond, k) for k in jumps}


def _point_distance(manifold, x, y):
    """Per chunk point (B, Tp): the distance on A of the action manifold A^Tp (manifold.factor)."""
    return manifold.factor.dist(x, y)


def distances(policy, obs, demonstrated, jumps, seed=0):
    """{K: {"to_one": per-point distances of the K-jump chunk to the one-jump chunk, "to_demo": to the demonstrated
    chunk}} (numpy (B * Tp,)) for observation stacks obs and demonstrated chunks (B, Tp, D)."""
    cond = policy.net.encode(policy.normalizer(obs))
    a0 = policy.method.initial_point(policy.prior, (demonstrated.shape[0], policy.horizon),
                                     torch.Generator().manual_seed(seed))
    chunks = chunks_by_jumps(policy.method, policy.net, a0, cond, sorted({1, *jumps}))
    M = policy.method.manifold
    return {k: {"to_one": _point_distance(M, chunks[1], chunks[k]).flatten().numpy(),
                "to_demo": _point_distance(M, demonstrated, chunks[k]).flatten().numpy()} for k in jumps}


@dataclasses.dataclass
class Args:
    runs: tuple[str, ...] = ()
    """train.py run folders (or checkpoints) of RMF policies"""
    jumps: tuple[int, ...] = (1, 2, 4, 8, 16)
    """the K of the K-jump chunks"""
    windows: int = 256
    """training windows, spread evenly over the demonstrations"""
    seed: int = 0
    """seed of the a_0 draws"""
    name: str = "consistency"
    """the result file's name (results/<name>.json) and its figure's"""
    results: str = run_files.DEFAULT_RESULTS
    """folder of the result file"""


def label(config, folder):
    """A run's line: its method in the paper's name, its recipe and its task (and shape)."""
    recipe = config.get("recipe", "paper")
    extra = (" skip" if config.get("velocity_skip") else "") + ("" if recipe == "paper" else f" {recipe}")
    data = f" {config['data']}" if config["task"] == "lasa" else ""
    return f"{PAPER_NAMES.get(config['method'], config['method'])}{extra} ({config['task']}{data}, {folder.name})"


def plot(rows, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharex=True)
    for method in dict.fromkeys(r["method"] for r in rows):
        mine = [r for r in rows if r["method"] == method]
        line, = axes[0].plot([r["nfe"] for r in mine], [r["to_one"] for r in mine], marker="o", label=method)
        axes[1].plot([r["nfe"] for r in mine], [r["to_demo"] for r in mine], marker="o", color=line.get_color())
    axes[0].set(xscale="log", xlabel="K (jumps)", ylabel="mean distance per point",
                title="one jump to K jumps, same a_0")
    axes[1].set(xscale="log", xlabel="K (jumps)", title="K jumps to the demonstrated chunk")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    args = cli.parse(Args, argv, description=__doc__)
    if not args.runs:
        raise ValueError("--runs: give at least one train.py run folder")
    rows, configurations = [], []
    with results.LoadSampler() as load:
        for run in args.runs:
            checkpoint = load_checkpoint(run)
            config = checkpoint["config"]
            task = envs.load(config["task"])
            options = task.options(config["data"], config["obs"], config["holdout"])
            obs, demonstrated = task.training_data(options)
            obs, demonstrated = as_observation(obs), torch.as_tensor(demonstrated, dtype=torch.float32)
            index = torch.linspace(0, demonstrated.shape[0] - 1, args.windows).long()
            policy = policy_from_checkpoint(checkpoint)
            found = distances(policy, select(obs, index), demonstrated[index], args.jumps, args.seed)
            name = label(config, pathlib.Path(run))
            for k in args.jumps:
                rows.append({"method": name, "nfe": k, "to_one": float(found[k]["to_one"].mean()),
                             "to_one_median": float(np.median(found[k]["to_one"])),
                             "to_demo": float(found[k]["to_demo"].mean()),
                             "to_demo_median": float(np.median(found[k]["to_demo"])), "step": checkpoint["step"]})
            last = rows[-1]
            print(f"{name}: one jump to {args.jumps[-1]} jumps {rows[-1]['to_one']:.4f}; to the demonstrations "
                  f"{rows[-len(args.jumps)]['to_demo']:.4f} (1 jump) and {last['to_demo']:.4f} ({args.jumps[-1]})")
            configurations.append(probe.configuration_of_run(config, [k for k in args.jumps]))
    with tempfile.TemporaryDirectory() as folder:
        png = pathlib.Path(folder) / "consistency.png"
        plot(rows, png)
        figure = run_files.publish_figure(png, args.name, args.results)
    results.record(
        args.name, rows=rows,
        metrics=[results.Metric("to_one", "to 1 jump"), results.Metric("to_demo", "to demo")],
        commands=[run_files.command_line("consistency", argv)], seeds=[args.seed],
        budget=f"{args.windows} training windows a run, one a_0 each; the runs' own budgets (step in the rows)",
        code=["benchmarks/consistency.py", "recipes.py"], timing=load.summary(), figure=figure,
        configurations=configurations, results=run_files.results_folder(args.results),
        runs=[run for run in args.runs if (pathlib.Path(run) / "times.json").exists()],  # their training commits
        notes=["Distances are per chunk point on the action manifold (radians on S^2), the mean over the windows' "
               "points; the rows give the median beside it. The row at K = 1 has 0 to the one jump by definition."])
    return rows


if __name__ == "__main__":
    main()
