"""rmfp.py against two flows with a known flow map (Eqs. 4-12, Algorithm 1, time laws, sampling)."""
import copy
import math

import pytest
import torch
from analytic import ExactNet, GaussianFlow, SphereRotation, random_point, random_tangent

import rmfp
from manifolds import Euclidean, Power, Product, Sphere, as_time
from nets import ConditionalUnet1D, PolicyNet, StateEncoder
from test_manifolds import ks_uniform

F64 = torch.float64


def flows():
    return [GaussianFlow(torch.tensor([1.0, -2.0], dtype=F64), 0.5, horizon=4),
            SphereRotation(torch.tensor([0.3, -0.2, 1.0], dtype=F64), horizon=4)]


FLOW_IDS = ["gaussian", "rotation"]


def ordered_times(n, gen):
    s, r, t = torch.rand(3, n, dtype=F64, generator=gen).sort(0).values
    return s, r, t


@pytest.mark.parametrize("flow", flows(), ids=FLOW_IDS)
def test_eq_4_avgvel(flow):
    gen = torch.Generator().manual_seed(0)
    M = flow.manifold
    a = random_point(M, (16,), generator=gen)
    s, _, t = ordered_times(16, gen)
    u = rmfp.average_velocity(M, a, flow.flow_map(a, s, t), s, t)
    torch.testing.assert_close(rmfp.flow_map(M, a, u, s, t), flow.flow_map(a, s, t))  # Phi = Exp_a((t - s) u)
    torch.testing.assert_close(M.proj_tangent(a, u), u)
    if isinstance(flow, SphereRotation):  # |u| is the chord 2 asin(sin(beta) sin(angle / 2)) over the time
        sin_beta = torch.cross(flow.axis.expand_as(a), a, dim=-1).norm(dim=-1)
        chord = 2 * torch.asin(sin_beta * torch.sin(as_time(flow.angle(s, t), a[..., 0]) / 2))
        torch.testing.assert_close(u.norm(dim=-1), chord / as_time(t - s, chord))
    # the diagonal limit u(a, s, s + h) -> v(a, s), at first order in h
    errors = []
    for h in (1e-2, 5e-3, 2.5e-3):
        u_h = rmfp.average_velocity(M, a, flow.flow_map(a, s, s + h), s, s + h)
        errors.append((u_h - flow.velocity(a, s)).norm(dim=-1).max().item())
    assert all(1.8 < e0 / e1 < 2.2 for e0, e1 in zip(errors, errors[1:])), errors


@pytest.mark.parametrize("flow", flows(), ids=FLOW_IDS)
def test_eq_5_semigroup(flow):
    """u(a, s, t) = Log_a(Phi_{r,t}(Phi_{s,r}(a))) / (t - s) for the exact u; a non-flow field breaks it."""
    gen = torch.Generator().manual_seed(1)
    M = flow.manifold
    a = random_point(M, (16,), generator=gen)
    s, r, t = ordered_times(16, gen)
    offset = random_tangent(M, a, 0.2, gen)
    for field, holds in ((flow.average_velocity, True), (lambda x, p, q: flow.average_velocity(x, p, q) + M.proj_tangent(x, offset), False)):
        a_r = rmfp.flow_map(M, a, field(a, s, r), s, r)
        composed = rmfp.average_velocity(M, a, rmfp.flow_map(M, a_r, field(a_r, r, t), r, t), s, t)
        gap = (composed - field(a, s, t)).norm(dim=-1).max()
        assert (gap < 1e-10) if holds else (gap > 1e-2)


def frozen_legs(flow, head, seed):
    """The bootstrap target of an exact network (which holds a parameter, so a graph could form)."""
    gen = torch.Generator().manual_seed(seed)
    a_s = random_point(flow.manifold, (16,), generator=gen)
    s, r, t = ordered_times(16, gen)
    net = ExactNet(flow, head)
    net.dummy = torch.nn.Parameter(torch.ones(()))
    return a_s, (s, r, t), net, rmfp.bootstrap_target(net, flow.manifold, head, a_s, s, r, t, None)


