"""Per-chunk inference latency at batch 1, every method at NFE 1, 2, 5 and 10, beside one bare forward.

    python -m benchmarks.latency [--repeats 100] [--threads 2] [--compile] [--onnx] [--settings LASA Cameras]
                                 [--device cuda] [--results results]

A chunk is the whole policy call: an observation stack in (numpy), normalisation, encoding, the
sampler's start, `nfe` network evaluations and the manifold maps, an action chunk on the manifold out
(numpy). The bare forward is one call of the same network (encoder and UNet) on tensors already in place.
--compile and --onnx add, at NFE 1 and in the same rounds, the policy with its network under torch.compile
and the whole policy exported as one ONNX graph (deploy/export.py) under onnxruntime with as many threads. Medians over
--repeats rounds, all in one run: a round times the bare forward and every NFE of one method in turn,
and the methods take turns in 20 blocks of rounds, so that drift of the machine hits all alike. Weights are random (latency does not depend on them).
--device cuda runs the policy (Policy.to) and the bare forward on the GPU; a timed call ends with
torch.cuda.synchronize(), so that it counts the GPU's work, not only its launch.
Networks: the state networks of spherical LASA, spherical Push-T (20 observed numbers: the agent and
nine keypoints of the block, action on S^2) and Franka Kitchen (the 60-number state, action on
R^3 x S^3 x R^2), with train.py's default widths; on request (--settings Push-T-DP) Push-T's with
Diffusion Policy's widths (256, 512, 1024), for reference, and (--settings Cameras) the arm's two-camera
policy: the 7 joint numbers and two 96 x 96 cameras (front, wrist), each through its ResNet-18, action in R^7.
Writes the result file latency.json to --results (benchmarks/results.py): a row per network and method.
"""
import dataclasses
import functools
import pathlib
import statistics
import sys
import tempfile
import time

import numpy as np
import torch
from tqdm import tqdm

import cli
from benchmarks import results, runs as run_files
from manifolds import Euclidean, Power, Product, Sphere
from priors import make_prior
from policy import METHODS, PAPER_NAMES, Normalizer, Policy, as_observation, build_net, make_method, select
from train import NetArgs

NFES = (1, 2, 5, 10)
KITCHEN = Product(Euclidean(3), Sphere(3), Euclidean(2))
SETTINGS = {  # name: (action manifold, observation size, UNet widths, cameras {name: (H, W)})
    "LASA": (Sphere(2), 3, NetArgs().down_dims, {}),
    "Push-T": (Sphere(2), 20, NetArgs().down_dims, {}),
    "Kitchen": (KITCHEN, 60, NetArgs().down_dims, {}),
    "Push-T-DP": (Sphere(2), 20, (256, 512, 1024), {}),  # opt-in: --settings Push-T-DP (slow)
    "Cameras": (Euclidean(7), 7, NetArgs().down_dims, {"front": (96, 96), "wrist": (96, 96)}),  # opt-in
}


@dataclasses.dataclass
class Args:
    repeats: int = 100
    """timed rounds per method; a round calls its bare forward and each NFE once, in turn"""
    threads: int = 0
    """torch CPU threads (0: torch's default)"""
    compile: bool = False
    """also time the policy with its network under torch.compile (NFE 1)"""
    onnx: bool = False
    """also time the policy exported as one ONNX graph under onnxruntime (NFE 1; needs the deploy extra)"""
    methods: tuple[str, ...] = tuple(METHODS)
    """which methods to time"""
    settings: tuple[str, ...] = ("LASA", "Push-T", "Kitchen")
    """which networks to time, of LASA, Push-T, Kitchen, Push-T-DP and Cameras"""
    device: str = "cpu"
    """where the policy runs: cpu, or cuda (eager and --compile; onnxruntime runs on the CPU only)"""
    results: str = run_files.DEFAULT_RESULTS
    """folder of the result file latency.json (benchmarks/results.py)"""


def interleaved_medians_ms(groups, repeats, blocks=20, warmup=2):
    """Median wall time (ms) of every call of every group (one network each). The groups take turns in
    `blocks` blocks, so that drift of the machine hits all of them alike; within a block a group's calls
    are timed round-robin on its network, warm in cache as in a control loop, after `warmup` rounds."""
    times = {(group, key): [] for group, calls in groups.items() for key in calls}
    for block in range(blocks):
        for group, calls in groups.items():
            for round_ in range(warmup + len(range(block, repeats, blocks))):
                for key, call in calls.items():
                    start = time.perf_counter()
                    call()
                    if round_ >= warmup:
                        times[group, key].append(time.perf_counter() - start)
    return {key: 1000 * statistics.median(t) for key, t in times.items()}


