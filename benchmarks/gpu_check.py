"""The GPU path, checked end to end in one short run (issue 19): training, torchrun with nccl, the policy's
latency and one training step on a CUDA device.

    python -m benchmarks.gpu_check [--device cuda] [--steps 300] [--out runs/gpu_check] [--checks lasa latency]

Each check is a function; the run prints a table of check / result / figure and writes every result to
<out>/gpu_check.json (the training runs, each command's log and the synthetic dataset stay in <out>/):
    environment  torch, CUDA and cuDNN, the card, NCCL
    lasa         train.py --task lasa --device D --max-steps N, then eval.py at 1 NFE on the CPU (its default
                 --device) against the same rollouts with the checkpoint's policy on D (Policy.to)
    toolhang     train.py --task toolhang --device D on a synthetic dataset in robomimic's layout (random numbers
                 written by envs.robomimic.write_hdf5: no simulator, no minutes of recording by the expert)
    torchrun     torchrun --standalone --nproc_per_node 1 train.py --task lasa --device cuda (train.py starts the
                 process group for one process too and says "DDP over nccl"); then one DDP step of train.py's
                 Objective under nccl in one torchrun process; with several GPUs, train.py on all of them
    latency      benchmarks/latency.py's policy call of rmfp-x1 at NFE 1 on LASA, Push-T and Kitchen, on D beside
                 the CPU; every method's chunks on D against the CPU's
    train-step   benchmarks/train_step.py's step of every method on D, rmfp-x1's beside the CPU's, in one process
"Policy on D against the CPU": the same weights and the same a_0 (drawn on the CPU), compared in full float32
(TF32 off), where a misplaced tensor or a draw on the wrong generator shows as a difference of order 1.
--device cpu runs every check on the CPU: it tests this script where there is no GPU (torchrun is skipped).
Exit status: 0 when no check failed, 1 when one did, 2 for --device cuda without CUDA (before any work).
"""
import contextlib
import dataclasses
import functools
import json
import math
import os
import pathlib
import re
import shlex
import subprocess
import sys
import time

import numpy as np
import torch
from tqdm import tqdm

import cli
from atomic import write_atomically
from benchmarks import latency, train_step

ROOT = pathlib.Path(__file__).resolve().parent.parent
CHECKS = ("environment", "lasa", "toolhang", "torchrun", "latency", "train-step")
PARITY = 1e-3  # largest |chunk on the device - chunk on the CPU| accepted in full float32 (both on A^Tp)
TORCHRUN_STEPS = 50


@dataclasses.dataclass
class Args:
    device: str = "cuda"
    """where the checks run: cuda, or cpu (to test this script on a machine without a GPU)"""
    steps: int = 300
    """training steps of the LASA and Tool Hang runs (the torchrun runs take at most 50)"""
    repeats: int = 30
    """timed rounds of the latency and training-step checks"""
    out: str = "runs/gpu_check"
    """folder of gpu_check.json, the runs, the commands' logs and the synthetic dataset"""
    checks: tuple[str, ...] = CHECKS
    """which checks to run"""
    ddp_worker: bool = False
    """internal: run as one torchrun process of the torchrun check's DDP step"""


class CheckFailed(Exception):
    """A check's failure, with the line that says why."""


def passed(figure, **details):
    return {"result": "pass", "figure": figure, **details}


def loss_text(losses):
    return ", ".join(f"{k} {v:.3g}" for k, v in losses.items())


def run_logged(name, command, out):
    """Run `command` (python and its arguments) in the repository root with its output in <out>/logs/<name>.log;
    its stdout and stderr, or CheckFailed with the last line it printed."""
    log = out / "logs" / f"{name}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    result = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=1800)
    log.write_text(f"$ {shlex.join(command)}\n{result.stdout}\n{result.stderr}")
    if result.returncode:
        lines = [line for line in re.split(r"[\r\n]", result.stderr or result.stdout) if line.strip()]
        raise CheckFailed(f"exit {result.returncode}: {lines[-1] if lines else ''} ({log})")
    return result.stdout, result.stderr


def torchrun(processes):
    return ["-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={processes}"]


