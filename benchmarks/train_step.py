"""Wall time of one training step of every method at the same batch and network, with the ratio to RFMP.

    python -m benchmarks.train_step [--batch-size 64] [--repeats 30] [--threads 0] [--device cuda] [--results results]

One step is what train.py does per batch: draw the randomness, encode, the method's loss (RMFP: the
lean form of Algorithm 1, whose line-by-line form is the oracle of tests/test_rmfp.py), backward, AdamW step. LASA's data shapes and
train.py's default network; medians over --repeats steps after a warm-up, all in one run, the
methods taking turns step by step so that drift of the machine hits all alike. With --device cuda the
step runs on the GPU (its randomness drawn on the CPU and moved, as train.py does) and ends with
torch.cuda.synchronize(), so that its time is the GPU's work, not only its launch. Writes the result file
train_step.json to --results (benchmarks/results.py).
"""
import copy
import dataclasses
import statistics
import sys
import time

import torch

import cli
import recipes
from benchmarks import probe, results, runs as run_files
from manifolds import Power, Sphere
from priors import make_prior
from policy import METHODS, PAPER_NAMES, build_net, make_method
from train import NetArgs


@dataclasses.dataclass
class Args:
    batch_size: int = 64
    """chunks per step (train.py's default)"""
    repeats: int = 30
    """timed steps per method (after 5 warm-up steps); the methods take turns step by step"""
    threads: int = 0
    """torch CPU threads (0: torch's default)"""
    device: str = "cpu"
    """where the step runs: cpu, or cuda"""
    arms: tuple[str, ...] = ()
    """instead of every method: RMF-v and RMF-x1 under the paper's recipe beside these arms, each METHOD:VARIANT
    with VARIANT a recipe of recipes.py (legs4, warm-start, ...), skip (--velocity-skip), compile (torch.compile of
    the network) or bf16 (bfloat16 autocast of the network, the manifold maps in float32)"""
    name: str = "train_step"
    """the result file's name (results/<name>.json)"""
    results: str = run_files.DEFAULT_RESULTS
    """folder of the result file (benchmarks/results.py)"""


class Autocast(torch.nn.Module):
    """A network run under bfloat16 autocast (its convolutions and linear layers; GroupNorm stays float32 by
    autocast's own lists), its output back in float32 for the manifold maps."""

    def __init__(self, net):
        super().__init__()
        self.net = net

    def encode(self, obs):
        with torch.autocast(obs.device.type, dtype=torch.bfloat16):
            return self.net.encode(obs).float()

    def forward(self, a, times, cond):
        with torch.autocast(a.device.type, dtype=torch.bfloat16):
            return self.net(a, times, cond).float()


def make_step(name, args, horizon=16, variant=""):
    """One training step of a method on args.device, as a closure over its own network, optimiser and batch;
    `variant` as in Args.arms."""
    torch.manual_seed(0)
    device = torch.device(args.device)
    A = Sphere(2)
    center = torch.tensor([0.0, 0.0, 1.0])
    method = make_method(name, Power(A, horizon), 1.0, 5.0, [center])
    spec = {"action_dim": 3, "obs_dim": 3, "obs_horizon": 2, "n_times": method.n_times, **dataclasses.asdict(NetArgs())}
    if variant == "skip":
        spec["velocity_skip"] = {"center": center.tolist(), "manifold": repr(Power(A, horizon))}
    net = build_net(spec).to(device)
    optimizer = torch.optim.AdamW(net.parameters(), lr=1e-4)
    recipe = recipes.RECIPES.get(variant, recipes.RECIPES["paper"])
    ema = copy.deepcopy(net).requires_grad_(False)
    if variant == "bf16":
        net = Autocast(net)
    elif variant == "compile":
        net.forward = torch.compile(net.forward)
    prior = make_prior(A, sphere="hemi", means=[center])
    obs = torch.randn(args.batch_size, 2, 3).to(device)
    a1 = A.proj(torch.randn(args.batch_size, horizon, 3) + center).to(device)

    def step():
        a0 = method.initial_point(prior, (args.batch_size, horizon)).to(device)
        draws = {k: v.to(device) for k, v in recipes.draw(recipe, method, a1.shape, 0.5).items()}
        progress = 0.1 if variant == "warm-start" else 0.5  # inside the warm start, else past every schedule
        loss, _ = recipes.recipe_loss(recipe, method, net, a0, a1, net.encode(obs), draws, progress, ema)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
    return step