@pytest.mark.parametrize("head", rmfp.HEADS)
@pytest.mark.parametrize("flow", flows(), ids=FLOW_IDS)
def test_eq_6_target(flow, head):
    """With the exact flow map the bootstrap target is the exact u(a_s, s, t), and it carries no graph."""
    a_s, (s, r, t), _, target = frozen_legs(flow, head, 2)
    torch.testing.assert_close(target, flow.average_velocity(a_s, s, t))
    assert not target.requires_grad


@pytest.mark.parametrize("head", rmfp.HEADS)
@pytest.mark.parametrize("flow", flows(), ids=FLOW_IDS)
def test_eq_7_leg1(flow, head):
    """The first leg queries (a_s, s, r) and lands on Phi_{s,r}(a_s); the second leg starts there."""
    a_s, (s, r, t), net, _ = frozen_legs(flow, head, 3)
    (point1, s1, t1), (point2, s2, t2) = net.calls
    torch.testing.assert_close(point1, a_s)
    assert torch.equal(s1, s) and torch.equal(t1, r) and torch.equal(s2, r) and torch.equal(t2, t)
    torch.testing.assert_close(point2, flow.flow_map(a_s, s, r))


@pytest.mark.parametrize("head", rmfp.HEADS)
@pytest.mark.parametrize("flow", flows(), ids=FLOW_IDS)
def test_eq_8_leg2(flow, head):
    """The second leg carries a~_r to Phi_{r,t}(a~_r), which the chord target then reaches from a_s."""
    a_s, (s, r, t), net, target = frozen_legs(flow, head, 4)
    a_r = net.calls[1][0]
    a_t = rmfp.flow_map(flow.manifold, a_s, target, s, t)
    torch.testing.assert_close(a_t, flow.flow_map(a_r, r, t))
    torch.testing.assert_close(a_t, flow.flow_map(a_s, s, t))


def test_pole_weight():
    tau = torch.tensor([0.0, 0.5, 0.9, 0.95, 0.99, 1.0], dtype=F64)
    torch.testing.assert_close(rmfp.pole_weight(tau), torch.tensor([1.0, 1.0, 1.0, 0.5, 0.1, 0.0], dtype=F64))
    torch.testing.assert_close(rmfp.pole_weight(tau, eps=0.5), torch.tensor([1.0, 1.0, 0.2, 0.1, 0.02, 0.0], dtype=F64))


def test_pole_weight_only_on_the_endpoint_head():
    # Sec. III-B-2: the endpoint head divides by 1 - s and needs w; the velocity head does not (unless asked)
    s = torch.tensor([0.5, 0.95, 1.0], dtype=F64)
    assert rmfp.RMFP(Sphere(2), head="v").weight(s) is None
    torch.testing.assert_close(rmfp.RMFP(Sphere(2), head="x1").weight(s), rmfp.pole_weight(s))
    torch.testing.assert_close(rmfp.RMFP(Sphere(2), head="v", weight_velocity=True).weight(s), rmfp.pole_weight(s))
    # in the loss: an anchor near the data (s = 0.99, w = 0.1) keeps its full residual on the velocity head
    M = Power(Euclidean(1), 1)
    a0, a1 = torch.zeros(1, 1, 1, dtype=F64), torch.ones(1, 1, 1, dtype=F64)

    class Zero(torch.nn.Module):
        def forward(self, a, times, cond):
            return torch.zeros_like(a)

    draws = {"s_anchor": torch.tensor([0.99], dtype=F64), "s": torch.zeros(1, dtype=F64),
             "r": torch.full((1,), 0.5, dtype=F64), "t": torch.ones(1, dtype=F64)}
    _, plain = rmfp.RMFP(M, head="v").loss(Zero(), a0, a1, None, draws)
    _, weighted = rmfp.RMFP(M, head="v", weight_velocity=True).loss(Zero(), a0, a1, None, draws)
    torch.testing.assert_close(plain["anchor"], torch.tensor(1.0, dtype=F64))  # |da_s|^2 = 1
    torch.testing.assert_close(weighted["anchor"], torch.tensor(0.01, dtype=F64))  # w(0.99)^2 = 0.01