def train(name, args, out, options, launcher=()):
    """train.py --device D --out <out>/<name> with `options`: (run folder, the last losses its progress bar showed,
    its speed in steps/s)."""
    folder = out / name
    _, stderr = run_logged(name, [sys.executable, *launcher, "train.py", *options, "--device", args.device,
                                  "--out", str(folder)], out)
    bars = [line for line in re.split(r"[\r\n]", stderr) if "step/s" in line or "s/step" in line]
    if not bars:
        raise CheckFailed(f"train.py showed no progress bar ({out / 'logs' / name}.log)")
    losses = {k: float(v) for k, v in re.findall(r"(\w+)=([^,\]\s]+)", bars[-1])}
    if not losses or not all(math.isfinite(v) for v in losses.values()):
        raise CheckFailed(f"loss not finite: {losses}")
    rate = re.search(r"([\d.]+)(step/s|s/step)", bars[-1])  # none ("?step/s") after a single step
    speed = math.nan if rate is None else float(rate[1]) if rate[2] == "step/s" else 1 / float(rate[1])
    return folder, losses, speed


@contextlib.contextmanager
def full_float32():
    """On a GPU, float32 throughout (no TF32 convolutions or matrix products), as on the CPU."""
    before = torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32
    torch.backends.cudnn.allow_tf32 = torch.backends.cuda.matmul.allow_tf32 = False
    try:
        yield
    finally:
        torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32 = before


def parity(on_cpu, on_device, obs, nfes=(1, 2)):
    """Largest |chunk on the device - chunk on the CPU| of two copies of a policy, same a_0, over `nfes`."""
    worst = 0.0
    with full_float32():
        for nfe in nfes:
            chunks = [p(obs, nfe, torch.Generator().manual_seed(0)) for p in (on_cpu, on_device)]
            if not np.isfinite(chunks[1]).all():
                raise CheckFailed(f"chunk on the device not finite at NFE {nfe}")
            worst = max(worst, float(np.abs(chunks[1] - chunks[0]).max()))
    if worst > PARITY:
        raise CheckFailed(f"policy on the device differs from the CPU's by {worst:.2g} (> {PARITY})")
    return worst


def checkpoint_policies(folder, device):
    from policy import load_checkpoint, policy_from_checkpoint

    checkpoint = load_checkpoint(folder)
    return checkpoint, policy_from_checkpoint(checkpoint), policy_from_checkpoint(checkpoint).to(device)


def nccl_version():
    try:
        version = torch.cuda.nccl.version()
    except (AttributeError, RuntimeError):
        return None
    return ".".join(map(str, version)) if isinstance(version, tuple) else str(version)


def check_environment(args, out):
    cuda, nccl = torch.cuda.is_available(), torch.distributed.is_available() and torch.distributed.is_nccl_available()
    info = {"torch": torch.__version__, "cuda_available": cuda, "cuda": torch.version.cuda,
            "device_count": torch.cuda.device_count(), "card": torch.cuda.get_device_name() if cuda else None,
            "cudnn": torch.backends.cudnn.version() if cuda else None, "nccl_available": nccl,
            "nccl": nccl_version() if cuda and nccl else None}
    if not cuda:
        return passed(f"torch {torch.__version__}, no CUDA device (CUDA build: {torch.version.cuda})", **info)
    return passed(f"torch {torch.__version__}, {info['card']} x{info['device_count']}, CUDA {info['cuda']}, "
                  f"cuDNN {info['cudnn']}, NCCL {info['nccl'] or 'missing'}", **info)


