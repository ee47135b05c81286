"""Riemannian MeanFlow Policy, RMFP (paper Sec. III-B and III-C): learn the flow map, sample in one NFE.

Time runs from the prior at 0 to the data at 1. For 0 <= s <= t <= 1 the network learns the average
velocity u(a, s, t) = Log_a(Phi_{s,t}(a)) / (t - s), so that one jump Exp_a((t - s) u) transports a
point from time s to time t. Training (Algorithm 1) combines
    L_semi    the semigroup consistency of one jump s -> t against two frozen jumps s -> r -> t, Eq. (9)
    L_anchor  RCFM at t = s, the only term that sees data, Eq. (10)
into L = lambda_anchor L_anchor + lambda_semi L_semi, Eq. (12).

The two heads (Sec. III-B-2) read the network output h_theta(a, s, t | o):
    "v"   velocity prediction  u_theta = Pi_{T_aM} h_theta
    "x1"  endpoint prediction  u_theta = Log_a(Pi_M h_theta) / (1 - s), Eq. (11)

Exports: pole_weight, u_theta, flow_map, average_velocity, bootstrap_target, semigroup_loss,
anchor_loss, total_loss, sample_anchor_time, sample_semigroup_times, sample, RMFP.
"""
import torch

from manifolds import as_time

HEADS = ("v", "x1")


def pole_weight(tau, eps=0.1):
    """w(tau) = (1 - tau) / max(1 - tau, eps): 1 up to tau = 1 - eps, then down linearly to 0 at tau = 1."""
    return (1 - tau) / (1 - tau).clamp_min(eps)


def u_theta(net, manifold, head, a, s, t, cond):
    """The average velocity u_theta(a, s, t | o) in T_aM. a (B, Tp, D), s and t (B,) -> (B, Tp, D)."""
    h = net(a, (s, t), cond)
    if head == "v":
        return manifold.proj_tangent(a, h)
    if head == "x1":
        # The floor on 1 - s only acts at s = 1, where the pole weight multiplies the result by 0.
        one_minus_s = as_time(1 - s, a).clamp_min(torch.finfo(a.dtype).eps)
        return manifold.log(a, manifold.proj(h)) / one_minus_s  # Eq. (11)
    raise ValueError(f"head must be one of {HEADS}, got {head!r}")


def flow_map(manifold, a, u, s, t):
    """Phi_{s,t}(a) = Exp_a((t - s) u(a, s, t)) for per-sample times s, t (B,)."""
    return manifold.exp(a, as_time(t - s, a) * u)  # Eq. (4)


def average_velocity(manifold, a, b, s, t):
    """u = Log_a(b) / (t - s): the chord from a to b, traversed in time t - s."""
    return manifold.log(a, b) / as_time(t - s, a)  # Eq. (4)


@torch.no_grad()
def bootstrap_target(net, manifold, head, a_s, s, r, t, cond):
    """u_hat = Log_{a_s}(sg[a~_t]) / (t - s) with a~_t = Phi^theta_{r,t}(Phi^theta_{s,r}(a_s)): two frozen NFEs."""
    a_r = flow_map(manifold, a_s, u_theta(net, manifold, head, a_s, s, r, cond), s, r)  # Eq. (7)
    a_t = flow_map(manifold, a_r, u_theta(net, manifold, head, a_r, r, t, cond), r, t)  # Eq. (8)
    return average_velocity(manifold, a_s, a_t, s, t)  # Eq. (6), the right side of Eq. (5)


def semigroup_loss(manifold, a_s, u_st, target, w=None):
    """E || w (u_theta(a_s, s, t) - u_hat) ||^2_{a_s}, with per-sample weights w (B,): the pole weight w(r) on the
    endpoint head, none (None) on the velocity head."""
    residual = u_st - target if w is None else as_time(w, a_s) * (u_st - target)
    return manifold.inner(a_s, residual, residual).mean()  # Eq. (9)


def anchor_loss(manifold, a_s, u_ss, da_s, w=None):
    """E || w (u_theta(a_s, s, s) - da_s) ||^2_{a_s}, with per-sample weights w (B,): the pole weight w(s) on the
    endpoint head, none (None) on the velocity head."""
    residual = u_ss - da_s if w is None else as_time(w, a_s) * (u_ss - da_s)
    return manifold.inner(a_s, residual, residual).mean()  # Eq. (10)


def total_loss(anchor, semi, lambda_anchor=1.0, lambda_semi=1.0):
    return lambda_anchor * anchor + lambda_semi * semi  # Eq. (12)


def sample_anchor_time(n, dtype=torch.float32, device=None):
    """Beta(1.9, 1), replaced by U[0, 1] with probability 0.02, rescaled to [0.01, 1] (Sec. III-C)."""
    beta = torch.distributions.Beta(torch.tensor(1.9, dtype=dtype), torch.tensor(1.0, dtype=dtype)).sample((n,))
    tau = torch.where(torch.rand(n, dtype=dtype) < 0.02, torch.rand(n, dtype=dtype), beta)
    return (0.01 + 0.99 * tau).to(device)