class JumpPerturbed(ExactNet):
    """The exact velocity-head net, plus `delta` on the single jump (s, t) only, not on the two legs."""

    def __init__(self, flow, delta, jump_times):
        super().__init__(flow, "v")
        self.delta, self.jump_times = delta, jump_times

    def forward(self, a, times, cond):
        u = super().forward(a, times, cond)
        on_jump = (times[0] == self.jump_times[0]) & (times[1] == self.jump_times[1])
        return u + as_time(on_jump.to(u.dtype), u) * self.delta


@pytest.mark.parametrize("flow", flows(), ids=FLOW_IDS)
def test_eq_9_lsemi(flow):
    gen = torch.Generator().manual_seed(5)
    M = flow.manifold
    a_s = random_point(M, (32,), generator=gen)
    s, r, t = ordered_times(32, gen)
    r = 0.85 + 0.1 * r  # some pole weights below 1
    s, t = s * r, r + (1 - r) * t
    delta = random_tangent(M, a_s, 0.3, gen)
    net = JumpPerturbed(flow, delta, (s, t))
    target = rmfp.bootstrap_target(net, M, "v", a_s, s, r, t, None)
    u_st = rmfp.u_theta(net, M, "v", a_s, s, t, None)
    expected = (rmfp.pole_weight(r) ** 2 * M.inner(a_s, delta, delta)).mean()  # w enters squared
    torch.testing.assert_close(rmfp.semigroup_loss(M, a_s, u_st, target, rmfp.pole_weight(r)), expected)
    torch.testing.assert_close(rmfp.semigroup_loss(M, a_s, u_st, target), M.inner(a_s, delta, delta).mean())  # no w
    zero_delta = JumpPerturbed(flow, torch.zeros_like(delta), (s, t))
    assert rmfp.semigroup_loss(M, a_s, rmfp.u_theta(zero_delta, M, "v", a_s, s, t, None), target) < 1e-20


def test_eq_9_lsemi_vanishes_at_zero_field_while_eq_10_lanchor_does_not():
    gen = torch.Generator().manual_seed(6)
    M = Power(Product(Euclidean(3), Sphere(3), Euclidean(2)), 4)
    a0, a1 = random_point(M, (16,), generator=gen), random_point(M, (16,), generator=gen)

    class Zero(torch.nn.Module):
        def forward(self, a, times, cond):
            return torch.zeros_like(a)

    loss, parts = rmfp.RMFP(M, head="v").loss(Zero(), a0, a1, None)
    assert parts["semi"] < 1e-20 and parts["anchor"] > 0.1


def test_eq_10_lanchor():
    # e_x -> e_y on S^2: ||da_s|| = pi/2 per action; the endpoint head reading h = a1 is the exact anchor.
    M = Power(Sphere(2), 4)
    ex, ey = torch.eye(3, dtype=F64)[:2]
    a0, a1 = ex.expand(6, 4, 3), ey.expand(6, 4, 3)
    s = torch.tensor([0.1, 0.5, 0.9, 0.95, 0.99, 1.0], dtype=F64)
    a_s, da_s = M.geodesic(a0, a1, as_time(s, a0))
    zero = torch.zeros_like(a_s)
    expected = (rmfp.pole_weight(s) ** 2 * 4 * (math.pi / 2) ** 2).mean()
    torch.testing.assert_close(rmfp.anchor_loss(M, a_s, zero, da_s, rmfp.pole_weight(s)), expected)
    torch.testing.assert_close(rmfp.anchor_loss(M, a_s, zero, da_s), torch.tensor(4 * (math.pi / 2) ** 2, dtype=F64))

    class EndpointIsData(torch.nn.Module):
        def forward(self, a, times, cond):
            return 5.0 * a1  # off the manifold; the head projects it first

    u = rmfp.u_theta(EndpointIsData(), M, "x1", a_s, s, s, None)
    torch.testing.assert_close(u[:-1], da_s[:-1])
    assert rmfp.anchor_loss(M, a_s, u, da_s, rmfp.pole_weight(s)) < 1e-20