def check_lasa(args, out):
    import envs

    folder, losses, speed = train("lasa", args, out, ["--task", "lasa", "--max-steps", str(args.steps)])
    run_logged("lasa-eval", [sys.executable, "eval.py", "--ckpt", str(folder), "--nfe", "1"], out)  # on the CPU
    dtw_cpu = json.loads((folder / "eval.json").read_text())["results"][0]["dtw"]
    checkpoint, on_cpu, on_device = checkpoint_policies(folder, args.device)
    config, task = checkpoint["config"], envs.load("lasa")
    options = task.options(config["data"], config["obs"], config["holdout"])
    generator = torch.Generator().manual_seed(0)  # eval.py's --seed 0
    with full_float32():
        scores = task.evaluate(lambda obs: on_device(obs, 1, generator), options)
    if not abs(scores["dtw"] - dtw_cpu) <= 1e-3 + 1e-2 * dtw_cpu:
        raise CheckFailed(f"rollouts on {args.device}: DTW {scores['dtw']:.4f}, eval.py on the CPU {dtw_cpu:.4f}")
    from deploy.export import example_observation

    worst = parity(on_cpu, on_device, example_observation(on_cpu, batch=8))
    return passed(f"{checkpoint['step']} steps at {speed:.0f} step/s, loss {loss_text(losses)}; DTW "
                  f"{scores['dtw']:.4f} at 1 NFE ({dtw_cpu:.4f} by eval.py on the CPU); chunks vs CPU {worst:.1g}",
                  steps=checkpoint["step"], steps_per_s=speed, losses=losses, dtw=scores["dtw"],
                  dtw_eval_cpu=dtw_cpu, parity=worst)


def synthetic_toolhang(path, episodes=6, length=100, seed=0):
    """Random demonstrations of Tool Hang's shapes in robomimic's layout (the state keys, 7 actions in [-1, 1]):
    what train.py reads, in a second instead of the scripted expert's 10 to 30 s an episode in robosuite."""
    from envs import robomimic

    rng = np.random.default_rng(seed)
    sizes = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2, "object": 44}
    demos = []
    for _ in range(episodes):
        obs = {k: rng.normal(size=(length, n)) for k, n in sizes.items()}
        demos.append({"obs": obs, "next_obs": {k: np.roll(v, -1, 0) for k, v in obs.items()},
                      "actions": rng.uniform(-1, 1, (length, 7)), "rewards": np.zeros(length),
                      "dones": np.eye(length)[-1], "states": rng.normal(size=(length, 5))})
    robomimic.write_hdf5(path, demos, {"env_name": "ToolHang", "type": 1, "env_kwargs": {}})
    return episodes * length  # windows: one per step


def check_toolhang(args, out):
    try:
        import h5py  # noqa: F401
    except ModuleNotFoundError:
        return {"result": "skip", "figure": "needs h5py (the robomimic extra: pip install -e \".[robomimic]\")"}
    data = out / "toolhang_synthetic.hdf5"
    windows = synthetic_toolhang(data)
    epochs = args.steps // (windows // 64) + 1
    folder, losses, speed = train("toolhang", args, out, ["--task", "toolhang", "--data", str(data), "--epochs",
                                                          str(epochs), "--max-steps", str(args.steps)])
    checkpoint, on_cpu, on_device = checkpoint_policies(folder, args.device)
    from deploy.export import example_observation

    worst = parity(on_cpu, on_device, example_observation(on_cpu, batch=8))
    return passed(f"{checkpoint['step']} steps at {speed:.0f} step/s on synthetic data, loss {loss_text(losses)}; "
                  f"chunks vs CPU {worst:.1g}",
                  steps=checkpoint["step"], steps_per_s=speed, losses=losses, parity=worst, data=str(data))


