"""Training recipes for RMFP beyond the paper: `python train.py --recipe NAME`, recorded in the checkpoint.

The paper's recipe (Algorithm 1 with Sec. III-C's time laws, rmfp.RMFP.loss) is the default, `paper`, and runs
rmfp.py's code untouched. A recipe changes which times are drawn, when each term of Eq. (12) is on and with what
weight, and which weights give the bootstrap target of Eq. (6); the losses are rmfp.py's functions. Each field
of Recipe is one change, named after its source; RECIPES names the combinations that train.py accepts, and
docs/methods.md ("Beyond the paper") gives each one's measured effect.

    recipe = RECIPES["ema-target"]
    loss, parts = recipe_loss(recipe, method, net, a0, a1, cond, draws, progress, ema=ema_net)

`progress` is the share of the run's steps done (0 at the first step, 1 after the last), so that a schedule
over training is the same at any budget.

Exports: Recipe, RECIPES, is_paper, draw, weights, state, legs_target, recipe_loss, step_cost, jump_gap, VelocitySkip.
"""
import dataclasses
import math

import torch

import rmfp
from manifolds import as_time


@dataclasses.dataclass(frozen=True)
class Recipe:
    name: str = "paper"
    """the recipe's name in RECIPES"""
    target: str = "current"
    """whose weights give the bootstrap target of Eq. (6): current (the paper's) or ema, the EMA weights, as a
    consistency model's teacher (Song et al. 2023, "Consistency Models")"""
    legs: int = 2
    """frozen jumps of the bootstrap target: 2 is Eq. (7)-(8); 2k splits each of s -> r and r -> t into k equal
    jumps, whose short intervals are learned first (the semigroup identity Eq. (5), applied k times)"""
    adaptive_power: float = 0.0
    """MeanFlow's adaptive loss weighting (Geng et al. 2025, "Mean Flows for One-step Generative Modeling",
    Sec. 4.3): each sample's squared residual weighted by sg(1 / (||residual||^2 + c)^p), on both terms; 0 is off"""
    adaptive_c: float = 1e-3
    """the c of the adaptive weighting"""
    curriculum: float = 0.0
    """interval curriculum (Kim et al., CVPR 2026, "Understanding, Accelerating, and Improving MeanFlow Training":
    the instantaneous field first, then short to long intervals): over this share of the run the semigroup
    lengths are capped by a cap rising linearly from 0.1 to 1; 0 is off"""
    long_share: float = 0.0
    """inference-aligned intervals (Frans et al. 2024, "One Step Diffusion via Shortcut Models": train on the step
    sizes you sample with): this share of the semigroup draws (after the curriculum, if any) is the jump (0, 1)
    that one NFE takes, with r at its midpoint as the time law places it; 0 is off"""
    semi_ramp: float = 0.0
    """lambda_semi rises linearly from 0 to its value over this share of the run (the first part of the run is
    mostly the anchor, RFMP's field); 0 is off"""
    warm_start: float = 0.0
    """the anchor term alone (one forward with a graph, about RFMP's cost a step) for this share of the run, then
    the full loss; 0 is off"""
    heads: tuple[str, ...] = ("v", "x1")
    """the heads the recipe changes; on another head it trains the paper's recipe"""


RECIPES = {recipe.name: recipe for recipe in (
    Recipe(),
    Recipe("ema-target", target="ema"),
    Recipe("legs4", legs=4),
    Recipe("adaptive", adaptive_power=1.0),
    Recipe("curriculum", curriculum=0.5),
    Recipe("aligned", long_share=0.1),
    Recipe("semi-ramp", semi_ramp=0.3),
    Recipe("warm-start", warm_start=0.2),
    # what the LASA screening recommends (RESULTS.md, "Beyond the paper"): the EMA target on the velocity head,
    # whose one jump and field it improved on LASA (on Push-T it improves the field and costs the one jump); the
    # paper's on the endpoint head, which no recipe tried improved
    Recipe("fast", target="ema", heads=("v",)),
)}


def is_paper(recipe, head=None):
    """Whether the recipe trains the paper's recipe (on `head`, where given)."""
    if head is not None and head not in recipe.heads:
        return True
    return dataclasses.replace(recipe, name="paper", heads=Recipe().heads) == Recipe()


