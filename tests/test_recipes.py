"""recipes.py: the paper's recipe is rmfp.RMFP.loss bit for bit; each recipe changes what its docstring says and
nothing else, checked against the exact flow map of a known field and against the formulas it cites."""
import dataclasses
import math

import pytest
import torch

import recipes
import rmfp
from manifolds import Euclidean, Power, Sphere

torch.set_num_threads(1)


class ExactFlow(torch.nn.Module):
    """The endpoint head's exact network for data at the point c of S^2 (every path ends at c): h = c, so that
    u_theta = Log_a(c) / (1 - s) is the exact average velocity at every (s, t)."""

    def __init__(self, c):
        super().__init__()
        self.c, self.w = c, torch.nn.Parameter(torch.zeros(()))

    def forward(self, a, times, cond):
        return self.c.expand_as(a) + 0 * self.w


def chunks(b=8, tp=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    A = Sphere(2)
    a0 = A.proj(torch.randn(b, tp, 3, generator=g))
    a1 = A.proj(torch.randn(b, tp, 3, generator=g) + torch.tensor([0.0, 0.0, 3.0]))
    return Power(A, tp), a0, a1


class Net(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = torch.nn.Linear(5, 3)

    def forward(self, a, times, cond):
        s, t = times
        x = torch.cat([a, s[:, None, None].expand(*a.shape[:2], 1), t[:, None, None].expand(*a.shape[:2], 1)], -1)
        return self.lin(x)


def test_the_papers_recipe_is_rmfp_loss_bit_for_bit():
    M, a0, a1 = chunks()
    method, net = rmfp.RMFP(M, "x1", lambda_semi=5.0), Net()
    torch.manual_seed(3)
    d = recipes.draw(recipes.RECIPES["paper"], method, a1.shape, 0.4)
    torch.manual_seed(3)
    assert all(torch.equal(d[k], v) for k, v in method.draw(a1.shape).items())
    loss, _ = recipes.recipe_loss(recipes.RECIPES["paper"], method, net, a0, a1, None, d, 0.4, ema=Net())
    expected, _ = method.loss(net, a0, a1, None, d)
    assert torch.equal(loss, expected)


@pytest.mark.parametrize("legs", [2, 4, 8])
def test_legs_target_with_the_exact_flow_map_is_the_exact_average_velocity(legs):
    M, a0, _ = chunks()
    c = Sphere(2).proj(torch.tensor([0.3, -0.2, 1.0]))
    net = ExactFlow(c)
    s, r, t = torch.full((8,), 0.1), torch.full((8,), 0.4), torch.full((8,), 0.9)
    target = recipes.legs_target(net, M, "x1", a0, s, r, t, None, legs)
    exact = rmfp.average_velocity(M, a0, rmfp.flow_map(M, a0, rmfp.u_theta(net, M, "x1", a0, s, t, None), s, t), s, t)
    assert torch.allclose(target, exact, atol=1e-5)
    if legs == 2:
        assert torch.equal(target, rmfp.bootstrap_target(net, M, "x1", a0, s, r, t, None))  # Eq. (6)


def test_legs4_evaluates_four_frozen_jumps_on_equal_halves():
    M, a0, _ = chunks()
    seen = []

    class Spy(Net):
        def forward(self, a, times, cond):
            seen.append((times[0][0].item(), times[1][0].item()))
            return super().forward(a, times, cond)
    s, r, t = torch.full((8,), 0.0), torch.full((8,), 0.4), torch.full((8,), 1.0)
    recipes.legs_target(Spy(), M, "v", a0, s, r, t, None, 4)
    assert [(round(x, 6), round(y, 6)) for x, y in seen] == [(0.0, 0.2), (0.2, 0.4), (0.4, 0.7), (0.7, 1.0)]


def test_the_curriculum_caps_the_interval_and_keeps_its_end_and_contraction():
    M, _, a1 = chunks(b=4000)
    method = rmfp.RMFP(M, "v")
    recipe = recipes.RECIPES["curriculum"]
    torch.manual_seed(0)
    paper = method.draw(a1.shape)
    for progress, cap in ((0.0, 0.1), (0.25, 0.55), (0.5, 1.0), (0.9, 1.0)):
        torch.manual_seed(0)
        d = recipes.draw(recipe, method, a1.shape, progress)
        length = d["t"] - d["s"] / 0.99
        assert torch.equal(d["t"], paper["t"]) and torch.allclose(d["r"], 0.99 * (d["s"] / 0.99 + d["t"]) / 2)
        assert torch.allclose(length, (paper["t"] - paper["s"] / 0.99) * cap, atol=1e-6)
        assert (d["s"] >= 0).all() and (d["s"] <= d["r"]).all() and (d["r"] < 1).all()


def test_aligned_draws_put_their_share_on_the_one_nfe_jump():
    M, _, a1 = chunks(b=20000)
    torch.manual_seed(0)
    d = recipes.draw(recipes.RECIPES["aligned"], rmfp.RMFP(M, "v"), a1.shape, 0.5)
    on = (d["s"] == 0) & (d["t"] == 1)
    assert abs(on.float().mean().item() - 0.1) < 0.01
    assert torch.allclose(d["r"][on], torch.tensor(0.495))


def test_adaptive_weighting_gives_each_sample_the_meanflow_weight():
    M, a0, a1 = chunks()
    residual = torch.randn_like(a0)
    residual = M.proj_tangent(a0, residual)
    recipe = dataclasses.replace(recipes.RECIPES["adaptive"], adaptive_power=1.0, adaptive_c=0.01)
    w = recipes._adaptive(recipe, M, a0, residual, None)
    sq = M.inner(a0, residual, residual)
    weighted = rmfp.semigroup_loss(M, a0, residual, torch.zeros_like(residual), w)
    assert torch.allclose(weighted, (sq / (sq + 0.01)).mean())  # sg(1 / (||res||^2 + c)) ||res||^2, Geng et al.
    pole = torch.full((8,), 0.5)
    both = recipes._adaptive(recipe, M, a0, residual, pole)
    assert torch.allclose(both, pole / (0.25 * sq + 0.01).sqrt())


def test_schedules_of_the_two_weights():
    M, _, _ = chunks()
    method = rmfp.RMFP(M, "x1", lambda_semi=5.0)
    assert recipes.weights(recipes.RECIPES["semi-ramp"], method, 0.15) == (1.0, 2.5)
    assert recipes.weights(recipes.RECIPES["semi-ramp"], method, 0.5) == (1.0, 5.0)
    assert recipes.weights(recipes.RECIPES["warm-start"], method, 0.1) == (1.0, 0.0)
    assert recipes.weights(recipes.RECIPES["warm-start"], method, 0.3) == (1.0, 5.0)


def test_the_warm_start_is_the_anchor_alone_with_one_forward():
    M, a0, a1 = chunks()
    method = rmfp.RMFP(M, "x1")
    calls = []

    class Count(Net):
        def forward(self, a, times, cond):
            calls.append(a.shape[0])
            return super().forward(a, times, cond)
    d = method.draw(a1.shape)
    loss, parts = recipes.recipe_loss(recipes.RECIPES["warm-start"], method, Count(), a0, a1, None, d, 0.1)
    a_anchor, da = M.geodesic(a0, a1, d["s_anchor"][:, None, None])
    net = Count()
    net.load_state_dict(Count().state_dict())
    assert calls == [8] and parts["semi"] == 0
    assert recipes.step_cost(recipes.RECIPES["warm-start"], 0.1) == 3 / 8


def test_the_ema_target_takes_the_teachers_weights():
    M, a0, a1 = chunks()
    method, net, teacher = rmfp.RMFP(M, "v"), Net(), Net()
    d = method.draw(a1.shape)
    mine, _ = recipes.recipe_loss(recipes.RECIPES["ema-target"], method, net, a0, a1, None, d, 0.5, ema=teacher)
    # the same loss as the paper's with the teacher's target: a network whose frozen legs are the teacher's
    a_s, _ = M.geodesic(a0, a1, d["s"][:, None, None])
    target = rmfp.bootstrap_target(teacher, M, "v", a_s, d["s"], d["r"], d["t"], None)
    u_st = rmfp.u_theta(net, M, "v", a_s, d["s"], d["t"], None)
    a_anchor, da = M.geodesic(a0, a1, d["s_anchor"][:, None, None])
    u_ss = rmfp.u_theta(net, M, "v", a_anchor, d["s_anchor"], d["s_anchor"], None)
    expected = rmfp.anchor_loss(M, a_anchor, u_ss, da) + rmfp.semigroup_loss(M, a_s, u_st, target)
    assert torch.allclose(mine, expected, atol=1e-6)
    paper, _ = recipes.recipe_loss(recipes.RECIPES["paper"], method, net, a0, a1, None, d, 0.5)
    assert not torch.allclose(mine, paper)


def test_velocity_skip_is_exact_for_data_at_its_centre():
    """With F = 0 the skip alone is the exact average velocity when every demonstrated action is the centre c."""
    M, a0, _ = chunks()
    c = Sphere(2).proj(torch.tensor([0.3, -0.2, 1.0]))

    class Zero(torch.nn.Module):
        def forward(self, a, times, cond):
            return torch.zeros_like(a)
    net = recipes.VelocitySkip(Zero(), M, c)
    s, t = torch.full((8,), 0.2), torch.full((8,), 1.0)
    jump = rmfp.flow_map(M, a0, rmfp.u_theta(net, M, "v", a0, s, t, None), s, t)
    # from s = 0.2 the path to c has 1 - s = 0.8 left: the jump to t = 1 lands on c
    assert torch.allclose(jump, c.expand_as(jump), atol=1e-5)
    half = rmfp.flow_map(M, a0, rmfp.u_theta(net, M, "v", a0, s, torch.full((8,), 0.6), None), s, torch.full((8,), 0.6))
    assert torch.allclose(M.dist(a0, half), M.dist(a0, c.expand_as(a0)) / 2, atol=1e-5)  # half of what is left


def test_the_gaussian_skip_is_the_flat_exact_velocity_for_gaussian_data():
    """On R^1 with a0 ~ N(c, p) and a1 ~ N(c, d), E[a1 - a0 | a_s = x] = c_skip(s) (c - x) exactly (jointly Gaussian,
    zero mean): checked by regression on samples, then the module's output against it."""
    torch.manual_seed(0)
    n, c, p, d, s = 400000, 0.7, 1.5, 0.09, 0.6
    a0, a1 = c + p ** 0.5 * torch.randn(n), c + d ** 0.5 * torch.randn(n)
    x, v = (1 - s) * a0 + s * a1, a1 - a0
    slope = (v * (x - c)).mean() / ((x - c) ** 2).mean()
    c_skip = ((1 - s) * p - s * d) / ((1 - s) ** 2 * p + s ** 2 * d)
    assert abs(-slope.item() - c_skip) < 0.02 * abs(c_skip)
    M = Power(Euclidean(1), 1)
    net = recipes.VelocitySkip(type("Zero", (torch.nn.Module,), {"forward": lambda self, a, t, o: 0 * a})(), M,
                               torch.tensor([c]), (p, d))
    point = torch.tensor([[[0.2]]])
    h = net(point, (torch.tensor([s]), torch.tensor([1.0])), None)
    assert torch.allclose(h, torch.tensor([[[c_skip * (c - 0.2)]]]))
    assert torch.allclose(net(point, (torch.tensor([1.0]), torch.tensor([1.0])), None), -torch.tensor([[[c - 0.2]]]))


def test_fast_is_the_ema_target_on_the_velocity_head_and_the_papers_on_the_endpoint_head():
    M, a0, a1 = chunks()
    fast, teacher = recipes.RECIPES["fast"], Net()
    for head, same_as in (("v", "ema-target"), ("x1", "paper")):
        method, net = rmfp.RMFP(M, head), Net()
        d = method.draw(a1.shape)
        mine, _ = recipes.recipe_loss(fast, method, net, a0, a1, None, d, 0.5, ema=teacher)
        theirs, _ = recipes.recipe_loss(recipes.RECIPES[same_as], method, net, a0, a1, None, d, 0.5, ema=teacher)
        assert torch.equal(mine, theirs)
    assert recipes.is_paper(fast, "x1") and not recipes.is_paper(fast, "v") and not recipes.is_paper(fast)


def test_a_tables_recipe_runs_the_methods_it_changes_at_the_papers_compute_and_shares_the_others_runs():
    from benchmarks.runs import Recipe

    base = ["--task", "lasa", "--method", "rmfp-v", "--data", "WShape"]
    fast = Recipe("fast")
    assert fast.run("WShape-rmfp-v", "rmfp-v", base, 100) == ("WShape-rmfp-v-fast", [*base, "--recipe", "fast"], 100)
    for method in ("rmfp-x1", "rfmp", "rdp-eps"):  # the paper's recipe on these: the paper table's run
        assert fast.run(f"WShape-{method}", method, base, 100) == (f"WShape-{method}", base, 100)
    assert Recipe("legs4").run("m", "rmfp-x1", [], 100) == ("m-legs4", ["--recipe", "legs4"], 80)  # step cost 10/8
    assert fast.result("table1_lasa") == "table1_lasa_fast" and Recipe("paper").result("table1_lasa") == "table1_lasa"
    assert Recipe("paper").notes(["rmfp-v"], 100, {}) == [] and Recipe("paper").code() == []
    with pytest.raises(ValueError, match="--recipe must be one of"):
        Recipe("fastest")


def test_a_recipes_table_notes_the_paper_recipes_rows_of_the_same_methods(tmp_path):
    import json
    from benchmarks.runs import Recipe

    paper = {"commit": "a" * 40, "trained_at": [{"commit": "b" * 40}], "seeds": [0],
             "metrics": [{"key": "dtw", "label": "DTW", "format": ".3f"}],
             "rows": [{"method": "RMF-v", "nfe": 1, "dtw": 0.1037}, {"method": "RMF-v", "nfe": 10, "dtw": 0.077},
                      {"method": "RMF-x1", "nfe": 1, "dtw": 0.036}]}
    (tmp_path / "table1_lasa.json").write_text(json.dumps(paper))
    notes = Recipe("fast").notes(["rmfp-v", "rmfp-x1"], 100, {"rmfp-v": "RMF-v", "rmfp-x1": "RMF-x1"}, "table1_lasa",
                                 str(tmp_path))
    assert notes == ["--recipe fast: RMF-v fast at 100 epochs, RMF-x1 the paper's recipe (the paper table's runs)",
                     "The same methods under the paper's recipe (table1_lasa.json, trained at bbbbbbb, seeds 0): "
                     "RMF-v DTW 0.104, 0.077 at NFE 1, 10."]  # x1 is the paper's run itself: not repeated
    assert Recipe("fast").notes(["rmfp-v"], 100, {}, "table9", str(tmp_path)) == ["--recipe fast: rmfp-v fast at 100 epochs"]