def check_torchrun(args, out):
    if args.device != "cuda":
        return {"result": "skip", "figure": "nccl needs CUDA (train.py's gloo path is tests/test_distributed.py's)"}
    if not torch.distributed.is_nccl_available():
        raise CheckFailed("this torch has no NCCL")
    lasa = ["--task", "lasa", "--max-steps", str(min(TORCHRUN_STEPS, args.steps))]
    folder, losses, speed = train("torchrun-1", args, out, lasa, torchrun(1))
    if "(DDP over nccl)" not in (out / "logs" / "torchrun-1.log").read_text():
        raise CheckFailed(f"train.py under a 1-process torchrun did not run DDP over nccl ({folder})")
    stdout, _ = run_logged("ddp-nccl", [sys.executable, *torchrun(1), "-m", "benchmarks.gpu_check", "--device",
                                        "cuda", "--ddp-worker"], out)
    ddp = json.loads(stdout.strip().splitlines()[-1])
    figure = (f"1 process: {speed:.0f} step/s, loss {loss_text(losses)}; one DDP step under {ddp['backend']}: "
              f"loss {ddp['loss']:.3g}")
    details = {"one_process": {"steps_per_s": speed, "losses": losses}, "ddp_step": ddp}
    gpus = torch.cuda.device_count()
    if gpus > 1:  # train.py's own nccl path: a process group of one process per GPU
        _, losses, speed = train(f"torchrun-{gpus}", args, out, [*lasa, "--batch-size", str(64 // gpus)],
                                 torchrun(gpus))
        figure += f"; {gpus} processes: {speed:.0f} step/s, loss {loss_text(losses)}"
        details["all_gpus"] = {"processes": gpus, "steps_per_s": speed, "losses": losses}
    return passed(figure, **details)


def ddp_worker(args):
    """One process of the torchrun check: the process group (nccl on cuda, gloo on the CPU), an all-reduce, one
    step of train.py's Objective (rmfp-x1 on LASA's shapes) under DistributedDataParallel and a barrier, as
    train.py runs them on several GPUs; rank 0 prints what it saw as one JSON line."""
    from manifolds import Power, Sphere
    from policy import build_net, make_method
    from priors import make_prior
    from train import NetArgs, Objective

    rank, world = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
    device = torch.device(f"cuda:{os.environ['LOCAL_RANK']}" if args.device == "cuda" else "cpu")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
    count = torch.ones(1, device=device)
    torch.distributed.all_reduce(count)
    torch.manual_seed(0)
    center = torch.tensor([0.0, 0.0, 1.0])
    method = make_method("rmfp-x1", Power(Sphere(2), 16), 1.0, 5.0, [center])
    net = build_net({"action_dim": 3, "obs_dim": 3, "obs_horizon": 2, "n_times": method.n_times,
                     **dataclasses.asdict(NetArgs())}).to(device)
    objective = torch.nn.parallel.DistributedDataParallel(Objective(net, method))
    a1 = Sphere(2).proj(torch.randn(64, 16, 3) + center).to(device)
    a0 = method.initial_point(make_prior(Sphere(2), sphere="hemi", means=[center]), (64, 16)).to(device)
    draws = {k: v.to(device) for k, v in method.draw(a1.shape).items()}
    loss, _ = objective(torch.randn(64, 2, 3).to(device), a0, a1, draws)
    loss.backward()
    finite = all(bool(p.grad.isfinite().all()) for p in net.parameters())
    torch.distributed.barrier()
    torch.distributed.destroy_process_group()
    if rank == 0:
        print(json.dumps({"backend": "nccl" if device.type == "cuda" else "gloo", "world": world,
                          "all_reduce": count.item(), "loss": loss.item(), "finite_gradients": finite}))
    if count.item() != world or not finite or not math.isfinite(loss.item()):
        raise SystemExit(1)


def check_latency(args, out):
    from policy import METHODS

    devices = ["cpu"] + ([args.device] if args.device != "cpu" else [])
    settings = ("LASA", "Push-T", "Kitchen")
    groups, worst = {}, 0.0
    for setting in settings:
        for device in devices:
            policy, obs, _ = latency.build(setting, "rmfp-x1", device=device)
            groups[setting, device] = {"bare": latency.bare_forward(policy, obs),
                                       "policy": functools.partial(policy, obs, 1)}
        for name in METHODS:  # the same random weights on both (build seeds them)
            (on_cpu, obs, _), (on_device, _, _) = (latency.build(setting, name, device=d) for d in ("cpu", args.device))
            worst = max(worst, parity(on_cpu, on_device, obs))
    ms = latency.interleaved_medians_ms(groups, args.repeats, blocks=min(20, args.repeats))
    figure = f"rmfp-x1 at NFE 1, ms on {args.device}: " + ", ".join(
        f"{s} {ms[(s, args.device), 'policy']:.2f}" for s in settings)
    if args.device != "cpu":
        figure += " (CPU " + ", ".join(f"{ms[(s, 'cpu'), 'policy']:.2f}" for s in settings) + ")"
    figure += f"; every method vs CPU {worst:.1g}"
    table = {s: {d: {"policy_ms": ms[(s, d), "policy"], "bare_forward_ms": ms[(s, d), "bare"]} for d in devices}
             for s in settings}
    return passed(figure, ms=table, parity=worst, threads=torch.get_num_threads())


def check_train_step(args, out):
    from policy import METHODS

    steps = {(name, args.device): train_step.make_step(name, train_step.Args(device=args.device)) for name in METHODS}
    if args.device != "cpu":
        steps["rmfp-x1", "cpu"] = train_step.make_step("rmfp-x1", train_step.Args(device="cpu"))
    ms = train_step.medians_ms(steps, args.repeats, warmup=2)
    mine = ms["rmfp-x1", args.device]
    figure = f"rmfp-x1, batch 64: {mine:.1f} ms/step on {args.device}"
    if args.device != "cpu":
        figure += f", {ms['rmfp-x1', 'cpu']:.1f} on the CPU ({ms['rmfp-x1', 'cpu'] / mine:.1f}x)"
    slowest, name = max((t, name) for (name, d), t in ms.items() if d == args.device)
    figure += f"; the slowest method on {args.device}, {name}, {slowest:.1f}"
    return passed(figure, ms_per_step={f"{name} on {d}": t for (name, d), t in ms.items()},
                  threads=torch.get_num_threads())


RUN = {"environment": check_environment, "lasa": check_lasa, "toolhang": check_toolhang,
       "torchrun": check_torchrun, "latency": check_latency, "train-step": check_train_step}


def main(argv=None):
    args = cli.parse(Args, argv, description=__doc__)
    if args.ddp_worker:
        return ddp_worker(args)
    if args.device not in ("cpu", "cuda"):
        raise ValueError(f"--device must be cuda or cpu, got {args.device!r}")
    unknown = [c for c in args.checks if c not in CHECKS]
    if unknown or args.steps < 1 or args.repeats < 1:
        raise ValueError(f"--checks must be among {', '.join(CHECKS)} (got {', '.join(unknown) or 'them'}); "
                         "--steps and --repeats at least 1")
    if args.device == "cuda" and not torch.cuda.is_available():
        print(f"error: --device cuda, but torch {torch.__version__} sees no CUDA device (its CUDA build: "
              f"{torch.version.cuda}); --device cpu checks this script on the CPU", file=sys.stderr)
        raise SystemExit(2)
    from run_control import set_threads

    set_threads(None)  # as train.py: one CPU thread while other work keeps the cores busy, else torch's default
    out, start, results = pathlib.Path(args.out), time.time(), {}
    out.mkdir(parents=True, exist_ok=True)
    print(f"{'check':<12}| {'result':<6} | figure")
    for name in tqdm([c for c in CHECKS if c in args.checks], desc="gpu_check", leave=False):
        began = time.time()
        try:
            result = RUN[name](args, out)
        except Exception as error:  # CheckFailed, a time-out or a bug: the other checks still run
            result = {"result": "FAIL", "figure": f"{type(error).__name__}: {error}"}
        results[name] = {**result, "seconds": time.time() - began}
        tqdm.write(f"{name:<12}| {result['result']:<6} | {result['figure']}")
    card = torch.cuda.get_device_name() if args.device == "cuda" else None
    record = {"device": args.device, "card": card, "steps": args.steps, "repeats": args.repeats,
              "seconds": time.time() - start, "checks": results}
    write_atomically(out / "gpu_check.json", lambda f: f.write(json.dumps(record, indent=2).encode()))
    counts = {r: sum(v["result"] == r for v in results.values()) for r in ("pass", "skip", "FAIL")}
    print(f"gpu_check on {card or args.device}: " + ", ".join(f"{n} {r}" for r, n in counts.items())
          + f" in {time.time() - start:.0f} s; {out / 'gpu_check.json'}")
    raise SystemExit(1 if counts["FAIL"] else 0)


if __name__ == "__main__":
    cli.run(main)