def test_eq_11_x1():
    """Endpoint head: tangent at a, and one jump to t = 1 lands on Pi_M h from any start time."""
    gen = torch.Generator().manual_seed(7)
    M = Power(Product(Euclidean(3), Sphere(3), Euclidean(2)), 4)
    a = random_point(M, (16,), generator=gen)
    h = 2 * torch.randn(a.shape, dtype=F64, generator=gen)
    s, t = torch.rand(16, dtype=F64, generator=gen) * 0.98, torch.ones(16, dtype=F64)

    class Head(torch.nn.Module):
        def forward(self, a, times, cond):
            return h

    u = rmfp.u_theta(Head(), M, "x1", a, s, t, None)
    torch.testing.assert_close(M.proj_tangent(a, u), u)
    torch.testing.assert_close(rmfp.flow_map(M, a, u, s, t), M.proj(h))
    torch.testing.assert_close(u, M.log(a, M.proj(h)) / as_time(1 - s, a))
    # the velocity head is the orthogonal projection of h onto T_aM
    v = rmfp.u_theta(Head(), M, "v", a, s, t, None)
    torch.testing.assert_close(M.proj_tangent(a, v), v)
    torch.testing.assert_close(M.inner(a, h - v, random_tangent(M, a, generator=gen)), torch.zeros(16, dtype=F64))


def tiny_net(n_times, action_dim=3, obs_dim=4, dtype=torch.float64):
    torch.manual_seed(8)
    return PolicyNet(action_dim, StateEncoder(obs_dim, 2), n_times, down_dims=(16, 32), time_embed_dim=16).to(dtype)


def test_eq_12_total():
    M = Power(Sphere(2), 8)
    gen = torch.Generator().manual_seed(9)
    a0, a1 = random_point(M, (8,), generator=gen), random_point(M, (8,), generator=gen)
    net = tiny_net(2)
    cond = net.encode(torch.randn(8, 2, 4, dtype=F64, generator=gen))
    draws = dict(zip(("s_anchor", "s", "r", "t"), (torch.rand(8, dtype=F64, generator=gen), *ordered_times(8, gen))))
    _, parts = rmfp.RMFP(M, lambda_anchor=1.0, lambda_semi=1.0).loss(net, a0, a1, cond, draws)
    loss, parts2 = rmfp.RMFP(M, lambda_anchor=2.0, lambda_semi=5.0).loss(net, a0, a1, cond, draws)
    torch.testing.assert_close(parts, parts2)
    torch.testing.assert_close(loss, 2.0 * parts["anchor"] + 5.0 * parts["semi"])
    with pytest.raises(ValueError, match="lambda_anchor"):
        rmfp.RMFP(M, lambda_anchor=0.0)


class Counting(torch.nn.Module):
    def __init__(self, net):
        super().__init__()
        self.net, self.calls = net, []

    def forward(self, a, times, cond):
        out = self.net(a, times, cond)
        self.calls.append((a.detach(), [x.detach() for x in times], out.requires_grad))
        return out


