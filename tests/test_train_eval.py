"""train.py and eval.py as their users run them, on a tiny budget; checkpoints, resume and bad files."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

import cli
import policy
import train
from conftest import ROOT, TINY, run

LASA = ["--task", "lasa", "--data", "CShape", *TINY]




def test_train_then_eval_produce_checkpoint_json_and_png(tmp_path):
    run("train.py", *LASA, "--method", "rmfp-v", "--epochs", "1", "--max-steps", "6", "--out", str(tmp_path))
    ckpt = tmp_path / "ckpt.pt"
    assert ckpt.is_file() and not list(tmp_path.glob("*.tmp"))
    state = policy.load_checkpoint(ckpt)
    assert state["step"] == 6 and state["config"]["method"] == "rmfp-v" and state["manifold"] == "Sphere(2)"
    assert state["config"]["lambda_semi"] == 5.0  # the paper's weight of L_semi on spherical LASA
    out = run("eval.py", "--ckpt", str(ckpt), "--nfe", "1", "2", "--json", str(tmp_path / "s.json"),
              "--figure", str(tmp_path / "f.png")).stdout
    assert "RMF-v" in out and "NFE 2" in out
    scores = json.loads((tmp_path / "s.json").read_text())
    assert [r["nfe"] for r in scores["results"]] == [1, 2]
    assert all(r["dtw"] > 0 and r["jerk"] > 0 and len(r["dtw_per_start"]) == 7 for r in scores["results"])
    assert (tmp_path / "f.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def final_weights(folder):
    return policy.load_checkpoint(folder / "ckpt.pt")["model"]


def test_killed_and_resumed_run_equals_uninterrupted_run(tmp_path):
    args = [*LASA, "--method", "rmfp-x1", "--epochs", "3", "--checkpoint-every", "5"]
    whole, broken = tmp_path / "whole", tmp_path / "broken"
    run("train.py", *args, "--out", str(whole))
    # start the same run, kill it hard once its first checkpoint exists, then resume it
    process = subprocess.Popen([sys.executable, "train.py", *args, "--out", str(broken)], cwd=ROOT,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not (broken / "ckpt.pt").exists() and time.time() < deadline:
        time.sleep(0.01)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    killed_at = policy.load_checkpoint(broken / "ckpt.pt")["step"]
    total = policy.load_checkpoint(whole / "ckpt.pt")["step"]
    assert 0 < killed_at < total
    run("train.py", *args, "--out", str(broken), "--resume")
    resumed, uninterrupted = final_weights(broken), final_weights(whole)
    assert all(torch.equal(resumed[k], uninterrupted[k]) for k in uninterrupted)
    # a resume with other options is refused by name
    result = run("train.py", *args, "--lr", "0.5", "--out", str(broken), "--resume", check=False)
    assert result.returncode and "lr" in result.stderr


def test_resume_accepts_a_checkpoint_older_than_an_option_only_at_its_default(tmp_path):
    args = [*LASA, "--method", "rfmp", "--epochs", "1", "--checkpoint-every", "2"]
    run("train.py", *args, "--max-steps", "2", "--out", str(tmp_path))
    state = policy.load_checkpoint(tmp_path / "ckpt.pt")
    del state["config"]["prior_scale"]  # as written before that option existed
    policy.save_checkpoint(tmp_path / "ckpt.pt", {k: v for k, v in state.items() if k != "format"})
    run("train.py", *args, "--max-steps", "4", "--out", str(tmp_path), "--resume")
    assert policy.load_checkpoint(tmp_path / "ckpt.pt")["step"] == 4
    result = run("train.py", *args, "--prior-scale", "2", "--max-steps", "6", "--out", str(tmp_path), "--resume",
                 check=False)
    assert result.returncode and "prior_scale" in result.stderr


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "ckpt.pt"
    policy.save_checkpoint(path, {"step": 1})

    def crash(obj, f):
        f.write(b"partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", crash)
    with pytest.raises(KeyboardInterrupt):
        policy.save_checkpoint(path, {"step": 2})
    assert policy.load_checkpoint(path)["step"] == 1 and [p.name for p in tmp_path.iterdir()] == ["ckpt.pt"]


def test_truncated_and_foreign_checkpoints_get_clear_errors(tmp_path):
    good = tmp_path / "good.pt"
    policy.save_checkpoint(good, {"step": 3, "weights": torch.randn(1000)})
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(ValueError, match="truncated.pt is not a readable checkpoint"):
        policy.load_checkpoint(truncated)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {}}, foreign)
    with pytest.raises(ValueError, match="foreign.pt is not an RMFP checkpoint"):
        policy.load_checkpoint(foreign)
    with pytest.raises(FileNotFoundError, match="no checkpoint at"):
        policy.load_checkpoint(tmp_path / "missing.pt")
    result = run("eval.py", "--ckpt", str(truncated), check=False)
    assert result.returncode and "not a readable checkpoint" in result.stderr and "Traceback" not in result.stderr


def test_command_line_comes_from_the_dataclasses():
    docs = cli.field_docs(train.Args)
    assert docs["lambda_semi"].startswith("weight of L_semi") and set(docs) >= {"epochs", "seed", "resume", "method"}
    args = cli.parse(train.Args, ["--epochs", "7", "--down-dims", "8", "16", "--resume", "--lambda-semi", "2"])
    assert args.epochs == 7 and args.net.down_dims == (8, 16) and args.resume and args.lambda_semi == 2.0
    assert cli.from_dict(train.Args, __import__("dataclasses").asdict(args)) == args
    help_text = run("train.py", "--help").stdout
    assert "weight of L_semi" in help_text and "--no-resume" in help_text


def test_lasa_table_benchmark_runs_end_to_end(tmp_path):
    out = tmp_path / "table"
    result = run("-m", "benchmarks.lasa_table", "--out", str(out), "--shapes", "CShape", "--methods", "rfmp", "rmfp-v",
                 "--epochs", "1", "--jobs", "2", "--", *LASA[4:], "--max-steps", "3")
    assert "Table I" in result.stdout and "RMF-v" in result.stdout and "(0.033)" in result.stdout
    table = json.loads((out / "table.json").read_text())
    assert set(table["table"]) == {"rfmp", "rmfp-v"} and len(table["table"]["rfmp"]) == 4
    assert (out / "nfe_sweep.png").read_bytes()[:4] == b"\x89PNG"
    # a second call keeps the finished runs instead of training them again
    ckpt = out / "CShape-rfmp-seed0" / "ckpt.pt"
    written = ckpt.stat().st_mtime_ns
    again = run("-m", "benchmarks.lasa_table", "--out", str(out), "--shapes", "CShape", "--methods", "rfmp", "rmfp-v",
                "--epochs", "1", "--", *LASA[4:], "--max-steps", "3")
    rows = [text.split("Table I")[1].splitlines()[1:] for text in (result.stdout, again.stdout)]
    assert rows[0] == rows[1] and ckpt.stat().st_mtime_ns == written


@pytest.mark.parametrize("method", ["rdp-eps", "rdp-x", "dp"])
def test_diffusion_methods_train_and_evaluate_by_name(tmp_path, method):
    import eval as evaluate  # the script, in process

    ckpt = train.main([*LASA, "--method", method, "--epochs", "1", "--max-steps", "3", "--out", str(tmp_path)])
    results = evaluate.main(["--ckpt", str(ckpt), "--nfe", "1", "2", "--threads", "1"])
    assert [r["nfe"] for r in results] == [1, 2] and all(r["dtw"] > 0 for r in results)
    state = policy.load_checkpoint(ckpt)
    chunk = policy.policy_from_checkpoint(state)(np.zeros((3, 2, 3)) + [0.0, 0.0, 1.0], nfe=2)
    assert np.abs(np.linalg.norm(chunk, axis=-1) - 1).max() < 1e-5  # on S^2 (DP's by projection)
