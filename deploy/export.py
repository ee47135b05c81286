"""Export a trained policy as one ONNX graph: python -m deploy.export --ckpt runs/<run>/ckpt --out policy.onnx [--nfe 1].

The graph is the whole policy call of policy.Policy: the observation normalisation, the encoder, the method's
sampler (its network evaluations, the head and the manifold maps) and the chunk on A^Tp out. Chunks are learnt
on the manifold in the task's own coordinates, so there is no action scale to undo. The sampler's start a_0
is an input, so that the caller controls the randomness; OnnxPolicy draws it from the prior described in the
file's metadata, exactly as Policy does, and answers policy(obs, nfe, generator) like Policy.

    inputs   "state"  (B, To, obs_dim) float32     the observation stack (the proprioception with cameras)
             camera   (B, To, H, W, 3) uint8       one input per camera of a vision policy, by its name
             "a0"     (B, Tp, D) float32           the sampler's start (method.initial_point)
    output   "chunk"  (B, Tp, D) float32           on A^Tp

--nfe K: every sampler here is deterministic given a_0 (flow-map jumps, exponential-map Euler steps, DDIM with
eta = 0 for RDP and DP), so the K evaluations are unrolled into the graph, K copies of the network's operators
on shared weights (K = 1, the default, is RMFP's policy). A sampler that cannot be traced into one graph, one
that branches in Python on the values of its tensors, is refused with the reason and the line that branches
(none of this project's today: Sphere.log skips its value test while a graph is traced). The ONNX model
records the checkpoint's method, manifold, prior, horizons and cameras, the NFE and the normaliser's statistics
(which deploy/serve.py bounds states by), in its metadata ("rmfp" key, JSON).

Exports: Args, PolicyGraph, metadata, example_observation, export_policy, onnx_session, OnnxPolicy, main.
"""
import contextlib
import dataclasses
import io
import json
import logging
import pathlib
import re
import warnings

import numpy as np
import torch

import cli
from checkpoint import find_checkpoint, load_checkpoint
from manifolds import Power, manifold_from_repr
from priors import make_prior
from policy import make_method, policy_from_checkpoint

OPSET = 18  # GroupNormalization and Mish are single operators from opset 18 on


@dataclasses.dataclass
class Args:
    ckpt: str = ""
    """checkpoint to export: a ckpt folder, a run folder or a former ckpt.pt"""
    out: str = "policy.onnx"
    """where to write the ONNX model"""
    nfe: int = 1
    """network evaluations unrolled into the graph"""
    raw: bool = False
    """export the raw weights instead of their exponential moving average"""
    optimize: bool = False
    """also run onnxscript's graph optimiser (a tidier file; onnxruntime optimises the graph itself at load, and the
    latency is the same here)"""
    check: bool = True
    """run the written model once with onnxruntime against the PyTorch policy and print the largest difference"""


class PolicyGraph(torch.nn.Module):
    """Policy.__call__ at a fixed NFE as one module: forward(state, *camera frames, a0) -> chunk."""

    def __init__(self, policy, nfe):
        super().__init__()
        self.net, self.method, self.nfe = policy.net, policy.method, nfe
        self.cameras = tuple(getattr(policy.net.encoder, "cameras", {}))
        self.register_buffer("obs_mean", policy.normalizer.mean.detach().clone())
        self.register_buffer("obs_std", policy.normalizer.std.detach().clone())

    def forward(self, state, *frames_and_a0):
        *frames, a0 = frames_and_a0
        state = (state - self.obs_mean) / self.obs_std
        obs = {"state": state, **dict(zip(self.cameras, frames))} if self.cameras else state
        return self.method.sample(self.net, a0, self.net.encode(obs), self.nfe)


def metadata(checkpoint, nfe):
    """What OnnxPolicy needs beside the graph, from a checkpoint dict: method, manifold, prior, horizons, cameras."""
    config = checkpoint["config"]
    prior = checkpoint["prior"]
    return {"method": config["method"], "task": config.get("task"), "lambda_anchor": config["lambda_anchor"],
            "lambda_semi": config["lambda_semi"], "manifold": checkpoint["manifold"], "nfe": nfe,
            "prior": {"sphere": prior["sphere"], "scale": prior["scale"],
                      "means": [torch.as_tensor(m).tolist() for m in prior["means"]]},
            "horizons": checkpoint["horizons"], "obs_dim": checkpoint["net"]["obs_dim"],
            "cameras": {k: list(v) for k, v in (checkpoint["net"].get("cameras") or {}).items()}, "step": checkpoint["step"]}