def algorithm_1(method, net, a0, a1, cond, draws):
    """Algorithm 1 line by line, the oracle of RMFP.loss: a0 ~ rho_0, a1 demonstrated chunks (B, Tp, D),
    cond = enc_theta(o)."""
    M, head, s_anchor, s, r, t = method.manifold, method.head, draws["s_anchor"], draws["s"], draws["r"], draws["t"]
    # anchor term
    a_anchor, da_anchor = M.geodesic(a0, a1, as_time(s_anchor, a0))
    u_anchor = rmfp.u_theta(net, M, head, a_anchor, s_anchor, s_anchor, cond)
    anchor = rmfp.anchor_loss(M, a_anchor, u_anchor, da_anchor, method.weight(s_anchor))
    # semigroup term: two frozen legs, then the single jump that carries the gradient
    a_s, _ = M.geodesic(a0, a1, as_time(s, a0))
    target = rmfp.bootstrap_target(net, M, head, a_s, s, r, t, cond)
    semi = rmfp.semigroup_loss(M, a_s, rmfp.u_theta(net, M, head, a_s, s, t, cond), target, method.weight(r))
    return rmfp.total_loss(anchor, semi, method.lambda_anchor, method.lambda_semi), {"anchor": anchor, "semi": semi}


@pytest.mark.parametrize("head", rmfp.HEADS)
def test_algorithm_1(head):
    M = Power(Product(Euclidean(1), Sphere(2)), 8)
    gen = torch.Generator().manual_seed(10)
    a0, a1 = random_point(M, (8,), generator=gen), random_point(M, (8,), generator=gen)
    obs = torch.randn(8, 2, 4, dtype=F64, generator=gen)
    s_anchor, s, r, t = torch.rand(8, dtype=F64, generator=gen), *ordered_times(8, gen)
    draws = {"s_anchor": s_anchor, "s": s, "r": r, "t": t}
    net = Counting(tiny_net(2, action_dim=4))
    method = rmfp.RMFP(M, head=head, lambda_semi=5.0)
    loss, _ = algorithm_1(method, net, a0, a1, net.net.encode(obs), draws)
    # four NFEs: the anchor at (s_a, s_a), the legs (s, r) and (r, t) without a graph, the jump (s, t)
    expected = [(s_anchor, s_anchor), (s, r), (r, t), (s, t)]
    assert len(net.calls) == 4 and all(torch.equal(c[1][0], p) and torch.equal(c[1][1], q) for c, (p, q) in zip(net.calls, expected))
    assert [c[2] for c in net.calls] == [True, False, False, True]
    torch.testing.assert_close(net.calls[0][0], M.geodesic(a0, a1, as_time(s_anchor, a0))[0])
    torch.testing.assert_close(net.calls[1][0], M.geodesic(a0, a1, as_time(s, a0))[0])
    grads = torch.autograd.grad(loss, list(net.net.parameters()))
    # Oracle: the same loss with the target built by a frozen copy of the network has the same gradient,
    # so no gradient flows through the two legs.
    frozen = copy.deepcopy(net.net).requires_grad_(False)
    a_s = M.geodesic(a0, a1, as_time(s, a0))[0]
    cond = net.net.encode(obs)
    target = rmfp.bootstrap_target(frozen, M, head, a_s, s, r, t, frozen.encode(obs))
    a_anc, da_anc = M.geodesic(a0, a1, as_time(s_anchor, a0))
    anchor = rmfp.anchor_loss(M, a_anc, rmfp.u_theta(net.net, M, head, a_anc, s_anchor, s_anchor, cond), da_anc,
                             method.weight(s_anchor))
    semi = rmfp.semigroup_loss(M, a_s, rmfp.u_theta(net.net, M, head, a_s, s, t, cond), target, method.weight(r))
    oracle = torch.autograd.grad(anchor + 5.0 * semi, list(net.net.parameters()), retain_graph=True)
    for g, o in zip(grads, oracle):
        torch.testing.assert_close(g, o)
    # and gradients through the legs would have changed it
    leaky = rmfp.bootstrap_target.__wrapped__(net.net, M, head, a_s, s, r, t, cond)
    semi_leaky = rmfp.semigroup_loss(M, a_s, rmfp.u_theta(net.net, M, head, a_s, s, t, cond), leaky, method.weight(r))
    leaky_grads = torch.autograd.grad(anchor + 5.0 * semi_leaky, list(net.net.parameters()))
    assert max((g - lg).abs().max() for g, lg in zip(grads, leaky_grads)) > 1e-6


