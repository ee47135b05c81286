"""Riemannian Flow Matching Policy, RFMP (paper Sec. III-A-2): the baseline that learns the velocity field.

Time runs from the prior at s = 0 to the data at s = 1. The conditional path is the geodesic
a_s = Exp_{a_0}(s Log_{a_0}(a_1)) of the chunk manifold, its velocity da_s the regression target of
the RCFM loss, Eq. (1); sampling integrates the learned field by exponential-map Euler steps, Eq. (3).

    v_theta(a, s | o) = Pi_{T_aM} h_theta(a, s | o)        the network read as a tangent vector

Exports: velocity, rcfm_loss, sample, RFMP (the method interface: n_times, loss, sample).
"""
import torch

from manifolds import as_time


def velocity(net, manifold, a, s, cond):
    """v_theta(a, s | o): the head h_theta projected onto T_aM. a (B, Tp, D), s (B,) -> (B, Tp, D)."""
    return manifold.proj_tangent(a, net(a, (s,), cond))


def rcfm_loss(net, manifold, a0, a1, cond, s=None):
    """E || v_theta(a_s, s | o) - da_s ||^2_{a_s} with s ~ U[0, 1] unless given."""
    if s is None:
        s = torch.rand(a0.shape[0], dtype=a0.dtype, device=a0.device)
    a_s, da_s = manifold.geodesic(a0, a1, as_time(s, a0))
    residual = velocity(net, manifold, a_s, s, cond) - da_s
    return manifold.inner(a_s, residual, residual).mean()  # Eq. (1)


@torch.no_grad()
def sample(net, manifold, a0, cond, nfe):
    """Integrate v_theta from a0 ~ rho_0 over the uniform grid 0 = t_0 < ... < t_nfe = 1, one NFE a step."""
    grid = torch.linspace(0, 1, nfe + 1, dtype=a0.dtype, device=a0.device)
    a = a0
    for t0, t1 in zip(grid[:-1], grid[1:]):
        a = manifold.exp(a, (t1 - t0) * velocity(net, manifold, a, t0.expand(a.shape[0]), cond))  # Eq. (3)
    return a


class RFMP:
    """The method interface shared by every method module: n_times, draw(shape) of the random draws of one
    loss, loss(net, a0, a1, cond, draws), initial_point(prior, shape) and sample(net, a0, cond, nfe)."""

    n_times = 1

    def __init__(self, manifold):
        self.manifold = manifold

    def draw(self, shape, dtype=torch.float32, device=None):
        """The random draws of one loss for chunks of `shape` (B, Tp, D): the path time s ~ U[0, 1]."""
        return {"s": torch.rand(shape[0], dtype=dtype, device=device)}

    def loss(self, net, a0, a1, cond, draws=None):
        """One training loss on a batch: a0 ~ rho_0 and a1 demonstrated chunks (B, Tp, D), cond (B, C)."""
        d = draws if draws is not None else self.draw(a1.shape, a1.dtype, a1.device)
        loss = rcfm_loss(net, self.manifold, a0, a1, cond, d["s"])
        return loss, {"rcfm": loss.detach()}

    def initial_point(self, prior, shape, generator=None):
        """a_0 ~ rho_0 for a batch of chunks: shape = (B, Tp)."""
        return prior.sample(shape, generator)

    def sample(self, net, a0, cond, nfe):
        return sample(net, self.manifold, a0, cond, nfe)
