"""rdp.py: the schedule, the forward process on M, the DDIM-style sampler and its Euclidean reductions."""
import math

import pytest
import torch
from analytic import random_point, random_tangent

import rdp
from manifolds import Euclidean, Power, Product, Sphere, as_time, frechet_mean
from nets import ConditionalUnet1D

F64 = torch.float64
KITCHEN = Power(Product(Euclidean(3), Sphere(3), Euclidean(2)), 4)


def test_schedule_and_levels():
    abar = rdp.alphas_cumprod()
    f = [math.cos((u + 0.008) / 1.008 * math.pi / 2) ** 2 for u in (torch.arange(101, dtype=F64) / 100).tolist()]
    # the product telescopes to f((k+1)/T) / f(0) until the last level, whose beta is capped at 0.999
    torch.testing.assert_close(abar[:-1], torch.tensor([f[k + 1] / f[0] for k in range(99)], dtype=F64))
    torch.testing.assert_close(abar[-1], abar[-2] * 0.001)
    assert (abar[1:] < abar[:-1]).all() and 0.999 < abar[0] < 1
    def trailing(nfe):
        return rdp.sampling_levels(nfe, spacing="trailing")

    assert trailing(1) == [99] and trailing(2) == [99, 49]
    assert trailing(5) == [99, 79, 59, 39, 19] and trailing(10) == list(range(99, 0, -10))
    assert trailing(100) == list(range(99, -1, -1))
    with pytest.raises(ValueError, match="nfe"):
        rdp.sampling_levels(0)
    # "leading": diffusers' DDIMScheduler.set_timesteps (timestep_spacing "leading", steps_offset 0), written out
    for nfe in (1, 2, 3, 5, 7, 10, 100):
        step_ratio = 100 // nfe
        assert rdp.sampling_levels(nfe, spacing="leading") == [j * step_ratio for j in range(nfe)][::-1]
    assert rdp.sampling_levels(1) == [0] and rdp.sampling_levels(2) == [50, 0]  # the default
    with pytest.raises(ValueError, match="spacing"):
        rdp.DP(Euclidean(2), spacing="linspace")


CENTRE = Sphere(3).proj(torch.tensor([0.3, -0.5, 0.2, 0.8], dtype=F64))


def test_forward_process_on_the_manifold():
    gen = torch.Generator().manual_seed(0)
    method = rdp.RDP(KITCHEN, "eps", [CENTRE])
    a1 = random_point(KITCHEN, (64,), generator=gen)
    for level in (0, 30, 70, 99):
        k = torch.full((64,), level)
        root_abar, root_rest = method.abar[level].sqrt(), (1 - method.abar[level]).sqrt()
        m = method.mean(a1, k)
        xi = random_tangent(KITCHEN, m, generator=gen)
        noisy, _ = method.forward_process(a1, k, xi)
        torch.testing.assert_close(KITCHEN.proj(noisy), noisy)  # on M
        # Euclidean factors: exactly DP's x_k = sqrt(abar) a1 + sqrt(1 - abar) xi
        for sl in (slice(0, 3), slice(7, 9)):
            torch.testing.assert_close(noisy[..., sl], root_abar * a1[..., sl] + root_rest * xi[..., sl])
        # the sphere: the mean divides the geodesic from the centre to a1 at sqrt(abar), the noise has
        # geodesic length sqrt(1 - abar) |xi|
        sphere, q, mq = Sphere(3), a1[..., 3:7], m[..., 3:7]
        torch.testing.assert_close(sphere.dist(CENTRE, mq), root_abar * sphere.dist(CENTRE, q))
        torch.testing.assert_close(sphere.dist(mq, q), (1 - root_abar) * sphere.dist(CENTRE, q))
        length = root_rest * xi[..., 3:7].norm(dim=-1)
        inside = length < math.pi - 1e-6  # a longer perturbation wraps around the sphere
        torch.testing.assert_close(sphere.dist(mq, noisy[..., 3:7])[inside], length[inside])
    # the smallest level is DP's (noise 0.025 per coordinate); the clean level, index T, is a1 itself
    assert 0.024 < (1 - method.abar[0]).sqrt() < 0.026
    torch.testing.assert_close(method.forward_process(a1, torch.full((64,), rdp.T))[0], a1)


