"""The policy network of Sec. III-C: Diffusion Policy's conditional 1-D UNet over the chunk axis.

    h_theta(a, times | o):  a (B, Tp, D) a point of the chunk manifold,  times  n_times tensors (B,),
                            o (B, To, obs_dim) the observation stack  ->  h (B, Tp, D) in ambient coordinates.

Each time goes through its own sinusoidal embedding and MLP; the embeddings are stacked with the
encoded observation into one conditioning vector that modulates every residual block by FiLM
(per-channel scale and bias). RFMP and the diffusion baselines use one time, RMFP two (s, t); the
rest of the network is identical. The methods read h through a head (rfmp.py, rmfp.py) that maps it
onto the tangent space or the manifold.

Observations are a state stack (StateEncoder) or, in the vision settings, a dict of a state stack and
camera frame stacks: each camera has its own ResNet-18 (GroupNorm in place of BatchNorm, as Diffusion
Policy does for policies) to a 512-dimensional feature per frame, concatenated with the state
(VisionEncoder, Sec. III-C).

Symbols: Tp prediction horizon, To observation horizon, D ambient size of one action.
Exports: SinusoidalTimeEmbedding, ConditionalResidualBlock1D, ConditionalUnet1D, StateEncoder, ResNet18,
VisionEncoder, PolicyNet.
"""
import math

import torch
from torch import nn


class SinusoidalTimeEmbedding(nn.Module):
    """t (B,) in [0, 1] -> (B, dim): [sin(scale t f_k), cos(scale t f_k)], f_k from 1 down to 1e-4.

    `scale` = 100 gives times in [0, 1] the range of Diffusion Policy's 100 integer diffusion steps."""

    def __init__(self, dim, scale=100.0):
        super().__init__()
        if dim % 2 or dim < 4:
            raise ValueError(f"time embedding dim must be even and at least 4, got {dim}")
        half = dim // 2
        self.register_buffer("freqs", scale * torch.exp(-math.log(10000) * torch.arange(half) / (half - 1)),
                             persistent=False)

    def forward(self, t):
        args = t.to(self.freqs.dtype)[:, None] * self.freqs  # (B, dim/2)
        return torch.cat([args.sin(), args.cos()], -1)


class Conv1dBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish, length preserving."""

    def __init__(self, in_channels, out_channels, kernel_size, n_groups):
        super().__init__(nn.Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2),
                         nn.GroupNorm(n_groups, out_channels), nn.Mish())


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks, the first FiLM-modulated by the conditioning vector, plus a residual path."""

    def __init__(self, in_channels, out_channels, cond_dim, kernel_size, n_groups):
        super().__init__()
        self.block1 = Conv1dBlock(in_channels, out_channels, kernel_size, n_groups)
        self.block2 = Conv1dBlock(out_channels, out_channels, kernel_size, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * out_channels))
        self.residual = nn.Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()

    def forward(self, x, cond):
        """x (B, C_in, T), cond (B, cond_dim) -> (B, C_out, T)."""
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)  # (B, C_out, 1) each
        h = self.block2(scale * self.block1(x) + bias)
        return h + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """Diffusion Policy's ConditionalUnet1D with `n_times` time inputs.

    The chunk axis is halved after every level but the last, so Tp must be a multiple of
    2 ** (len(down_dims) - 1)."""

    def __init__(self, action_dim, cond_dim, n_times=1, down_dims=(256, 512, 1024), kernel_size=5, n_groups=8,
                 time_embed_dim=256, time_scale=100.0):
        super().__init__()
        self.n_times, self.n_levels = n_times, len(down_dims)
        self.time_encoders = nn.ModuleList(
            nn.Sequential(SinusoidalTimeEmbedding(time_embed_dim, time_scale), nn.Linear(time_embed_dim, 4 * time_embed_dim),
                          nn.Mish(), nn.Linear(4 * time_embed_dim, time_embed_dim))
            for _ in range(n_times))
        film_dim = n_times * time_embed_dim + cond_dim

        def block(c_in, c_out):
            return ConditionalResidualBlock1D(c_in, c_out, film_dim, kernel_size, n_groups)

        widths = [action_dim, *down_dims]
        self.down = nn.ModuleList()
        for level, (c_in, c_out) in enumerate(zip(widths[:-1], widths[1:])):
            last = level == self.n_levels - 1
            self.down.append(nn.ModuleList([block(c_in, c_out), block(c_out, c_out),
                                            nn.Identity() if last else nn.Conv1d(c_out, c_out, 3, stride=2, padding=1)]))
        self.mid = nn.ModuleList([block(down_dims[-1], down_dims[-1]), block(down_dims[-1], down_dims[-1])])
        # Every up level undoes one halving; as in Diffusion Policy, the first level's skip goes unused.
        self.up = nn.ModuleList(
            nn.ModuleList([block(2 * c_in, c_out), block(c_out, c_out), nn.ConvTranspose1d(c_out, c_out, 4, stride=2, padding=1)])
            for c_out, c_in in reversed(list(zip(down_dims[:-1], down_dims[1:]))))
        self.final = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
                                   nn.Conv1d(down_dims[0], action_dim, 1))

    def forward(self, a, times, cond=None):
        """a (B, Tp, D), times: n_times tensors (B,), cond (B, cond_dim) or None -> (B, Tp, D)."""
        if len(times) != self.n_times:
            raise ValueError(f"this network takes {self.n_times} time input(s), got {len(times)}")
        stride = 2 ** (self.n_levels - 1)
        if a.shape[1] % stride:
            raise ValueError(f"chunk length Tp = {a.shape[1]} must be a multiple of {stride} for {self.n_levels} levels")
        features = [enc(t.expand(a.shape[0])) for enc, t in zip(self.time_encoders, times)]
        film = torch.cat(features + ([cond] if cond is not None else []), -1)  # (B, film_dim)
        x = a.transpose(1, 2)  # (B, D, Tp)
        skips = []
        for res1, res2, downsample in self.down:
            x = res2(res1(x, film), film)
            skips.append(x)
            x = downsample(x)
        for res in self.mid:
            x = res(x, film)
        for res1, res2, upsample in self.up:
            x = upsample(res2(res1(torch.cat([x, skips.pop()], 1), film), film))
        return self.final(x).transpose(1, 2)


