"""Exp and Log of the sphere S^3 on a batch of chunks: ours (manifolds.py) beside geoopt's Sphere, in one run.

    python -m benchmarks.manifold_speed [--batch 256 16] [--dtype float32] [--repeats 300] [--threads 1]
                                        [--baseline /tmp/manifolds_old.py]

Points x, y are uniform on S^3, shaped (*batch, 4), and v = Log_x(y). The rows time Exp_x(v), Log_x(y) and
Exp_x(Log_x(y)) without autograd, then one forward and backward pass of Exp_x(Log_x(y) / 2) with y requiring a
gradient (as training differentiates Log). Medians in microseconds over --repeats rounds; a round calls every
row of every implementation once, the implementations in turn, so that drift of the machine hits all alike.
--baseline adds a column for another copy of manifolds.py (an older commit, say) and its ratio to ours. geoopt is
optional (pip install geoopt): without it, its column is left out with a message.
"""
import dataclasses
import importlib.util
import statistics
import time

import torch

import cli
import manifolds


@dataclasses.dataclass
class Args:
    batch: tuple[int, ...] = (256, 16)
    """the leading axes of the points (batch, horizon)"""
    dtype: str = "float32"
    """float32 or float64"""
    repeats: int = 300
    """timed rounds; each calls every row of every implementation once"""
    warmup: int = 20
    """untimed rounds before them"""
    threads: int = 1
    """torch CPU threads (0: torch's default)"""
    baseline: str = ""
    """path of another manifolds.py to time beside ours (empty: none)"""


def load_module(path, name):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def rows(exp, log, x, y, v):
    """{row name: a call} for one implementation's exp(x, v) and log(x, y)."""
    def backward():
        target = y.detach().requires_grad_()
        exp(x, log(x, target) / 2).sum().backward()

    def no_grad(f):
        def call():
            with torch.no_grad():
                f()
        return call
    return {"Exp": no_grad(lambda: exp(x, v)), "Log": no_grad(lambda: log(x, y)),
            "Exp(Log)": no_grad(lambda: exp(x, log(x, y))), "Exp(Log/2) fwd+bwd": backward}


def interleaved_medians_us(implementations, repeats, warmup):
    """{(implementation, row): median microseconds}; every round runs all rows of all implementations."""
    times = {(name, row): [] for name, calls in implementations.items() for row in calls}
    names = list(implementations)
    for round_ in range(warmup + repeats):
        for name in names[round_ % len(names):] + names[:round_ % len(names)]:  # rotate who goes first
            for row, call in implementations[name].items():
                start = time.perf_counter()
                call()
                if round_ >= warmup:
                    times[name, row].append(time.perf_counter() - start)
    return {key: 1e6 * statistics.median(t) for key, t in times.items()}


def main(argv=None):
    args = cli.parse(Args, argv, description=__doc__)
    if args.threads:
        torch.set_num_threads(args.threads)
    dtype = {"float32": torch.float32, "float64": torch.float64}[args.dtype]
    gen = torch.Generator().manual_seed(0)
    sphere = manifolds.Sphere(3)
    x, y = (sphere.proj(torch.randn(*args.batch, 4, dtype=dtype, generator=gen)) for _ in range(2))
    v = sphere.log(x, y)
    implementations = {"ours": rows(sphere.exp, sphere.log, x, y, v)}
    if args.baseline:
        old = load_module(args.baseline, "baseline_manifolds").Sphere(3)
        implementations["baseline"] = rows(old.exp, old.log, x, y, v)
    try:
        import geoopt
        theirs = geoopt.Sphere()
        implementations["geoopt"] = rows(theirs.expmap, theirs.logmap, x, y, v)
    except ImportError:
        print("geoopt is not installed (pip install geoopt): its column is left out")
    us = interleaved_medians_us(implementations, args.repeats, args.warmup)

    others = [name for name in implementations if name != "ours"]
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, points {(*args.batch, 4)} {args.dtype}; "
          f"median of {args.repeats} rounds, microseconds")
    print(f"{'':<20}|{'ours':>9} |" + "".join(f"{name:>9} |{'ours/' + name:>14} |" for name in others))
    for row in implementations["ours"]:
        print(f"{row:<20}|{us['ours', row]:9.1f} |"
              + "".join(f"{us[name, row]:9.1f} |{us['ours', row] / us[name, row]:14.2f} |" for name in others))


if __name__ == "__main__":
    cli.run(main)