@pytest.mark.parametrize("head", rmfp.HEADS)
def test_lean_step_equals_algorithm_1(head):
    """The training loss batches the anchor and the jump into one forward: same losses and gradients,
    three network calls instead of four, one of them (2B wide) with a graph."""
    M = Power(Product(Euclidean(1), Sphere(2)), 8)
    gen = torch.Generator().manual_seed(12)
    a0, a1 = random_point(M, (8,), generator=gen), random_point(M, (8,), generator=gen)
    obs = torch.randn(8, 2, 4, dtype=F64, generator=gen)
    net = Counting(tiny_net(2, action_dim=4))
    method = rmfp.RMFP(M, head=head, lambda_semi=5.0)
    draws = method.draw(a1.shape, F64)
    plain, plain_parts = algorithm_1(method, net, a0, a1, net.net.encode(obs), draws)
    plain_grads = torch.autograd.grad(plain, list(net.net.parameters()))
    net.calls.clear()
    lean, lean_parts = method.loss(net, a0, a1, net.net.encode(obs), draws)
    lean_grads = torch.autograd.grad(lean, list(net.net.parameters()))
    torch.testing.assert_close(lean, plain)
    torch.testing.assert_close({k: v.detach() for k, v in plain_parts.items()}, lean_parts)
    for g, p in zip(lean_grads, plain_grads):
        torch.testing.assert_close(g, p)
    assert [(len(c[0]), c[2]) for c in net.calls] == [(8, False), (8, False), (16, True)]


def test_time_laws():
    torch.manual_seed(11)
    n = 50_000
    s_a = rmfp.sample_anchor_time(n, F64)
    assert s_a.min() >= 0.01 and s_a.max() <= 1
    x = (s_a - 0.01) / 0.99  # CDF of 0.98 Beta(1.9, 1) + 0.02 U[0, 1] is 0.98 x^1.9 + 0.02 x
    assert ks_uniform(0.98 * x ** 1.9 + 0.02 * x) < 0.008
    s, r, t = rmfp.sample_semigroup_times(n, F64)
    assert (s >= 0).all() and (s <= r).all() and (r <= t).all() and (t <= 1).all() and (r <= 0.99).all()
    torch.testing.assert_close(2 * r, s + 0.99 * t)  # r at the midpoint before the contraction of s and r
    length = t - s / 0.99
    beta = (length - 0.01) / 0.99  # Beta(1.5, 1.5): mean 1/2, variance 1/16
    assert beta.min() >= 0 and abs(beta.mean() - 0.5) < 0.005 and abs(beta.var() - 1 / 16) < 0.002
    assert ks_uniform((s / 0.99) / (1 - length)) < 0.008  # placed uniformly
    assert (t == 1).sum() == 0 and (t > 0.999).any()


@pytest.mark.parametrize("head", rmfp.HEADS)
@pytest.mark.parametrize("flow", flows(), ids=FLOW_IDS)
def test_sampling_with_exact_flow_map_is_exact_at_every_nfe(flow, head):
    gen = torch.Generator().manual_seed(12)
    a0 = random_point(flow.manifold, (16,), generator=gen)
    one = torch.ones(16, dtype=F64)
    for nfe in (1, 2, 5, 10):
        net = ExactNet(flow, head)
        a1 = rmfp.sample(net, flow.manifold, head, a0, None, nfe)
        torch.testing.assert_close(a1, flow.flow_map(a0, 0 * one, one))
        grid = torch.linspace(0, 1, nfe + 1, dtype=F64).tolist()
        assert [(c[1][0].item(), c[2][0].item()) for c in net.calls] == list(zip(grid[:-1], grid[1:]))