def draw(recipe, method, shape, progress, dtype=torch.float32, device=None):
    """The random times of one step: the method's own draw (its Sec. III-C laws), then the recipe's changes to the
    semigroup interval (a cap on its length, a share moved to (0, 1)); the same random stream as method.draw
    until then, so that the paper's recipe draws exactly what rmfp.RMFP.draw draws."""
    d = method.draw(shape, dtype, device)
    if is_paper(recipe, getattr(method, "head", None)):
        return d
    if not {"s", "r", "t"} <= set(d) or not (recipe.curriculum or recipe.long_share):
        return d
    s, r, t = d["s"], d["r"], d["t"]
    if recipe.curriculum and progress < recipe.curriculum:
        cap = 0.1 + 0.9 * progress / recipe.curriculum
        # the contraction of Sec. III-C (s and r by 0.99) kept: lengths scaled about the interval's end t
        start = t - (t - s / 0.99) * cap
        s, r, t = 0.99 * start, 0.99 * (start + t) / 2, t
    if recipe.long_share:
        long = torch.rand(shape[0], dtype=dtype, device=device) < recipe.long_share
        zero, one = torch.zeros_like(s), torch.ones_like(t)
        s, r, t = torch.where(long, zero, s), torch.where(long, 0.99 * 0.5 * one, r), torch.where(long, one, t)
    return {**d, "s": s, "r": r, "t": t}


def weights(recipe, method, progress):
    """(lambda_anchor, lambda_semi) at this point of the run."""
    lambda_semi = method.lambda_semi
    if recipe.warm_start and progress < recipe.warm_start:
        return method.lambda_anchor, 0.0
    if recipe.semi_ramp and progress < recipe.semi_ramp:
        lambda_semi *= progress / recipe.semi_ramp
    return method.lambda_anchor, lambda_semi


def state(recipe, method, progress):
    """What the recipe moves at this point of the run, for the training curves: the weight of L_semi and the cap
    on the semigroup interval's length ({} for the paper's recipe, which moves nothing)."""
    if is_paper(recipe, getattr(method, "head", None)):
        return {}
    cap = 0.1 + 0.9 * progress / recipe.curriculum if recipe.curriculum and progress < recipe.curriculum else 1.0
    return {"lambda_semi": weights(recipe, method, progress)[1], "interval_cap": cap}


@torch.no_grad()
def legs_target(net, manifold, head, a_s, s, r, t, cond, legs):
    """u_hat = Log_{a_s}(sg[a~_t]) / (t - s), a~_t from `legs` frozen jumps: legs / 2 equal ones on s -> r, as many
    on r -> t. legs = 2 is rmfp.bootstrap_target, Eq. (6)-(8)."""
    if legs == 2:
        return rmfp.bootstrap_target(net, manifold, head, a_s, s, r, t, cond)
    a, half = a_s, legs // 2
    for start, end in ((s, r), (r, t)):
        for k in range(half):
            t0, t1 = start + (end - start) * k / half, start + (end - start) * (k + 1) / half
            a = rmfp.flow_map(manifold, a, rmfp.u_theta(net, manifold, head, a, t0, t1, cond), t0, t1)
    return rmfp.average_velocity(manifold, a_s, a, s, t)


def _adaptive(recipe, manifold, a, residual, w):
    """The per-sample weight of a term under MeanFlow's adaptive weighting, folded into rmfp's w (which multiplies
    the residual inside the squared norm, so the loss weight 1 / (||w res||^2 + c)^p enters as its square root)."""
    if not recipe.adaptive_power:
        return w
    weighted = residual if w is None else as_time(w, a) * residual
    sq = manifold.inner(a, weighted, weighted).detach()  # (B,)
    scale = (sq + recipe.adaptive_c).pow(-recipe.adaptive_power / 2)
    return scale if w is None else w * scale


