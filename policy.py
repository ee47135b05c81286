"""A trained policy and its checkpoint: train.py writes it; eval.py, the benchmarks and the robot read it.

    policy(o, nfe) -> chunk:  o (B, To, obs_dim) the observation stack  ->  (B, Tp, D) on A^Tp
    normalise o with the training statistics, encode it once, draw the sampler's start (a_0 ~ rho_0 on
    A^Tp for the flows, the forward process's terminal law for the diffusion methods) and run the
    method's sampler with `nfe` network evaluations.
    With cameras, o is a dict: {"state": (B, To, obs_dim), camera: (B, To, H, W, 3) uint8 frames, ...};
    only the state is normalised, the encoder (nets.VisionEncoder) scales the frames.

The checkpoint on disk (config.json and model.safetensors, written atomically) is checkpoint.py's;
`policy_from_checkpoint` and `Policy.from_pretrained` rebuild the policy from it alone.

Exports: METHODS, PAPER_NAMES, make_method, as_observation, select, Normalizer, Policy, build_net,
policy_from_checkpoint, and checkpoint.py's save_checkpoint and load_checkpoint.
"""
import numpy as np
import torch

import rdp
import recipes
import rfmp
import rmfp
from checkpoint import load_checkpoint, save_checkpoint  # noqa: F401 (exported)
from manifolds import Power, manifold_from_repr
from priors import make_prior
from nets import PolicyNet, StateEncoder, VisionEncoder


METHODS = {  # name -> constructor(chunk manifold, settings: the keyword arguments of make_method)
    "rfmp": lambda M, o: rfmp.RFMP(M),
    "rmfp-v": lambda M, o: rmfp.RMFP(M, "v", o["lambda_anchor"], o["lambda_semi"],
                                     weight_velocity=o["weight_velocity"]),
    "rmfp-x1": lambda M, o: rmfp.RMFP(M, "x1", o["lambda_anchor"], o["lambda_semi"]),
    "rdp-eps": lambda M, o: rdp.RDP(M, "eps", o["centers"], o["spacing"]),
    "rdp-x": lambda M, o: rdp.RDP(M, "x", o["centers"], o["spacing"]),
    "dp": lambda M, o: rdp.DP(M, o["spacing"]),
}

PAPER_NAMES = {"rfmp": "RFM", "rmfp-v": "RMF-v", "rmfp-x1": "RMF-x1", "rdp-eps": "RDP-eps", "rdp-x": "RDP-x",
               "dp": "DP"}  # as the paper's tables print them


def make_method(name, chunk_manifold, lambda_anchor=1.0, lambda_semi=1.0, centers=(), weight_velocity=False,
                spacing="leading"):
    """A method by name. `centers`: the Frechet means of the spherical factors (sphere_means); `weight_velocity`:
    the pole weight on RMF-v's losses too (rmfp.RMFP); `spacing`: the diffusion methods' DDIM grid (rdp)."""
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; choose one of {', '.join(METHODS)}")
    return METHODS[name](chunk_manifold, {"lambda_anchor": lambda_anchor, "lambda_semi": lambda_semi,
                                          "centers": centers, "weight_velocity": weight_velocity, "spacing": spacing})


def as_observation(obs, dtype=torch.float32):
    """An observation stack as torch: an array becomes a `dtype` tensor; a dict keeps its camera frames'
    dtype (uint8) and makes its "state" a `dtype` tensor."""
    if not isinstance(obs, dict):
        return torch.as_tensor(obs, dtype=dtype)
    if "state" not in obs:
        raise ValueError(f"a camera observation needs a 'state' entry (proprioception), got keys {sorted(obs)}")
    return {k: torch.as_tensor(v, dtype=dtype) if k == "state" else torch.as_tensor(v) for k, v in obs.items()}


def select(obs, index=slice(None), device=None):
    """obs[index] (on `device`), for a tensor or a dict of tensors."""
    if isinstance(obs, dict):
        return {k: v[index].to(device) for k, v in obs.items()}
    return obs[index].to(device)