def medians_ms(steps, repeats, warmup=5):
    """Median time of each step, the methods taking turns step by step so that drift hits all alike."""
    for _ in range(warmup):
        for step in steps.values():
            step()
    times = {label: [] for label in steps}
    for _ in range(repeats):
        for label, step in steps.items():
            start = time.perf_counter()
            step()
            times[label].append(time.perf_counter() - start)
    return {label: 1000 * statistics.median(t) for label, t in times.items()}


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    args = cli.parse(Args, argv, description=__doc__)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.device not in ("cpu", "cuda"):
        raise ValueError(f"--device must be cpu or cuda, got {args.device!r}")
    if args.device == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: torch sees no CUDA device")
    where = torch.cuda.get_device_name() if args.device == "cuda" else f"{torch.get_num_threads()} threads"
    print(f"torch {torch.__version__}, {where}; batch {args.batch_size}, "
          f"UNet widths {NetArgs().down_dims}; median of {args.repeats} steps")
    with results.LoadSampler() as load:
        if args.arms:
            arms = [tuple(arm.split(":")) for arm in args.arms]
            steps = {PAPER_NAMES[name]: make_step(name, args) for name in ("rfmp", "rmfp-v", "rmfp-x1")}
            steps.update({f"{PAPER_NAMES[name]} {variant}": make_step(name, args, variant=variant) for name, variant in arms})
        else:
            steps = {PAPER_NAMES[name]: make_step(name, args) for name in METHODS}
        ms = medians_ms(steps, args.repeats)
    print(f"{'method':<14}| {'ms / step':>9} | vs RFM")
    for label, t in ms.items():
        print(f"{label:<14}| {t:9.1f} | {t / ms[PAPER_NAMES['rfmp']]:.2f}x")
    rows = [{"method": label, "nfe": None, "ms": t, "vs_rfm": t / ms[PAPER_NAMES["rfmp"]],
             **({"vs_paper": t / ms[label.split(" ")[0]]} if args.arms else {})} for label, t in ms.items()]
    configurations = None
    if args.arms:  # the probes of what the arms train (compile and bf16 train the paper's recipe)
        def options(variant):
            return ["--velocity-skip"] if variant == "skip" else ["--recipe", variant] if variant in recipes.RECIPES else []
        configurations = [probe.configuration_of(["--task", "lasa", "--method", name, *options(variant)])
                          for name, variant in [("rfmp", ""), ("rmfp-v", ""), ("rmfp-x1", ""), *arms]]
    budget = (f"batch {args.batch_size}, LASA's shapes (chunks of 16 points on S^2, 2 observations of 3 numbers), "
              f"train.py's default UNet widths {NetArgs().down_dims}; median of {args.repeats} steps after 5 warm-up "
              f"steps ({where}, on {args.device})")
    path = results.record(
        args.name, rows=rows, configurations=configurations,
        metrics=[results.Metric("ms", "ms / step", ".1f"), results.Metric("vs_rfm", "over RFM's", ".2f"),
                 *([results.Metric("vs_paper", "over the paper recipe's", ".2f")] if args.arms else [])],
        commands=[run_files.command_line("train_step", argv)], seeds=[0], budget=budget,
        code=["benchmarks/train_step.py"], timing=load.summary(), results=run_files.results_folder(args.results),
        extra={"device": where})
    print(f"written: {path}")


if __name__ == "__main__":
    cli.run(main)