def example_observation(policy, batch=2, seed=0):
    """A random observation the policy accepts (numpy): states about the training statistics, random frames."""
    encoder, rng = policy.net.encoder, np.random.default_rng(seed)
    obs_dim = getattr(encoder, "state_dim", getattr(encoder, "obs_dim", None))
    mean, std = policy.normalizer.mean.numpy(), policy.normalizer.std.numpy()
    state = (mean + std * rng.normal(size=(batch, encoder.obs_horizon, obs_dim))).astype(np.float32)
    cameras = getattr(encoder, "cameras", {})
    if not cameras:
        return state
    return {"state": state, **{name: rng.integers(0, 256, (batch, encoder.obs_horizon, *size, 3), dtype=np.uint8)
                               for name, size in cameras.items()}}


def example_inputs(policy, batch=2):
    """Inputs of the traced call (batch 2, so that the batch axis stays free)."""
    obs = example_observation(policy, batch)
    frames = [torch.from_numpy(obs[name]) for name in getattr(policy.net.encoder, "cameras", {})]
    state = torch.from_numpy(obs["state"] if isinstance(obs, dict) else obs)
    a0 = policy.method.initial_point(policy.prior, (batch, policy.horizon), torch.Generator().manual_seed(0))
    return (state, *frames, a0)


def tracing_failure(error):
    """The first line of the innermost cause of a failed export, with the line of our code that raised it."""
    cause = error
    while cause.__cause__ is not None:
        cause = cause.__cause__
    text = str(cause)
    first = (text.strip().splitlines() or [type(cause).__name__])[0]
    where = re.search(r'The following call raised this error:\s*File "([^"]+)", line (\d+), in (\w+)\s*\n\s*(.+)', text)
    if where:
        file, line, function, code = where.groups()
        first += f" (a branch on a tensor's value: {pathlib.Path(file).name}:{line} in {function}: {code.strip()})"
    return first


def export_policy(policy, path, nfe=1, meta=None, optimize=False):
    """Write `policy` at `nfe` as one ONNX graph at `path` (opset 18, batch axis free); returns the path."""
    if nfe < 1:
        raise ValueError(f"--nfe must be at least 1, got {nfe}")
    graph = PolicyGraph(policy, nfe).eval()
    inputs = example_inputs(policy)
    names = ["state", *graph.cameras, "a0"]
    batch = torch.export.Dim("batch", min=1)
    dynamic = ({0: batch}, tuple({0: batch} for _ in inputs[1:]))  # forward(state, *frames_and_a0)
    chatter = io.StringIO()  # the exporter's notes, and its dump of the traced graph when tracing fails
    with warnings.catch_warnings(), torch.no_grad(), contextlib.redirect_stdout(chatter), \
            contextlib.redirect_stderr(chatter):
        warnings.simplefilter("ignore")
        logging.disable(logging.WARNING)
        try:
            program = torch.onnx.export(graph, inputs, dynamo=True, opset_version=OPSET, input_names=names,
                                        output_names=["chunk"], dynamic_shapes=dynamic, optimize=optimize,
                                        verbose=False)
        except Exception as error:
            raise ValueError(f"the {type(policy.method).__name__} sampler at --nfe {nfe} could not be traced into one "
                             f"graph: {tracing_failure(error)}") from None
        finally:
            logging.disable(logging.NOTSET)
    model = program.model_proto
    if meta is not None:
        # the normaliser's statistics too, which the graph holds as constants: a server bounds z-scores with them
        statistics = {k: getattr(policy.normalizer, k).tolist() for k in ("mean", "std")}
        entry = model.metadata_props.add()
        entry.key, entry.value = "rmfp", json.dumps({**meta, "normalizer": statistics})
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    import onnx
    onnx.save(model, str(path))
    return path


def onnx_session(path, threads=0):
    """An onnxruntime CPU session of `path` with `threads` intra-op threads (0: onnxruntime's default)."""
    import onnxruntime

    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = onnxruntime.ExecutionMode.ORT_SEQUENTIAL
    # Idle worker threads sleep instead of spinning: spinning ones take the cores from whatever runs next (the
    # control loop, PyTorch), which on 2 cores made the next PyTorch forward 2 to 3 times slower.
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