def sample_semigroup_times(n, dtype=torch.float32, device=None):
    """s <= r <= t (Sec. III-C): length ~ Beta(1.5, 1.5) on [0.01, 1], placed uniformly, r at the midpoint;
    then s and r are contracted by 0.99 so that t can reach 1 while r never does."""
    length = 0.01 + 0.99 * torch.distributions.Beta(torch.tensor(1.5, dtype=dtype),
                                                    torch.tensor(1.5, dtype=dtype)).sample((n,))
    s = torch.rand(n, dtype=dtype) * (1 - length)
    t = s + length
    r = (s + t) / 2
    return (0.99 * s).to(device), (0.99 * r).to(device), t.to(device)


@torch.no_grad()
def sample(net, manifold, head, a0, cond, nfe):
    """K = nfe flow-map jumps over the uniform grid 0 = t_0 < ... < t_K = 1, one NFE per jump."""
    grid = torch.linspace(0, 1, nfe + 1, dtype=a0.dtype, device=a0.device)
    a = a0
    for k, (t0, t1) in enumerate(zip(grid[:-1], grid[1:])):
        s, t = t0.expand(a.shape[0]), t1.expand(a.shape[0])
        if head == "x1" and k == nfe - 1:
            # The last jump ends at t = 1: Exp_a((1 - s) Log_a(Pi_M h) / (1 - s)) = Pi_M h, so skip Log and Exp.
            return manifold.proj(net(a, (s, t), cond))
        a = flow_map(manifold, a, u_theta(net, manifold, head, a, s, t, cond), s, t)
    return a


class RMFP:
    """The method interface (as rfmp.RFMP): n_times = 2, the loss of Algorithm 1, a_0 from the prior, K jumps."""

    n_times = 2

    def __init__(self, manifold, head="x1", lambda_anchor=1.0, lambda_semi=1.0, eps=0.1, weight_velocity=False):
        if head not in HEADS:
            raise ValueError(f"head must be one of {HEADS}, got {head!r}")
        if not lambda_anchor > 0:
            raise ValueError(f"lambda_anchor must be > 0 (the anchor is the only term that sees data), got {lambda_anchor}")
        self.manifold, self.head, self.eps = manifold, head, eps
        self.lambda_anchor, self.lambda_semi = lambda_anchor, lambda_semi
        self.weighted = head == "x1" or weight_velocity

    def weight(self, tau):
        """The pole weight w(tau) where the head needs it, else None. Sec. III-B-2: the endpoint head of Eq. (11)
        divides by 1 - s and so needs w; the velocity head has no denominator and, as the paper says, no w
        (weight_velocity=True applies it there too, as this code did before; measured in `git show ae17340:RESULTS.md`)."""
        return pole_weight(tau, self.eps) if self.weighted else None

    def draw(self, shape, dtype=torch.float32, device=None):
        """The random times of one step for chunks of `shape` (B, Tp, D): the anchor time and s <= r <= t."""
        s, r, t = sample_semigroup_times(shape[0], dtype, device)
        return {"s_anchor": sample_anchor_time(shape[0], dtype, device), "s": s, "r": r, "t": t}

    def loss(self, net, a0, a1, cond, draws=None):
        """Algorithm 1 as computed for training (its line-by-line form is the oracle of tests/test_rmfp.py): the
        anchor and the jump, the two evaluations that carry the gradient, in one batched forward and backward."""
        M, head, n = self.manifold, self.head, a0.shape[0]
        d = draws if draws is not None else self.draw(a1.shape, a1.dtype, a1.device)
        a_anchor, da_anchor = M.geodesic(a0, a1, as_time(d["s_anchor"], a0))
        a_s, _ = M.geodesic(a0, a1, as_time(d["s"], a0))
        target = bootstrap_target(net, M, head, a_s, d["s"], d["r"], d["t"], cond)  # two frozen NFEs, no graph
        both = None if cond is None else torch.cat([cond, cond])
        u = u_theta(net, M, head, torch.cat([a_anchor, a_s]), torch.cat([d["s_anchor"], d["s"]]),
                    torch.cat([d["s_anchor"], d["t"]]), both)  # (2B, Tp, D): u(a_sa, s_a, s_a) and u(a_s, s, t)
        anchor = anchor_loss(M, a_anchor, u[:n], da_anchor, self.weight(d["s_anchor"]))
        semi = semigroup_loss(M, a_s, u[n:], target, self.weight(d["r"]))
        loss = total_loss(anchor, semi, self.lambda_anchor, self.lambda_semi)
        return loss, {"anchor": anchor.detach(), "semi": semi.detach()}

    def initial_point(self, prior, shape, generator=None):
        """a_0 ~ rho_0 for a batch of chunks: shape = (B, Tp)."""
        return prior.sample(shape, generator)

    def sample(self, net, a0, cond, nfe):
        return sample(net, self.manifold, self.head, a0, cond, nfe)
