"""Executing consecutive chunks on the action manifold (deployment; the paper executes each chunk as it comes).

A task calls its policy every Ta steps for a chunk of Tp actions and executes the first Ta. The previous
chunk's unexecuted continuation prev[Ta:] and the first L = Tp - Ta actions of the new chunk then name
actions for the same steps. ChunkExecutor wraps any policy (Policy, export.OnnxPolicy, deploy.client's
PolicyClient) with the same call, policy(obs) -> chunk, and keeps the previous chunk:

    blend        the overlap is blended on M: the j-th shared step becomes the point at w_j of the geodesic
                 from prev[Ta + j] to new[j], w_j = (j + 1) / (L + 1), so that the executed path leaves the
                 old plan continuously and reaches the new one. On a product manifold the geodesic is the
                 geodesic of each factor (slerp on spheres, linear interpolation on Euclidean factors); it is the
                 weighted Frechet mean of the two points with weights 1 - w_j and w_j. Never ambient averages.
    candidates   K > 1 draws K prior samples a_0 for each observation (one batched call at the policy's NFE)
                 and keeps the candidate nearest, in geodesic distance on A^L, to the previous continuation.

The first call of an episode has no previous chunk and executes the policy's chunk (candidate 0). A call whose
batch size differs from the previous one starts afresh (its rows may be other episodes); reset() does the same.

Exports: blend_weights, blend, overlap_distance, ChunkExecutor.
"""
import numpy as np
import torch

from manifolds import Power


def blend_weights(overlap, dtype=torch.float64):
    """w_j = (j + 1) / (L + 1) for j = 0..L-1: the weight of the new chunk at each shared step, rising."""
    return torch.arange(1, overlap + 1, dtype=dtype) / (overlap + 1)


def blend(action_manifold, old, new, weights):
    """The points at `weights` along the geodesics from old to new: old, new (..., L, D), weights (L,) -> (..., L, D).
    weight 0 gives old, 1 gives new."""
    point, _ = action_manifold.geodesic(old, new, weights[:, None].to(old.dtype))
    return point


def overlap_distance(action_manifold, continuation, candidates):
    """Geodesic distance on A^L between each candidate's first L actions and the continuation:
    continuation (B, L, D), candidates (B, K, Tp, D) -> (B, K)."""
    overlap = continuation.shape[-2]
    return Power(action_manifold, overlap).dist(candidates[..., :overlap, :], continuation[:, None])


def repeat_rows(obs, k):
    """Each row of an observation (array or dict of arrays) k times in a row: (B, ...) -> (B * k, ...)."""
    if isinstance(obs, dict):
        return {key: np.repeat(np.asarray(value), k, axis=0) for key, value in obs.items()}
    return np.repeat(np.asarray(obs), k, axis=0)


class ChunkExecutor:
    """policy(obs) -> chunk with the previous chunk remembered: blending on M and/or choosing among K candidates."""

    def __init__(self, policy, action_manifold, action_horizon, blend=True, candidates=1, nfe=1, generator=None):
        if candidates < 1:
            raise ValueError(f"candidates must be at least 1, got {candidates}")
        if action_horizon < 1:
            raise ValueError(f"action_horizon (Ta) must be at least 1, got {action_horizon}")
        self.policy, self.manifold, self.Ta = policy, action_manifold, action_horizon
        self.blend, self.candidates, self.nfe, self.generator = blend, candidates, nfe, generator
        self.previous = None  # (B, Tp, D) float64, the chunk returned last

    def reset(self):
        self.previous = None

    def __call__(self, obs):
        state = obs["state"] if isinstance(obs, dict) else obs
        batch, k = len(state), self.candidates
        drawn = self.policy(repeat_rows(obs, k) if k > 1 else obs, self.nfe, self.generator)
        drawn = torch.as_tensor(np.asarray(drawn), dtype=torch.float64)  # (B * K, Tp, D)
        drawn = drawn.reshape(batch, k, *drawn.shape[1:])
        tp = drawn.shape[2]
        if tp <= self.Ta:
            raise ValueError(f"chunks of Tp = {tp} actions do not overlap when Ta = {self.Ta} are executed")
        if self.previous is None or len(self.previous) != batch:
            chunk = drawn[:, 0]
        else:
            continuation = self.previous[:, self.Ta:]  # (B, L, D)
            nearest = overlap_distance(self.manifold, continuation, drawn).argmin(1)  # (B,)
            chunk = drawn[torch.arange(batch), nearest]
            if self.blend:
                overlap = continuation.shape[1]
                chunk = torch.cat([blend(self.manifold, continuation, chunk[:, :overlap], blend_weights(overlap)),
                                   chunk[:, overlap:]], 1)
        self.previous = chunk
        return chunk.numpy()
