"""deploy/blending.py: the geodesic blend's identities (endpoints, distance fractions, the weighted Frechet mean's first-order
condition, linear interpolation on Euclidean factors) and ChunkExecutor's blending and choice among candidates."""
import numpy as np
import pytest
import torch

from deploy import blending
from manifolds import Euclidean, Power, Product, Sphere
from priors import make_prior
from policy import Normalizer, Policy, build_net, make_method

KITCHEN = Product(Euclidean(3), Sphere(3), Euclidean(2))


def points(manifold, shape, seed):
    generator = torch.Generator().manual_seed(seed)
    return manifold.proj(torch.randn(*shape, manifold.ambient_dim, generator=generator, dtype=torch.float64))


@pytest.mark.parametrize("manifold", [Sphere(2), KITCHEN, Euclidean(4)], ids=repr)
def test_blend_weights_zero_and_one_give_the_endpoints(manifold):
    old, new = points(manifold, (3, 8), 0), points(manifold, (3, 8), 1)
    assert torch.allclose(blending.blend(manifold, old, new, torch.zeros(8, dtype=torch.float64)), old, atol=1e-12)
    assert torch.allclose(blending.blend(manifold, old, new, torch.ones(8, dtype=torch.float64)), new, atol=1e-12)


@pytest.mark.parametrize("factor", [Sphere(2), Sphere(3)], ids=repr)
def test_blend_lies_on_the_geodesic_at_the_weight_s_fraction_of_the_distance(factor):
    old, new = points(factor, (4, 8), 2), points(factor, (4, 8), 3)
    w = blending.blend_weights(8)
    mid = blending.blend(factor, old, new, w)
    total = factor.dist(old, new)
    assert (factor.dist(old, mid) - w * total).abs().max() < 1e-12
    assert (factor.dist(mid, new) - (1 - w) * total).abs().max() < 1e-12
    assert ((mid.norm(dim=-1) - 1).abs().max()) < 1e-12
    # normalised ambient interpolation lies on the same great circle, at another fraction: not what we do
    ambient = factor.proj((1 - w[:, None]) * old + w[:, None] * new)
    assert (factor.dist(old, ambient) - w * total).abs().max() > 1e-3


def test_blend_is_the_weighted_frechet_mean_of_its_endpoints():
    """(1 - w) Log_m(old) + w Log_m(new) = 0: the gradient of (1 - w) d(m, old)^2 + w d(m, new)^2 vanishes at m."""
    old, new = points(KITCHEN, (5, 8), 4), points(KITCHEN, (5, 8), 5)
    w = blending.blend_weights(8)
    m = blending.blend(KITCHEN, old, new, w)
    gradient = (1 - w[:, None]) * KITCHEN.log(m, old) + w[:, None] * KITCHEN.log(m, new)
    assert gradient.abs().max() < 1e-12


def test_blend_acts_per_factor_and_is_linear_on_euclidean_factors():
    old, new = points(KITCHEN, (2, 8), 6), points(KITCHEN, (2, 8), 7)
    w = blending.blend_weights(8)
    mid = blending.blend(KITCHEN, old, new, w)
    (p0, q0, g0), (p1, q1, g1), (p, q, g) = KITCHEN.split(old), KITCHEN.split(new), KITCHEN.split(mid)
    linear = (1 - w[:, None]) * torch.cat([p0, g0], -1) + w[:, None] * torch.cat([p1, g1], -1)
    assert torch.allclose(torch.cat([p, g], -1), linear, atol=1e-12)
    assert torch.allclose(q, blending.blend(Sphere(3), q0, q1, w), atol=1e-12)


class Scripted:
    """A policy that answers from a list of chunks (B * K, Tp, D), one per call, and records what it was asked."""

    def __init__(self, chunks):
        self.chunks, self.calls = list(chunks), []

    def __call__(self, obs, nfe=1, generator=None):
        self.calls.append((np.asarray(obs).shape, nfe))
        return self.chunks.pop(0).numpy()


def test_executor_blends_the_overlap_and_keeps_the_rest_of_the_new_chunk():
    first, second = points(Sphere(2), (2, 16), 8), points(Sphere(2), (2, 16), 9)
    executor = blending.ChunkExecutor(Scripted([first, second]), Sphere(2), action_horizon=8)
    assert np.array_equal(executor(np.zeros((2, 2, 3))), first.numpy())
    out = torch.from_numpy(executor(np.zeros((2, 2, 3))))
    w = blending.blend_weights(8)
    assert torch.allclose(out[:, :8], blending.blend(Sphere(2), first[:, 8:], second[:, :8], w), atol=1e-12)
    assert torch.equal(out[:, 8:], second[:, 8:])
    assert (out.norm(dim=-1) - 1).abs().max() < 1e-12
    # a call with another batch size holds other episodes: no blending
    third = points(Sphere(2), (3, 16), 10)
    executor.policy.chunks.append(third)
    assert np.array_equal(executor(np.zeros((3, 2, 3))), third.numpy())


def test_executor_picks_the_candidate_nearest_the_previous_continuation():
    A, k = KITCHEN, 4
    first = points(A, (2, 16), 11)
    # candidate i of row b: the continuation of row b moved i steps of size 0.1 along geodesics to random points
    targets = points(A, (2, 16), 12)
    order = torch.tensor([[2, 0, 3, 1], [3, 2, 1, 0]])  # the nearest is candidate 1 in row 0, candidate 3 in row 1
    shifted = torch.cat([first[:, 8:], first[:, 8:]], 1)
    candidates = torch.stack([torch.stack([A.geodesic(shifted[b], targets[b], 0.1 * float(order[b, i]) + 0.05)[0]
                                           for i in range(k)]) for b in range(2)])  # (2, K, 16, D)
    policy = Scripted([first.repeat_interleave(k, 0), candidates.reshape(2 * k, 16, -1)])
    executor = blending.ChunkExecutor(policy, A, action_horizon=8, blend=False, candidates=k, nfe=1)
    executor(np.zeros((2, 2, 60)))
    out = torch.from_numpy(executor(np.zeros((2, 2, 60))))
    assert policy.calls == [((8, 2, 60), 1), ((8, 2, 60), 1)]  # K rows per observation, one batched call
    distances = blending.overlap_distance(A, first[:, 8:], candidates)
    assert distances.argmin(1).tolist() == [1, 3]
    assert torch.equal(out, candidates[torch.arange(2), torch.tensor([1, 3])])


def test_executor_around_a_policy_returns_chunks_on_the_manifold():
    torch.manual_seed(0)
    center = Sphere(3).proj(torch.ones(4))
    method = make_method("rmfp-x1", Power(KITCHEN, 16), 1.0, 1.0, [center])
    net = build_net({"action_dim": 9, "obs_dim": 5, "obs_horizon": 2, "n_times": 2, "down_dims": (8, 16),
                     "kernel_size": 5, "n_groups": 4, "time_embed_dim": 8})
    policy = Policy(net, method, make_prior(KITCHEN, sphere="hemi", means=[center]),
                    Normalizer(torch.zeros(5), torch.ones(5)), 16)
    executor = blending.ChunkExecutor(policy, KITCHEN, 8, blend=True, candidates=3,
                                      generator=torch.Generator().manual_seed(0))
    obs = np.random.default_rng(0).normal(size=(4, 2, 5))
    for _ in range(3):
        chunk = torch.from_numpy(executor(obs))
        assert chunk.shape == (4, 16, 9)
        assert (chunk - KITCHEN.proj(chunk)).abs().max() < 1e-6