def recipe_loss(recipe, method, net, a0, a1, cond, draws, progress, ema=None):
    """The loss of one step under a recipe: rmfp.RMFP.loss itself for the paper's recipe (and for the baselines,
    which no recipe changes); otherwise the same two evaluations with a graph, the anchor at s_anchor and the
    jump s -> t, with the recipe's target, weights and per-sample weights."""
    if not isinstance(method, rmfp.RMFP) or is_paper(recipe, method.head):
        return method.loss(net, a0, a1, cond, draws)
    M, head, n, d = method.manifold, method.head, a0.shape[0], draws
    lambda_anchor, lambda_semi = weights(recipe, method, progress)
    a_anchor, da_anchor = M.geodesic(a0, a1, as_time(d["s_anchor"], a0))
    if lambda_semi == 0:  # the warm start: RFMP's cost, one forward with a graph
        u = rmfp.u_theta(net, M, head, a_anchor, d["s_anchor"], d["s_anchor"], cond)
        w = _adaptive(recipe, M, a_anchor, u - da_anchor, method.weight(d["s_anchor"]))
        anchor = rmfp.anchor_loss(M, a_anchor, u, da_anchor, w)
        return rmfp.total_loss(anchor, 0.0, lambda_anchor, 0.0), {"anchor": anchor.detach(),
                                                                  "semi": torch.zeros_like(anchor.detach())}
    a_s, _ = M.geodesic(a0, a1, as_time(d["s"], a0))
    teacher = ema if recipe.target == "ema" and ema is not None else net
    target = legs_target(teacher, M, head, a_s, d["s"], d["r"], d["t"], cond, recipe.legs)
    both = None if cond is None else torch.cat([cond, cond])
    u = rmfp.u_theta(net, M, head, torch.cat([a_anchor, a_s]), torch.cat([d["s_anchor"], d["s"]]),
                     torch.cat([d["s_anchor"], d["t"]]), both)
    w_anchor = _adaptive(recipe, M, a_anchor, u[:n] - da_anchor, method.weight(d["s_anchor"]))
    w_semi = _adaptive(recipe, M, a_s, u[n:] - target, method.weight(d["r"]))
    anchor = rmfp.anchor_loss(M, a_anchor, u[:n], da_anchor, w_anchor)
    semi = rmfp.semigroup_loss(M, a_s, u[n:], target, w_semi)
    loss = rmfp.total_loss(anchor, semi, lambda_anchor, lambda_semi)
    return loss, {"anchor": anchor.detach(), "semi": semi.detach()}


def step_cost(recipe, progress=0.5):
    """The network evaluations of one step relative to the paper's (2 frozen of B chunks, 2B with a graph, whose
    backward costs about twice its forward: 2 + 3 * 2 = 8 units), for equal-compute budgets."""
    if recipe.warm_start and progress < recipe.warm_start:
        return 3 / 8
    return (recipe.legs + 6) / 8


@torch.no_grad()
def jump_gap(method, net, a0, cond, jumps=(2, 4, 8, 16)):
    """{K: (B, Tp) distance on A between the one-jump chunk and the K-jump chunk from the same a0}: how much of the
    flow map is still to learn where the field (many short jumps) has it (benchmarks/consistency.py)."""
    one = method.sample(net, a0, cond, 1)
    return {k: method.manifold.factor.dist(one, method.sample(net, a0, cond, k)) for k in jumps}


SKIP_LAWS = ("point", "gaussian")
"""VelocitySkip's weights over time"""


class VelocitySkip(torch.nn.Module):
    """The velocity head with a skip to the data's centre, after EDM's c_skip (Karras et al. 2022, "Elucidating
    the Design Space of Diffusion-Based Generative Models", Sec. 5): h = F(a, s, t | o) + c_skip(s) Log_a(c), with
    c the Frechet mean of the demonstrated actions, so that the network learns what the data adds to the skip and a
    one-jump chunk from a_0 no longer has to cancel a_0 point by point. A network wrapper: u_theta (rmfp.py)
    projects h as ever. Two laws of c_skip:
        point      1 / max(1 - s, 0.1): Log_a(c) / (1 - s) is the exact average velocity when the data is the point c
        gaussian   ((1 - s) p - s d) / ((1 - s)^2 p + s^2 d), `spread` = (p, d): in flat space the exact velocity
                   E[a_1 - a_0 | a_s] when the prior and the data are Gaussians about c of variances p and d; 1 at
                   s = 0 as the point law, -1 at s = 1, where the point law's large skip is the network's to cancel"""

    def __init__(self, net, manifold, center, spread=None):
        super().__init__()
        self.net, self.manifold, self.spread = net, manifold, spread
        self.register_buffer("center", torch.as_tensor(center, dtype=torch.float32))  # (D,) a point of A

    def encode(self, obs):
        return self.net.encode(obs)

    def forward(self, a, times, cond):
        h = self.net(a, times, cond)  # (B, Tp, D)
        s = times[0]
        c = self.center.to(a.dtype).expand_as(a)
        if self.spread is None:
            return h + self.manifold.log(a, c) / as_time((1 - s).clamp_min(0.1), a)
        p, d = self.spread
        c_skip = ((1 - s) * p - s * d) / ((1 - s) ** 2 * p + s ** 2 * d)
        return h + self.manifold.log(a, c) * as_time(c_skip, a)