def build(setting, method_name, horizon=16, obs_horizon=2, device="cpu"):
    """(policy of random weights on `device`, observation (numpy, batch 1), deploy/export.py's metadata of it)."""
    action, obs_dim, widths, cameras = SETTINGS[setting]
    centers = [Sphere(f.dim).proj(torch.ones(f.ambient_dim)) for f in getattr(action, "factors", (action,))
               if isinstance(f, Sphere)]
    method = make_method(method_name, Power(action, horizon), 1.0, 1.0, centers)
    spec = {"action_dim": action.ambient_dim, "obs_dim": obs_dim, "obs_horizon": obs_horizon,
            "n_times": method.n_times, **dataclasses.asdict(NetArgs(down_dims=widths)),
            **({"cameras": cameras} if cameras else {})}
    torch.manual_seed(0)
    net = build_net(spec).eval()
    prior = make_prior(action, sphere="hemi", means=centers)
    normalizer = Normalizer(torch.zeros(obs_dim), torch.ones(obs_dim))
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(1, obs_horizon, obs_dim))
    if cameras:
        obs = {"state": obs, **{name: rng.integers(0, 256, (1, obs_horizon, *size, 3), dtype=np.uint8)
                                for name, size in cameras.items()}}
    meta = {"method": method_name, "lambda_anchor": 1.0, "lambda_semi": 1.0, "manifold": repr(action), "nfe": 1,
            "prior": {"sphere": "hemi", "scale": 1.0, "means": [c.tolist() for c in centers]},
            "horizons": {"observation": obs_horizon, "prediction": horizon, "action": horizon // 2},
            "obs_dim": obs_dim, "cameras": {k: list(v) for k, v in cameras.items()}}
    return Policy(net, method, prior, normalizer, horizon).to(device), obs, meta


def bare_forward(policy, obs):
    """One call of the network, encoder and UNet, on tensors already in place (on the network's device)."""
    net, horizon = policy.net, policy.horizon
    device = policy.normalizer.mean.device
    a = torch.randn(1, horizon, net.unet.final[-1].out_channels, device=device)
    times = tuple(torch.full((1,), 0.5, device=device) for _ in range(net.unet.n_times))
    o = select(as_observation(obs), device=device)

    def call():
        with torch.inference_mode():
            net(a, times, net.encode(o))
        if device.type == "cuda":  # the policy's numpy chunk waits for the GPU; so must this
            torch.cuda.synchronize(device)
    return call


def exported(policy, meta, folder, threads):
    """The policy as one ONNX graph under onnxruntime (deploy/export.py), called as Policy."""
    from deploy import export

    path = export.export_policy(policy, pathlib.Path(folder) / f"{meta['method']}.onnx", 1, meta)
    return export.OnnxPolicy(path, threads)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    args = cli.parse(Args, argv, description=__doc__)
    if args.threads:
        torch.set_num_threads(args.threads)
    for field, names, known in (("--settings", args.settings, SETTINGS), ("--methods", args.methods, METHODS)):
        unknown = [name for name in names if name not in known]
        if unknown:
            raise ValueError(f"{field}: unknown {', '.join(unknown)}; choose from {', '.join(known)}")
    if args.device not in ("cpu", "cuda"):
        raise ValueError(f"--device must be cpu or cuda, got {args.device!r}")
    if args.device == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: torch sees no CUDA device")
    if args.device == "cuda" and args.onnx:
        raise ValueError("--onnx times onnxruntime on the CPU; leave it out with --device cuda")
    deploy = [v for v, on in (("compiled", args.compile), ("onnxruntime", args.onnx)) if on]
    where = torch.cuda.get_device_name() if args.device == "cuda" else f"{torch.get_num_threads()} threads"
    print(f"torch {torch.__version__}, {where}; median of {args.repeats} rounds at batch 1, ms")
    with results.LoadSampler() as load:
        rows, ratios, sizes = measure(args, deploy)
    metrics = [results.Metric("bare_ms", "bare forward ms", ".3f"),
               *(results.Metric(f"nfe{n}_ms", f"NFE {n} ms", ".3f") for n in NFES),
               results.Metric("nfe1_over_bare", "NFE 1 / forward", ".2f"),
               *(results.Metric(f"{v}_ms", f"{v} NFE 1 ms", ".3f") for v in deploy)]
    notes = [f"{setting}: RFM at NFE 10 takes {{ratios[{setting}][{head}]:.1f}} times {head}'s NFE 1."
             for setting, heads in ratios.items() for head in heads]
    budget = (f"batch 1, median of {args.repeats} rounds ({where}, on {args.device}); random weights (seed 0), "
              "train.py's default UNet widths unless the network's name says otherwise")
    path = results.record(
        "latency", rows=rows, metrics=metrics, commands=[run_files.command_line("latency", argv)], seeds=[0],
        budget=budget, code=["benchmarks/latency.py", *(["deploy/export.py"] if args.onnx else [])],
        timing=load.summary(), notes=notes, results=run_files.results_folder(args.results),
        extra={"device": where, "parameters_millions": sizes, "settings": list(args.settings), "ratios": ratios})
    print(f"written: {path}")


def measure(args, deploy):
    """Print the tables; returns the result file's rows, {setting: {head: RFM at NFE 10 over head at NFE 1}} and
    {setting: millions of parameters}."""
    rows, ratios, sizes = [], {}, {}
    folder = tempfile.TemporaryDirectory()
    for setting in args.settings:
        groups = {}
        for name in tqdm(args.methods, desc=f"{setting}: building" + (" and exporting" if args.onnx else ""),
                         leave=False):
            policy, obs, meta = build(setting, name, device=args.device)
            groups[name] = {"bare": bare_forward(policy, obs), **{nfe: functools.partial(policy, obs, nfe) for nfe in NFES}}
            if args.compile:
                compiled = build(setting, name, device=args.device)[0].compile()
                groups[name]["compiled"] = functools.partial(compiled, obs, 1)
            if args.onnx:
                groups[name]["onnxruntime"] = functools.partial(exported(policy, meta, folder.name,
                                                                         torch.get_num_threads()), obs)
        ms = interleaved_medians_ms(groups, args.repeats)
        sizes[setting] = sum(p.numel() for p in policy.net.parameters()) / 1e6
        for name in args.methods:
            rows.append({"method": f"{setting} {PAPER_NAMES[name]}", "nfe": None, "setting": setting,
                         "bare_ms": ms[name, "bare"], **{f"nfe{n}_ms": ms[name, n] for n in NFES},
                         "nfe1_over_bare": ms[name, 1] / ms[name, "bare"], **{f"{v}_ms": ms[name, v] for v in deploy}})
        print(f"\n{setting} (eager; {sizes[setting]:.2f} M parameters)")
        print(f"{'method':<9}| {'bare fwd':>8} | " + " | ".join(f"NFE {n:<3}" for n in NFES) + " | NFE 1 / fwd")
        for name in args.methods:
            print(f"{PAPER_NAMES[name]:<9}| {ms[name, 'bare']:8.3f} | "
                  + " | ".join(f"{ms[name, n]:7.3f}" for n in NFES) + f" | {ms[name, 1] / ms[name, 'bare']:.2f}x")
        for head in ("rmfp-x1", "rmfp-v") if "rfmp" in args.methods else ():
            if head in args.methods:
                ratios.setdefault(setting, {})[PAPER_NAMES[head]] = ms["rfmp", 10] / ms[head, 1]
                print(f"RFM at NFE 10 / {PAPER_NAMES[head]} at NFE 1: {ms['rfmp', 10] / ms[head, 1]:.1f}x")
        if deploy:
            print(f"\n{setting} at NFE 1: the policy call, eager" + "".join(f", {v}" for v in deploy)
                  + "; (/ fwd: over the eager bare forward)")
            print(f"{'method':<9}| {'bare fwd':>8} | {'eager':>7} | " + " | ".join(f"{v:>11}" for v in deploy)
                  + " | " + " | ".join(f"{v[:7] + ' / fwd':>13}" for v in ["eager", *deploy]))
            for name in args.methods:
                row = [ms[name, 1]] + [ms[name, v] for v in deploy]
                print(f"{PAPER_NAMES[name]:<9}| {ms[name, 'bare']:8.3f} | {row[0]:7.3f} | "
                      + " | ".join(f"{t:11.3f}" for t in row[1:]) + " | "
                      + " | ".join(f"{t / ms[name, 'bare']:12.2f}x" for t in row))
    folder.cleanup()
    return rows, ratios, sizes


if __name__ == "__main__":
    cli.run(main)
