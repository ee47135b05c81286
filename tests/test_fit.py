"""A short fit on the Gaussian example: N(0, I) -> N(mu, sigma^2 I) on R^(Tp x 2).

One Euler step of the exact marginal field maps every prior sample to a0 + v(a0, 0) = mu: RFMP at one
NFE collapses the data variance. RMFP learns the flow map, so its one-jump samples keep it."""
import math

import pytest
import torch

import rfmp
import rmfp
from manifolds import Euclidean, Power

MU, SIGMA, TP = torch.tensor([1.0, -2.0]), 0.5, 4


class MLP(torch.nn.Module):
    """A small stand-in for h_theta, fast enough to train in a test."""

    def __init__(self, n_times, dim=2 * TP, width=128):
        super().__init__()
        self.body = torch.nn.Sequential(torch.nn.Linear(dim + n_times, width), torch.nn.SiLU(),
                                        torch.nn.Linear(width, width), torch.nn.SiLU(), torch.nn.Linear(width, dim))

    def forward(self, a, times, cond):
        return self.body(torch.cat([a.flatten(1), *(t[:, None] for t in times)], -1)).view_as(a)


def fit_and_score(method, lr, steps=400, batch=256, warmup=50):
    """Train with warm-up and cosine decay; return the W2 distance of the 1-NFE samples to the target
    (per coordinate, Gaussian closed form) and their standard deviation."""
    torch.manual_seed(0)
    net = MLP(method.n_times)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    schedule = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda k: min(1.0, (k + 1) / warmup) * 0.5 * (1 + math.cos(math.pi * k / steps)))
    for _ in range(steps):
        a0, a1 = torch.randn(batch, TP, 2), MU + SIGMA * torch.randn(batch, TP, 2)
        loss, _ = method.loss(net, a0, a1, None)
        opt.zero_grad()
        loss.backward()
        opt.step()
        schedule.step()
    x = method.sample(net, torch.randn(4000, TP, 2), None, nfe=1)
    w2 = ((x.mean(0) - MU) ** 2 + (x.std(0) - SIGMA) ** 2).mean().sqrt().item()
    return w2, x.std(0).mean().item()


@pytest.fixture(scope="module")
def rfmp_score():
    return fit_and_score(rfmp.RFMP(Power(Euclidean(2), TP)), lr=3e-3)


# The endpoint head learns the jump from s = 0 more slowly: the anchor weighs its endpoint error by
# 1/(1 - s)^2 at anchor times concentrated near 1. It gets lambda_semi = 5 (as on LASA) and a larger step.
@pytest.mark.parametrize("head, lambda_semi, lr, factor", [("v", 1.0, 3e-3, 0.5), ("x1", 5.0, 5e-3, 0.7)])
def test_rmfp_one_nfe_beats_rfmp_on_gaussian(rfmp_score, head, lambda_semi, lr, factor):
    rfmp_w2, rfmp_std = rfmp_score
    rmfp_w2, rmfp_std = fit_and_score(rmfp.RMFP(Power(Euclidean(2), TP), head=head, lambda_semi=lambda_semi), lr=lr)
    assert rfmp_std < 0.6 * SIGMA  # the one-step Euler collapse
    assert abs(rmfp_std - SIGMA) < 0.5 * abs(rfmp_std - SIGMA)
    assert rmfp_w2 < factor * rfmp_w2, (rmfp_w2, rfmp_w2)