class Normalizer:
    """z-scores per state coordinate, with the statistics of the training observations; camera frames pass."""

    def __init__(self, mean, std):
        self.mean, self.std = mean, std

    @classmethod
    def fit(cls, obs):
        state = obs["state"] if isinstance(obs, dict) else obs
        flat = state.reshape(-1, state.shape[-1])
        return cls(flat.mean(0), flat.std(0).clamp_min(1e-6))

    def __call__(self, obs):
        if isinstance(obs, dict):
            return {**obs, "state": (obs["state"] - self.mean) / self.std}
        return (obs - self.mean) / self.std

    def state_dict(self):
        return {"mean": self.mean, "std": self.std}


class Policy:
    """A network, its method and prior, and the observation normaliser: observations in, chunks out."""

    def __init__(self, net, method, prior, normalizer, horizon):
        self.net, self.method, self.prior, self.normalizer, self.horizon = net.eval(), method, prior, normalizer, horizon

    @torch.inference_mode()
    def __call__(self, obs, nfe=1, generator=None):
        """obs (B, To, obs_dim) or a dict with cameras, numpy or torch -> chunk (B, Tp, D) of the same kind."""
        as_numpy = isinstance(obs["state"] if isinstance(obs, dict) else obs, np.ndarray)
        device = self.normalizer.mean.device  # the network's (see to)
        o = select(as_observation(obs, self.normalizer.mean.dtype), device=device)
        cond = self.net.encode(self.normalizer(o))
        # a_0 is drawn on the CPU (where `generator` lives), so a seed gives the same chunks on every device
        a0 = self.method.initial_point(self.prior, (cond.shape[0], self.horizon), generator).to(device)
        chunk = self.method.sample(self.net, a0, cond, nfe)
        return chunk.double().cpu().numpy() if as_numpy else chunk

    def to(self, device):
        """Run on `device` (e.g. "cuda"): the network and the normaliser's statistics move there; observations are
        moved there at each call, and numpy chunks come back from it."""
        self.net.to(device)
        self.normalizer = Normalizer(self.normalizer.mean.to(device), self.normalizer.std.to(device))
        return self

    @classmethod
    def from_pretrained(cls, path, ema=True):
        """The policy of a checkpoint folder (or run folder) from its config.json and model.safetensors alone."""
        return policy_from_checkpoint(load_checkpoint(path, training=not ema), ema=ema)

    def compile(self, **options):
        """Put the network under torch.compile, for deployment: the first calls pay the compilation (tens of
        seconds on CPU), later ones run faster; benchmarks/latency.py --compile measures by how much."""
        self.net = torch.compile(self.net, **options)
        return self


def build_net(spec):
    """The PolicyNet described by a checkpoint's 'net' entry (with a "cameras" entry {name: (H, W)} in the
    vision settings; a "velocity_skip" entry wraps it in recipes.VelocitySkip)."""
    spec = dict(spec)
    obs_dim, obs_horizon, cameras = spec.pop("obs_dim"), spec.pop("obs_horizon"), spec.pop("cameras", None)
    skip = spec.pop("velocity_skip", None)
    encoder = VisionEncoder(obs_dim, obs_horizon, cameras) if cameras else StateEncoder(obs_dim, obs_horizon)
    net = PolicyNet(spec.pop("action_dim"), encoder, spec.pop("n_times"), **spec)
    if skip is not None:  # train.py --velocity-skip
        return recipes.VelocitySkip(net, manifold_from_repr(skip["manifold"]), skip["center"], skip.get("spread"))
    return net


def policy_from_checkpoint(checkpoint, ema=True, spacing=None):
    """Rebuild the policy (with the EMA weights unless ema=False) from a checkpoint dict alone; `spacing` replaces
    the diffusion methods' DDIM grid of the checkpoint."""
    config = checkpoint["config"]
    action_manifold = manifold_from_repr(checkpoint["manifold"])
    horizon = checkpoint["horizons"]["prediction"]
    prior_spec = checkpoint["prior"]
    method = make_method(config["method"], Power(action_manifold, horizon), config["lambda_anchor"],
                         config["lambda_semi"], prior_spec["means"], config["weight_velocity"],
                         spacing or config["ddim_spacing"])
    net = build_net(checkpoint["net"])
    net.load_state_dict(checkpoint["ema" if ema else "model"])
    prior = make_prior(action_manifold, sphere=prior_spec["sphere"], scale=prior_spec["scale"], means=prior_spec["means"])
    return Policy(net, method, prior, Normalizer(**checkpoint["normalizer"]), horizon)
