"""benchmarks/consistency.py: the one jump's distance to K jumps, against flow maps whose K-jump chunks are known in
closed form, and the script end to end on a tiny run."""
import json

import pytest
import torch

import rmfp
import train
from manifolds import Euclidean, Power, Sphere
from benchmarks import consistency

torch.set_num_threads(1)


class Contracting(torch.nn.Module):
    """h = -a on R^2: u(a, s, t) = -a, so one jump s -> t maps a to a (1 - (t - s)) and K jumps over [0, 1]
    map a0 to a0 (1 - 1/K)^K."""

    def forward(self, a, times, cond):
        return -a


class Endpoint(torch.nn.Module):
    """The endpoint head's exact network for data at the point c of S^2: every K gives c."""

    def __init__(self, c):
        super().__init__()
        self.c = c

    def forward(self, a, times, cond):
        return self.c.expand_as(a)


@pytest.mark.parametrize("k", [2, 4, 8])
def test_the_gap_of_a_contracting_field_is_its_closed_form(k):
    M = Power(Euclidean(2), 3)
    a0 = torch.randn(5, 3, 2, generator=torch.Generator().manual_seed(0))
    gap = consistency.jump_gap(rmfp.RMFP(M, "v"), Contracting(), a0, None, (k,))[k]
    assert torch.allclose(gap, a0.norm(dim=-1) * (1 - 1 / k) ** k, atol=1e-6)  # one jump lands on 0


def test_an_exact_flow_map_has_no_gap_at_any_k():
    M = Power(Sphere(2), 4)
    a0 = Sphere(2).proj(torch.randn(6, 4, 3, generator=torch.Generator().manual_seed(1)))
    c = Sphere(2).proj(torch.tensor([0.2, 0.1, 1.0]))
    gaps = consistency.jump_gap(rmfp.RMFP(M, "x1"), Endpoint(c), a0, None, (2, 4, 16))
    assert all(g.abs().max() < 1e-5 for g in gaps.values())


def test_the_script_records_each_run_and_k(tmp_path):
    run = tmp_path / "run"
    train.main(["--task", "lasa", "--method", "rmfp-x1", "--down-dims", "8", "16", "--time-embed-dim", "8",
                "--n-groups", "4", "--max-steps", "4", "--threads", "1", "--out", str(run)])
    rows = consistency.main(["--runs", str(run), "--jumps", "1", "2", "16", "--windows", "8",
                             "--results", str(tmp_path / "results")])
    assert [r["nfe"] for r in rows] == [1, 2, 16] and rows[0]["to_one"] == 0.0
    assert all(r["to_one"] >= 0 and r["to_demo"] > 0 for r in rows)
    data = json.loads((tmp_path / "results" / "consistency.json").read_text())
    assert list(data["probes"]) == ["lasa rmfp-x1 --down-dims 8 16 --n-groups 4 --time-embed-dim 8 | nfe 1 2 16"]
    assert (tmp_path / "results" / "consistency.png").exists()


def test_the_training_curves_log_the_jump_gap_of_rmf_and_a_recipes_state(tmp_path):
    import curves
    tiny = ["--task", "lasa", "--down-dims", "8", "16", "--time-embed-dim", "8", "--n-groups", "4", "--max-steps", "6",
            "--threads", "1", "--log-every", "2", "--warmup-steps", "2"]
    train.main([*tiny, "--method", "rmfp-x1", "--recipe", "semi-ramp", "--out", str(tmp_path / "rmf")])
    train.main([*tiny, "--method", "rfmp", "--out", str(tmp_path / "rfm")])
    rmf, rfm = curves.read(tmp_path / "rmf" / "curves.csv"), curves.read(tmp_path / "rfm" / "curves.csv")
    assert [r["step"] for r in rmf] == [2, 4, 6] and rmf[-1]["jump_gap16"] > 0 and rmf[0]["jump_gap16"] is None
    total = 100 * (7 * 200 // 64)  # LASA's default epochs over the 1400 windows, batch 64
    assert [r["lambda_semi"] for r in rmf] == pytest.approx([5.0 * s / total / 0.3 for s in (2, 4, 6)])
    assert "jump_gap16" not in rfm[-1] and "lambda_semi" not in rfm[-1]