@pytest.mark.parametrize("head", rmfp.HEADS)
def test_samples_on_manifold_at_every_nfe(head):
    M = Power(Product(Euclidean(3), Sphere(3), Euclidean(2)), 8)
    net = tiny_net(2, action_dim=9, dtype=torch.float32)
    cond = net.encode(torch.randn(4, 2, 4))
    a0 = random_point(M, (4,), dtype=torch.float32)
    for nfe in (1, 2, 5, 10):
        a1 = rmfp.RMFP(M, head=head).sample(net, a0, cond, nfe)
        assert (a1[..., 3:7].norm(dim=-1) - 1).abs().max() < 1e-5


def test_x1_last_jump_shortcut_equals_the_flow_map():
    """sample() ends the x1 head with Pi_M h instead of Exp_a((1 - s) Log_a(Pi_M h) / (1 - s)): the same point."""
    M = Power(Product(Euclidean(3), Sphere(3), Euclidean(2)), 8)
    net = tiny_net(2, action_dim=9, dtype=F64)
    cond = net.encode(torch.randn(4, 2, 4, dtype=F64))
    a0 = random_point(M, (4,), dtype=F64)
    for nfe in (1, 3):
        grid = torch.linspace(0, 1, nfe + 1, dtype=F64)
        a = a0
        for t0, t1 in zip(grid[:-1], grid[1:]):
            s, t = t0.expand(4), t1.expand(4)
            a = rmfp.flow_map(M, a, rmfp.u_theta(net, M, "x1", a, s, t, cond), s, t)
        torch.testing.assert_close(rmfp.sample(net, M, "x1", a0, cond, nfe), a, rtol=0, atol=1e-12)


def unet(n_times, dim):
    torch.manual_seed(0)
    return ConditionalUnet1D(dim, 0, n_times, down_dims=(8, 16), time_embed_dim=8, n_groups=4).double()


def test_euclidean_reduction_is_meanflow():
    """The x1 head's flow map is the straight line from a towards h, the bootstrap target is the mean velocity of
    the two legs, and K-jump sampling is a_{k+1} = a_k + (t_{k+1} - t_k) u(a_k, t_k, t_{k+1})."""
    M, net = Power(Euclidean(14), 16), unet(2, 14)
    gen = torch.Generator().manual_seed(2)
    a = torch.randn(4, 16, 14, dtype=F64, generator=gen)
    s, r, t = torch.rand(3, 4, dtype=F64, generator=gen).sort(0).values
    col = lambda x: x[:, None, None]  # noqa: E731
    h = net(a, (s, t), None)
    u = rmfp.u_theta(net, M, "x1", a, s, t, None)
    torch.testing.assert_close(u, (h - a) / col(1 - s))
    torch.testing.assert_close(rmfp.flow_map(M, a, u, s, t), a + col((t - s) / (1 - s)) * (h - a))
    v = rmfp.u_theta(net, M, "v", a, s, t, None)
    torch.testing.assert_close(v, h)  # the velocity head is the network's output itself
    for head in ("v", "x1"):
        u_sr = rmfp.u_theta(net, M, head, a, s, r, None)
        a_r = a + col(r - s) * u_sr
        a_t = a_r + col(t - r) * rmfp.u_theta(net, M, head, a_r, r, t, None)
        torch.testing.assert_close(rmfp.bootstrap_target(net, M, head, a, s, r, t, None), (a_t - a) / col(t - s))
        for nfe in (1, 2, 5, 10):
            x = a.clone()
            for k in range(nfe):
                t0, t1 = torch.full((4,), k / nfe, dtype=F64), torch.full((4,), (k + 1) / nfe, dtype=F64)
                x = x + col(t1 - t0) * rmfp.u_theta(net, M, head, x, t0, t1, None)
            torch.testing.assert_close(rmfp.RMFP(M, head).sample(net, a, None, nfe), x, rtol=1e-9, atol=1e-9)