class OnnxPolicy:
    """An exported policy under onnxruntime, called as Policy: policy(obs, nfe=None, generator=None) -> chunk.

    obs: (B, To, obs_dim), or {"state": ..., camera: (B, To, H, W, 3) uint8, ...}, numpy or torch; the chunk
    comes back as numpy float64 (B, Tp, D). a_0 is drawn from the prior of the metadata with `generator`, the
    draw Policy makes; `nfe` must be the exported one (or None)."""

    def __init__(self, path, threads=0):
        self.session = onnx_session(path, threads)
        props = self.session.get_modelmeta().custom_metadata_map
        if "rmfp" not in props:
            raise ValueError(f"{path} is not a policy written by deploy/export.py (no 'rmfp' metadata)")
        self.meta = meta = json.loads(props["rmfp"])
        action = manifold_from_repr(meta["manifold"])
        self.horizon, self.nfe = meta["horizons"]["prediction"], meta["nfe"]
        means = [torch.tensor(m, dtype=torch.float32) for m in meta["prior"]["means"]]
        self.method = make_method(meta["method"], Power(action, self.horizon), meta["lambda_anchor"],
                                  meta["lambda_semi"], means)
        self.prior = make_prior(action, sphere=meta["prior"]["sphere"], scale=meta["prior"]["scale"], means=means)
        self.cameras = tuple(meta["cameras"])
        self.inputs = [i.name for i in self.session.get_inputs()]

    def initial_point(self, batch, generator=None):
        """a_0 (batch, Tp, D) float32 numpy, drawn as Policy draws it."""
        return self.method.initial_point(self.prior, (batch, self.horizon), generator).numpy().astype(np.float32)

    def run(self, obs, a0):
        """The graph on an observation (array or dict, numpy) and a given a_0 -> chunk float32 (B, Tp, D)."""
        state = obs["state"] if isinstance(obs, dict) else obs
        feed = {"state": np.ascontiguousarray(state, np.float32), "a0": np.ascontiguousarray(a0, np.float32)}
        for name in self.cameras:
            if not isinstance(obs, dict) or name not in obs:
                raise ValueError(f"this policy sees cameras {', '.join(self.cameras)}: obs needs a {name!r} entry")
            feed[name] = np.ascontiguousarray(obs[name], np.uint8)
        return self.session.run(["chunk"], feed)[0]

    def __call__(self, obs, nfe=None, generator=None):
        if nfe is not None and nfe != self.nfe:
            raise ValueError(f"this graph was exported at --nfe {self.nfe}, not {nfe}; export it again with --nfe {nfe}")
        as_torch = isinstance(obs["state"] if isinstance(obs, dict) else obs, torch.Tensor)
        if as_torch:
            obs = {k: v.numpy() for k, v in obs.items()} if isinstance(obs, dict) else obs.numpy()
        state = obs["state"] if isinstance(obs, dict) else obs
        chunk = self.run(obs, self.initial_point(np.shape(state)[0], generator))
        return torch.from_numpy(chunk) if as_torch else chunk.astype(np.float64)


def main(argv=None):
    args = cli.parse(Args, argv, description=__doc__)
    if not args.ckpt:
        raise ValueError("--ckpt is required: the checkpoint (or run folder) to export")
    path = find_checkpoint(args.ckpt)
    checkpoint = load_checkpoint(path, training=args.raw)
    policy = policy_from_checkpoint(checkpoint, ema=not args.raw)
    out = export_policy(policy, args.out, args.nfe, metadata(checkpoint, args.nfe), args.optimize)
    print(f"{path} ({checkpoint['config']['method']}, step {checkpoint['step']}) at NFE {args.nfe}: {out}")
    if args.check:
        obs = example_observation(policy, batch=3, seed=1)
        exported = OnnxPolicy(out)(obs, args.nfe, torch.Generator().manual_seed(0))
        error = np.abs(exported - policy(obs, args.nfe, torch.Generator().manual_seed(0))).max()
        print(f"onnxruntime against PyTorch on a batch of 3: largest difference {error:.2e}")
    return out


if __name__ == "__main__":
    cli.run(main)
