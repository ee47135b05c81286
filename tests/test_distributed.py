"""train.py under torchrun: data-parallel training equals one process at the effective batch; resume works."""
import subprocess
import sys

import torch

import policy
from conftest import ROOT, TINY

LASA = ["--task", "lasa", "--data", "CShape", "--method", "rmfp-x1", *TINY, "--epochs", "1"]


def train(*args, processes=1):
    launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={processes}"]
    command = (launcher if processes > 1 else [sys.executable]) + ["train.py", *LASA, *args]
    result = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    return result


def weights(folder):
    return policy.load_checkpoint(folder / "ckpt", training=True)["model"]


def test_two_processes_equal_one_at_the_doubled_batch(tmp_path):
    result = train("--batch-size", "32", "--max-steps", "6", "--out", str(tmp_path / "ddp"), processes=2)
    assert "2 processes x batch 32 = effective batch 64" in result.stderr
    train("--batch-size", "64", "--max-steps", "6", "--out", str(tmp_path / "single"))
    ddp, single = weights(tmp_path / "ddp"), weights(tmp_path / "single")
    assert max((ddp[k] - single[k]).abs().max().item() for k in ddp) < 1e-5
    # one process at the per-process batch is a different run: the agreement above is not trivial
    train("--batch-size", "32", "--max-steps", "6", "--out", str(tmp_path / "half"))
    half = weights(tmp_path / "half")
    assert max((ddp[k] - half[k]).abs().max().item() for k in ddp) > 1e-3


def test_resume_under_torchrun_continues_the_same_run(tmp_path):
    common = ["--batch-size", "32", "--checkpoint-every", "3"]
    train(*common, "--max-steps", "8", "--out", str(tmp_path / "whole"), processes=2)
    train(*common, "--max-steps", "3", "--out", str(tmp_path / "parts"), processes=2)
    train(*common, "--max-steps", "8", "--out", str(tmp_path / "parts"), "--resume", processes=2)
    whole, parts = weights(tmp_path / "whole"), weights(tmp_path / "parts")
    assert all(torch.equal(whole[k], parts[k]) for k in whole)
    assert policy.load_checkpoint(tmp_path / "parts" / "ckpt")["world_size"] == 2
