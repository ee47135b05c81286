"""rfmp.py: the RCFM loss, Eq. (1), its minimiser, Eq. (2), and exponential-map Euler sampling, Eq. (3)."""
import math

import torch
from analytic import ExactNet, GaussianFlow, SphereRotation, random_point

import rfmp
from manifolds import Euclidean, Power, Product, Sphere
from nets import ConditionalUnet1D, PolicyNet, StateEncoder


class ConstantNet(torch.nn.Module):
    def __init__(self, value):
        super().__init__()
        self.value = value

    def forward(self, a, times, cond):
        return self.value.expand_as(a)

F64 = torch.float64


def test_eq_1_rcfm():
    # On S^2 from e_x to e_y, at s = 1/2: a_s = (e_x + e_y)/sqrt(2), da_s = (pi/2)(e_y - e_x)/sqrt(2).
    M = Power(Sphere(2), 4)
    ex, ey = torch.eye(3, dtype=torch.float64)[:2]
    a0, a1 = ex.expand(5, 4, 3), ey.expand(5, 4, 3)
    s = torch.full((5,), 0.5, dtype=torch.float64)
    zero = ConstantNet(torch.zeros(3, dtype=torch.float64))
    torch.testing.assert_close(rfmp.rcfm_loss(zero, M, a0, a1, None, s), torch.tensor(4 * (math.pi / 2) ** 2, dtype=torch.float64))
    exact = ConstantNet((math.pi / 2) * (ey - ex) / math.sqrt(2))
    torch.testing.assert_close(rfmp.rcfm_loss(exact, M, a0, a1, None, s), torch.tensor(0.0, dtype=torch.float64))
    # a head component normal to the sphere is projected away before the norm is taken
    normal = ConstantNet((math.pi / 2) * (ey - ex) / math.sqrt(2) + 3.0 * (ex + ey) / math.sqrt(2))
    torch.testing.assert_close(rfmp.rcfm_loss(normal, M, a0, a1, None, s), torch.tensor(0.0, dtype=torch.float64))
    # On R^n with a constant field c, the loss is the mean of ||c - (a1 - a0)||^2 over chunks.
    E = Power(Euclidean(2), 8)
    gen = torch.Generator().manual_seed(0)
    a0, a1 = torch.randn(64, 8, 2, dtype=torch.float64, generator=gen), torch.randn(64, 8, 2, dtype=torch.float64, generator=gen)
    c = torch.tensor([0.3, -1.2], dtype=torch.float64)
    torch.testing.assert_close(rfmp.rcfm_loss(ConstantNet(c), E, a0, a1, None), ((c - (a1 - a0)) ** 2).sum((1, 2)).mean())


def test_eq_2_marginal_field_minimises_rcfm():
    """L(v + eps g) - L(v) = 2 eps E<v - da_s, g> + eps^2 E||g||^2, and the cross term has mean 0 at the
    marginal field v of Eq. (2): checked by Monte Carlo on the Gaussian flow, against a wrong field."""
    torch.manual_seed(1)
    flow = GaussianFlow(torch.tensor([1.0, -2.0], dtype=torch.float64), 0.5, horizon=1)
    n = 200_000
    a0, a1 = torch.randn(n, 1, 2, dtype=torch.float64), flow.mu + 0.5 * torch.randn(n, 1, 2, dtype=torch.float64)
    s = torch.rand(n, dtype=torch.float64)
    a_s, da_s = flow.manifold.geodesic(a0, a1, s[:, None, None])
    g = torch.sin(a_s) + s[:, None, None]  # an arbitrary perturbation field g(a, s)
    cross = ((flow.velocity(a_s, s) - da_s) * g).sum((1, 2))
    assert abs(cross.mean()) < 4 * cross.std() / math.sqrt(n)
    wrong = ((flow.velocity(a_s, s) + 0.1 * a_s - da_s) * g).sum((1, 2))
    assert abs(wrong.mean()) > 10 * wrong.std() / math.sqrt(n)


def euler_error(flow, nfe, a0):
    net = ExactNet(flow, "v")
    a1 = rfmp.sample(net, flow.manifold, a0, None, nfe)
    one = torch.ones(a0.shape[0], dtype=a0.dtype)
    return (a1 - flow.flow_map(a0, 0 * one, one)).norm(dim=-1).max().item(), a1


def test_eq_3_rfmp_sampling():
    """The Euler scheme with the exact marginal field converges to Phi_{0,1} at first order."""
    gen = torch.Generator().manual_seed(2)
    gaussian = GaussianFlow(torch.tensor([1.0, -2.0], dtype=torch.float64), 0.5, horizon=4)
    rotation = SphereRotation(torch.tensor([0.3, -0.2, 1.0], dtype=torch.float64), horizon=4)
    for flow in (gaussian, rotation):
        a0 = random_point(flow.manifold, (32,), generator=gen)
        errors = []
        for nfe in (8, 16, 32, 64):
            error, a1 = euler_error(flow, nfe, a0)
            errors.append(error)
            torch.testing.assert_close(flow.manifold.proj(a1), a1)
        ratios = [e0 / e1 for e0, e1 in zip(errors, errors[1:])]
        assert all(1.7 < r < 2.3 for r in ratios), ratios
        assert errors[-1] < 0.05
    # one NFE per step on the uniform grid
    net = ExactNet(rotation, "v")
    rfmp.sample(net, rotation.manifold, random_point(rotation.manifold, (3,), generator=gen), None, 5)
    assert [c[1][0].item() for c in net.calls] == torch.linspace(0, 1, 6, dtype=torch.float64)[:-1].tolist()


def test_samples_on_manifold_at_every_nfe():
    torch.manual_seed(3)
    kitchen = Product(Euclidean(3), Sphere(3), Euclidean(2))
    M = Power(kitchen, 8)
    net = PolicyNet(9, StateEncoder(5, 2), n_times=1, down_dims=(16, 32), time_embed_dim=16)
    cond = net.encode(torch.randn(4, 2, 5))
    a0 = random_point(M, (4,), dtype=torch.float32)
    for nfe in (1, 2, 5, 10):
        a1 = rfmp.RFMP(M).sample(net, a0, cond, nfe)
        assert (a1[..., 3:7].norm(dim=-1) - 1).abs().max() < 1e-5


def unet(n_times, dim):
    torch.manual_seed(0)
    return ConditionalUnet1D(dim, 0, n_times, down_dims=(8, 16), time_embed_dim=8, n_groups=4).double()


def test_euclidean_reduction_is_flow_matching():
    """RFMP's regression target is a1 - a0 at a_s = (1 - s) a0 + s a1, and its sampler is Euler's a += v / K."""
    M, net = Power(Euclidean(14), 16), unet(1, 14)
    gen = torch.Generator().manual_seed(1)
    a0, a1 = torch.randn(4, 16, 14, dtype=F64, generator=gen), torch.randn(4, 16, 14, dtype=F64, generator=gen)
    s = torch.rand(4, dtype=F64, generator=gen)
    a_s = (1 - s[:, None, None]) * a0 + s[:, None, None] * a1
    by_hand = ((net(a_s, (s,), None) - (a1 - a0)) ** 2).sum((1, 2)).mean()
    torch.testing.assert_close(rfmp.rcfm_loss(net, M, a0, a1, None, s), by_hand)
    for nfe in (1, 2, 5, 10):
        a = a0.clone()
        for k in range(nfe):
            a = a + net(a, (torch.full((4,), k / nfe, dtype=F64),), None) / nfe
        torch.testing.assert_close(rfmp.RFMP(M).sample(net, a0, None, nfe), a, rtol=1e-10, atol=1e-10)