def test_largest_level_is_spread_like_the_terminal_law():
    """At the top level the chunk is forgotten: the samples have the statistics of the prior that
    sampling starts from, N(0, I) x the wrapped Gaussian of scale 1 around the centre."""
    torch.manual_seed(1)
    n, centre = 40000, Sphere(2).proj(torch.tensor([0.0, 0.6, 0.8], dtype=F64))
    method = rdp.RDP(Power(Product(Euclidean(2), Sphere(2)), 1), "x", [centre])
    a1 = torch.tensor([[[3.0, -1.0, 0.8, 0.0, 0.6]]], dtype=F64).expand(n, 1, 5)  # far from the centre
    top = method.forward_process(a1, torch.full((n,), rdp.T - 1))[0][:, 0]
    start = method.initial_point(None, (n, 1)).double()[:, 0]
    for x in (top, start):
        assert x[:, :2].mean(0).abs().max() < 0.02 and (x[:, :2].var(0) - 1).abs().max() < 0.03
    assert (top[:, 2:].mean(0) - start[:, 2:].mean(0)).abs().max() < 0.01
    torch.testing.assert_close(top[:, 2:].T @ top[:, 2:] / n, start[:, 2:].T @ start[:, 2:] / n, atol=0.01, rtol=0)
    tangent = Sphere(2).log(centre.expand(n, 3), top[:, 2:])
    assert (torch.cov(tangent.T) - (torch.eye(3, dtype=F64) - torch.outer(centre, centre))).abs().max() < 0.05


class ExactDenoiser(torch.nn.Module):
    """The exact head for a data set given by its posterior mean E[a1 | a_k] (a function of a_k and k)."""

    def __init__(self, method, posterior_mean):
        super().__init__()
        self.method, self.posterior_mean = method, posterior_mean

    def forward(self, noisy, times, cond):
        k = torch.round(times[0] * rdp.T).long()
        mean = self.posterior_mean(noisy, k)
        if self.method.head == "x":
            return mean
        root_rest = as_time((1 - self.method.abar[k]).sqrt().to(noisy.dtype), noisy)
        return -self.method.manifold.log(noisy, self.method.mean(mean, k)) / root_rest


@pytest.mark.parametrize("manifold", [Power(Sphere(2), 4), KITCHEN], ids=["S2", "kitchen"])
def test_exact_denoiser_on_one_point_recovers_it(manifold):
    gen = torch.Generator().manual_seed(2)
    data = random_point(manifold, (1,), generator=gen)
    centers = [Sphere(2).proj(torch.tensor([0.1, 0.2, 1.0], dtype=F64))] if manifold.factor.dim == 2 else [CENTRE]
    for head in ("x", "eps"):
        method = rdp.RDP(manifold, head, centers)
        net = ExactDenoiser(method, lambda noisy, k: data.expand_as(noisy))
        for nfe in (1, 2, 5):
            a0 = manifold.proj(method.initial_point(None, (8, manifold.n), gen).double())
            torch.testing.assert_close(method.sample(net, a0, None, nfe), data.expand(8, -1, -1))


def test_ddim_step_carries_one_marginal_to_the_next():
    """One-point data on S^2, exact denoiser: the sampler's point at level 49 (K = 2) must follow the forward
    marginal there, Exp_{m_49}(sqrt(1 - abar_49) xi): tangent mean 0 and mean squared distance 2 (1 - abar_49)."""
    torch.manual_seed(7)
    M, centre = Power(Sphere(2), 1), Sphere(2).proj(torch.tensor([0.0, 0.3, 1.0], dtype=F64))
    data = Sphere(2).proj(torch.tensor([[[0.9, -0.2, 0.5]]], dtype=F64))
    method = rdp.RDP(M, "x", [centre], spacing="trailing")  # the grid whose first level is the prior's
    seen = []

    def posterior_mean(noisy, k):
        seen.append(noisy)
        return data.expand_as(noisy)

    a0 = M.proj(method.initial_point(None, (40000, 1)).double())
    method.sample(ExactDenoiser(method, posterior_mean), a0, None, nfe=2)
    level = torch.full((40000,), 49)
    m = method.mean(data.expand_as(a0), level)
    offset = M.log(m, seen[1])[:, 0]  # (n, 3), tangent at m_49
    assert offset.mean(0).abs().max() < 0.02
    assert abs((offset ** 2).sum(-1).mean() / (2 * (1 - method.abar[49])) - 1) < 0.03


def gaussian_posterior_mean(mu, s, method):
    """Data N(mu, s^2 I) on R^n: E[a1 | x_k] with x_k = sqrt(abar) a1 + sqrt(1 - abar) eps."""
    def mean(x, k):
        abar = as_time(method.abar[k], x)
        return mu + abar.sqrt() * s ** 2 / (abar * s ** 2 + 1 - abar) * (x - abar.sqrt() * mu)
    return mean