class StateEncoder(nn.Module):
    """State observations enter as the flattened observation stack: (B, To, obs_dim) -> (B, To * obs_dim)."""

    def __init__(self, obs_dim, obs_horizon):
        super().__init__()
        self.obs_dim, self.obs_horizon, self.out_dim = obs_dim, obs_horizon, obs_dim * obs_horizon

    def forward(self, obs):
        if obs.shape[1:] != (self.obs_horizon, self.obs_dim):
            raise ValueError(f"observation stack must be (B, {self.obs_horizon}, {self.obs_dim}), got {tuple(obs.shape)}")
        return obs.flatten(1)


def group_norm(channels):
    """Diffusion Policy's replacement of BatchNorm in its ResNets: GroupNorm with 16 channels per group."""
    return nn.GroupNorm(channels // 16, channels)


class BasicBlock(nn.Module):
    """ResNet's basic block: two 3 x 3 convolutions and a shortcut (1 x 1 and strided where the shape changes)."""

    def __init__(self, in_channels, out_channels, stride):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride, 1, bias=False)
        self.norm1 = group_norm(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, 1, 1, bias=False)
        self.norm2 = group_norm(out_channels)
        self.shortcut = nn.Identity() if stride == 1 and in_channels == out_channels else nn.Sequential(
            nn.Conv2d(in_channels, out_channels, 1, stride, bias=False), group_norm(out_channels))

    def forward(self, x):
        h = torch.relu(self.norm1(self.conv1(x)))
        return torch.relu(self.norm2(self.conv2(h)) + self.shortcut(x))


class ResNet18(nn.Module):
    """ResNet-18 (He et al. 2016) up to its global average pool: (B, 3, H, W) in [0, 1] -> (B, 512).

    The torchvision architecture (7 x 7 stem, max pool, four stages of two basic blocks at 64, 128, 256,
    512 channels) written out here, with GroupNorm for BatchNorm and random initialisation."""

    out_dim = 512

    def __init__(self):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, 64, 7, 2, 3, bias=False), group_norm(64), nn.ReLU(),
                                  nn.MaxPool2d(3, 2, 1))
        stages, width = [], 64
        for out, stride in ((64, 1), (128, 2), (256, 2), (512, 2)):
            stages += [BasicBlock(width, out, stride), BasicBlock(out, out, 1)]
            width = out
        self.stages = nn.Sequential(*stages)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x):
        return self.stages(self.stem(x)).mean((2, 3))


class VisionEncoder(nn.Module):
    """A state stack and camera frame stacks -> one conditioning vector.

    obs = {"state": (B, To, state_dim), camera: (B, To, H, W, 3) uint8 (or floats in [0, 255]), ...}
    -> (B, To * (state_dim + 512 * n_cameras)): every frame of every camera through that camera's ResNet-18,
    then per frame the state and the features side by side, flattened over the stack."""

    def __init__(self, state_dim, obs_horizon, cameras):
        super().__init__()
        self.state_dim, self.obs_horizon = state_dim, obs_horizon
        self.cameras = {name: tuple(shape) for name, shape in cameras.items()}  # name -> (H, W)
        if not self.cameras:
            raise ValueError("VisionEncoder needs at least one camera; use StateEncoder for state observations")
        self.nets = nn.ModuleDict({name: ResNet18() for name in self.cameras})
        self.out_dim = obs_horizon * (state_dim + ResNet18.out_dim * len(self.cameras))

    def forward(self, obs):
        missing = {"state", *self.cameras} - set(obs)
        if missing:
            raise ValueError(f"observation has no {', '.join(sorted(missing))} (expected state and cameras "
                             f"{', '.join(self.cameras)})")
        state = obs["state"]
        batch = state.shape[0]
        if state.shape[1:] != (self.obs_horizon, self.state_dim):
            raise ValueError(f"obs['state'] must be (B, {self.obs_horizon}, {self.state_dim}), got {tuple(state.shape)}")
        parts = [state]
        for name, net in self.nets.items():
            frames = obs[name]
            if frames.shape != (batch, self.obs_horizon, *self.cameras[name], 3):
                raise ValueError(f"obs[{name!r}] must be (B, {self.obs_horizon}, {', '.join(map(str, self.cameras[name]))}, 3) "
                                 f"frames, got {tuple(frames.shape)}")
            x = frames.flatten(0, 1).permute(0, 3, 1, 2).to(state.dtype) / 255  # (B * To, 3, H, W)
            parts.append(net(x).unflatten(0, (batch, self.obs_horizon)))
        return torch.cat(parts, -1).flatten(1)


class PolicyNet(nn.Module):
    """enc_theta and h_theta together: encode(o) -> c once per batch, then forward(a, times, c) per NFE."""

    def __init__(self, action_dim, encoder, n_times, **unet_kwargs):
        super().__init__()
        self.encoder = encoder
        self.unet = ConditionalUnet1D(action_dim, encoder.out_dim, n_times, **unet_kwargs)

    def encode(self, obs):
        return self.encoder(obs)

    def forward(self, a, times, cond):
        return self.unet(a, times, cond)
