"""deploy/export.py: the exported ONNX graph against policy.Policy on the same observations and prior draws, for the
LASA (S^2), Push-T (S^2), Franka Kitchen (R^3 x S^3 x R^2) and two-camera policies; the command as users type it."""
import numpy as np
import pytest
import torch

pytest.importorskip("onnxruntime")
pytest.importorskip("onnxscript")

from deploy import export, serve  # noqa: E402
from conftest import TINY, run  # noqa: E402
from manifolds import Euclidean, Power, Product, Sphere  # noqa: E402
from priors import make_prior  # noqa: E402
from policy import Normalizer, Policy, build_net, make_method  # noqa: E402

KITCHEN = Product(Euclidean(3), Sphere(3), Euclidean(2))


def off_manifold(action, chunk):
    """The largest distance of a chunk's coordinates from the manifold: |x - Pi_M(x)|."""
    chunk = torch.as_tensor(chunk, dtype=torch.float64)
    return (chunk - action.proj(chunk)).abs().max().item()


def tiny_policy(action, obs_dim, method="rmfp-x1", cameras=None, seed=0):
    """A policy of random tiny weights and a normaliser far from the identity (latency does not need training)."""
    torch.manual_seed(seed)
    factors = getattr(action, "factors", (action,))
    centers = [Sphere(f.dim).proj(torch.randn(f.ambient_dim) + 2) for f in factors if isinstance(f, Sphere)]
    m = make_method(method, Power(action, 16), 1.0, 1.0, centers)
    spec = {"action_dim": action.ambient_dim, "obs_dim": obs_dim, "obs_horizon": 2, "n_times": m.n_times,
            "down_dims": (8,), "kernel_size": 5, "n_groups": 4, "time_embed_dim": 8}  # one level: a short graph
    if cameras:
        spec["cameras"] = cameras
    normalizer = Normalizer(torch.randn(obs_dim) * 3, torch.rand(obs_dim) + 0.5)
    policy = Policy(build_net(spec), m, make_prior(action, sphere="hemi", means=centers), normalizer, 16)
    meta = {"method": method, "lambda_anchor": 1.0, "lambda_semi": 1.0, "manifold": repr(action),
            "prior": {"sphere": "hemi", "scale": 1.0, "means": [c.tolist() for c in centers]},
            "horizons": {"observation": 2, "prediction": 16, "action": 8}, "obs_dim": obs_dim, "cameras": cameras or {}}
    return policy, meta


def assert_parity(policy, exported, action, nfe, batch=5):
    obs = export.example_observation(policy, batch, seed=7)
    for seed in (0, 1):
        expected = policy(obs, nfe, torch.Generator().manual_seed(seed))
        chunk = exported(obs, nfe, torch.Generator().manual_seed(seed))
        assert chunk.shape == expected.shape == (batch, 16, action.ambient_dim)
        assert np.abs(chunk - expected).max() < 1e-5
        assert off_manifold(action, chunk) < 1e-6


def test_export_command_on_a_trained_lasa_run_matches_the_policy(tmp_path):
    run("train.py", "--task", "lasa", "--data", "CShape", *TINY, "--epochs", "1", "--max-steps", "2",
        "--out", str(tmp_path / "run"))
    out = run("-m", "deploy.export", "--ckpt", str(tmp_path / "run"), "--out", str(tmp_path / "lasa.onnx")).stdout
    assert "largest difference" in out
    exported = export.OnnxPolicy(tmp_path / "lasa.onnx", threads=1)
    assert exported.meta["method"] == "rmfp-x1" and exported.meta["nfe"] == 1
    assert [i.name for i in exported.session.get_inputs()] == ["state", "a0"]
    assert_parity(Policy.from_pretrained(tmp_path / "run"), exported, Sphere(2), 1)
    with pytest.raises(ValueError, match="exported at --nfe 1, not 2"):
        exported(np.zeros((1, 2, 3)), nfe=2)


@pytest.mark.parametrize("name, action, obs_dim, cameras, method, nfe", [
    ("pusht", Sphere(2), 20, None, "rmfp-x1", 1),
    ("kitchen", KITCHEN, 60, None, "rmfp-x1", 1),
    ("cameras", Euclidean(7), 7, {"front": (16, 16), "wrist": (16, 24)}, "rmfp-x1", 1),
    ("lasa-nfe2", Sphere(2), 3, None, "rmfp-x1", 2),  # a jump through Sphere.log, with its cut-locus fallback
])
def test_exported_graph_matches_the_policy(tmp_path, name, action, obs_dim, cameras, method, nfe):
    policy, meta = tiny_policy(action, obs_dim, method, cameras)
    path = export.export_policy(policy, tmp_path / f"{name}.onnx", nfe, {**meta, "nfe": nfe})
    exported = export.OnnxPolicy(path, threads=1)
    assert [i.name for i in exported.session.get_inputs()] == ["state", *(cameras or {}), "a0"]
    assert_parity(policy, exported, action, nfe)
    # the normaliser's statistics ride in the metadata: the policy server bounds states by them (--max-state-z)
    statistics = serve.OnnxBackend(exported).statistics
    for kept, own in zip(statistics, (policy.normalizer.mean, policy.normalizer.std)):
        np.testing.assert_array_equal(kept, own.double().numpy())


class BranchingMethod:
    """A sampler that branches on a tensor's value: not one graph."""

    def __init__(self, method):
        self.method = method

    def initial_point(self, prior, shape, generator=None):
        return self.method.initial_point(prior, shape, generator)

    def sample(self, net, a0, cond, nfe):
        return a0 if a0.sum() > 0 else -a0


def test_a_sampler_that_is_not_one_graph_is_refused_with_the_reason(tmp_path):
    policy, _ = tiny_policy(Sphere(2), 3)
    policy.method = BranchingMethod(policy.method)
    with pytest.raises(ValueError, match=r"BranchingMethod sampler at --nfe 1 could not be traced into one graph: .*"
                                         r"a branch on a tensor's value: test_export.py:\d+ in sample"):
        export.export_policy(policy, tmp_path / "x.onnx")
    assert not (tmp_path / "x.onnx").exists()