def test_eps_head_converges_with_nfe_on_gaussian_data():
    """The probability-flow map of Gaussian data is affine: from x at the top level it reaches
    mu + s (x - sqrt(abar) mu) / sqrt(abar s^2 + 1 - abar). DDIM with the exact head converges to it."""
    M, mu, s = Power(Euclidean(2), 4), torch.tensor([1.0, -2.0], dtype=F64), 0.5
    gen = torch.Generator().manual_seed(3)
    # on the trailing grid, whose first level is the prior's (the leading grid reads the top level as a lower one)
    eps_method, x_method = rdp.RDP(M, "eps", spacing="trailing"), rdp.RDP(M, "x", spacing="trailing")
    a0 = torch.randn(64, 4, 2, dtype=F64, generator=gen)
    top = eps_method.abar[rdp.T - 1]
    target = mu + s * (a0 - top.sqrt() * mu) / (top * s ** 2 + 1 - top).sqrt()
    errors = []
    for nfe in (1, 2, 5, 10, 20, 50, 100):
        sample = eps_method.sample(ExactDenoiser(eps_method, gaussian_posterior_mean(mu, s, eps_method)), a0, None, nfe)
        errors.append((sample - target).norm(dim=-1).max().item())
        # with exact heads the two parameterisations give the same DDIM samples on R^n
        same = x_method.sample(ExactDenoiser(x_method, gaussian_posterior_mean(mu, s, x_method)), a0, None, nfe)
        torch.testing.assert_close(same, sample)
    assert all(e1 < e0 for e0, e1 in zip(errors, errors[1:])), errors
    assert errors[0] > 0.3 and errors[-1] < 0.02 * errors[0], errors


def textbook_ddim(net, x, levels, abar):
    """DDIM, eta = 0 (Song et al. 2021, Eq. 12), written out on R^n."""
    for k, k_next in zip(levels, levels[1:] + [None]):
        a_now, a_next = abar[k], (abar[k_next] if k_next is not None else torch.tensor(1.0, dtype=F64))
        eps = net(x, (torch.full((x.shape[0],), k / rdp.T, dtype=F64),), None)
        x0 = (x - (1 - a_now).sqrt() * eps) / a_now.sqrt()
        x = a_next.sqrt() * x0 + (1 - a_next).sqrt() * eps
    return x


def test_euclidean_reductions():
    """On R^n the manifold sampler is DDIM, and RDP-eps is DP: same weights and noise, same samples and loss."""
    torch.manual_seed(4)
    M = Power(Euclidean(3), 8)
    net = ConditionalUnet1D(3, 0, 1, down_dims=(8, 16), time_embed_dim=8, n_groups=4).double()
    a0 = torch.randn(6, 8, 3, dtype=F64)
    for spacing in rdp.SPACINGS:
        rdp_eps, dp = rdp.RDP(M, "eps", spacing=spacing), rdp.DP(M, spacing)
        for nfe in (1, 2, 5, 10):
            reference = textbook_ddim(net, a0, rdp.sampling_levels(nfe, spacing=spacing), rdp_eps.abar)
            torch.testing.assert_close(rdp_eps.sample(net, a0, None, nfe), reference, rtol=1e-9, atol=1e-9)
            torch.testing.assert_close(dp.sample(net, a0, None, nfe), reference, rtol=1e-9, atol=1e-9)
    a1 = torch.randn(6, 8, 3, dtype=F64)
    draws = dp.draw(a1.shape, F64)
    torch.testing.assert_close(rdp_eps.loss(net, None, a1, None, draws)[0], dp.loss(net, None, a1, None, draws)[0])


class MLP(torch.nn.Module):
    def __init__(self, dim, width=128):
        super().__init__()
        self.body = torch.nn.Sequential(torch.nn.Linear(dim + 1, width), torch.nn.SiLU(), torch.nn.Linear(width, width),
                                        torch.nn.SiLU(), torch.nn.Linear(width, dim))

    def forward(self, a, times, cond):
        return self.body(torch.cat([a.flatten(1), times[0][:, None]], -1)).view_as(a)


def test_rdp_x_covers_both_modes_on_the_sphere():
    torch.manual_seed(6)
    sphere, M = Sphere(2), Power(Sphere(2), 4)
    modes = sphere.proj(torch.tensor([[0.8, 0.0, 0.6], [-0.8, 0.0, 0.6]]))  # 106 degrees apart

    def data(n):
        centre = modes[torch.randint(0, 2, (n,))][:, None].expand(n, 4, 3)
        return sphere.exp(centre, random_tangent(M, centre, 0.05))

    method, net = rdp.RDP(M, "x", [frechet_mean(sphere, modes)]), MLP(12)
    opt = torch.optim.Adam(net.parameters(), lr=2e-3)
    for _ in range(300):
        loss, _ = method.loss(net, None, data(256), None)
        opt.zero_grad()
        loss.backward()
        opt.step()
    samples = method.sample(net, method.initial_point(None, (2000, 4)), None, nfe=5)
    nearest = sphere.dist(samples[:, :, None], modes).mean(1).min(-1)  # (2000,) mean distance, closest mode
    share = (sphere.dist(samples[:, :, None], modes).mean(1).argmin(-1) == 0).float().mean()
    assert 0.25 < share < 0.75, share
    assert (nearest.values < 0.3).float().mean() > 0.9
