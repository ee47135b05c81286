"""train.py and eval.py as their users run them, on a tiny budget; checkpoints, resume and bad files."""
import json
import os
import re
import shlex
import signal
import subprocess
import sys

import numpy as np
import pytest
import torch

import checkpoint
import cli
import curves
import policy
import run_control
import train
from conftest import ROOT, TINY, run
from envs import lasa
from manifolds import Sphere, frechet_mean

LASA = ["--task", "lasa", "--data", "CShape", *TINY]




def test_train_then_eval_produce_checkpoint_json_and_png(tmp_path):
    run("train.py", *LASA, "--method", "rmfp-v", "--epochs", "1", "--max-steps", "6", "--out", str(tmp_path))
    ckpt = tmp_path / "ckpt"
    assert (ckpt / "model.safetensors").is_file() and not list(tmp_path.glob("*.tmp"))
    state = policy.load_checkpoint(ckpt)
    assert state["step"] == 6 and state["config"]["method"] == "rmfp-v" and state["manifold"] == "Sphere(2)"
    assert state["config"]["lambda_semi"] == 5.0  # the paper's weight of L_semi on spherical LASA
    # the prior's centre: the Frechet mean of the demonstrated actions, each once, not of the padded windows (4 deg
    # away on CShape); and the velocity head without the pole weight (Sec. III-B-2)
    demos = lasa.load_demos("CShape")
    actions = torch.as_tensor(np.concatenate([demos[:, 1:], demos[:, -1:]], 1).reshape(-1, 3), dtype=torch.float32)
    windows = torch.as_tensor(lasa.windows(demos)[1].reshape(-1, 3), dtype=torch.float32)
    centre, sphere = torch.as_tensor(state["prior"]["means"][0]), Sphere(2)
    assert sphere.dist(centre, frechet_mean(sphere, actions)) < 1e-3 < 0.05 < sphere.dist(centre, frechet_mean(sphere, windows))
    assert state["config"]["weight_velocity"] is False and not policy.Policy.from_pretrained(ckpt).method.weighted
    out = run("eval.py", "--ckpt", str(ckpt), "--nfe", "1", "2", "--json", str(tmp_path / "s.json"),
              "--figure", str(tmp_path / "f.png")).stdout
    assert "RMF-v" in out and "NFE 2" in out
    scores = json.loads((tmp_path / "s.json").read_text())
    assert [r["nfe"] for r in scores["results"]] == [1, 2]
    assert all(r["dtw"] > 0 and r["jerk"] > 0 and len(r["dtw_per_start"]) == 7 for r in scores["results"])
    assert (tmp_path / "f.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def final_weights(folder):
    return policy.load_checkpoint(folder / "ckpt", training=True)["model"]


def signalled_at(step, name, args):
    """train.py's main in a subprocess, with `args`, sent the signal `name` by itself after step `step` (through
    train.main's on_step hook): the signal arrives at a known step, however fast the machine runs."""
    code = ("import os, signal, sys, cli, train\n"
            f"hook = lambda step: step == {step} and os.kill(os.getpid(), signal.{name})\n"
            "cli.run(lambda: train.main(sys.argv[1:], on_step=hook))")
    return subprocess.run([sys.executable, "-c", code, *args], cwd=ROOT, capture_output=True, text=True, timeout=300)


def test_killed_and_resumed_run_equals_uninterrupted_run(tmp_path):
    args = [*LASA, "--method", "rmfp-x1", "--epochs", "3", "--checkpoint-every", "5"]
    whole, broken = tmp_path / "whole", tmp_path / "broken"
    run("train.py", *args, "--out", str(whole))
    # the same run killed hard at step 7, two steps after its checkpoint at step 5, then resumed
    result = signalled_at(7, "SIGKILL", [*args, "--out", str(broken)])
    assert result.returncode == -signal.SIGKILL, result.stderr
    killed_at = policy.load_checkpoint(broken / "ckpt")["step"]
    total = policy.load_checkpoint(whole / "ckpt")["step"]
    assert killed_at == 5 and total > 7
    run("train.py", *args, "--out", str(broken), "--resume")
    resumed, uninterrupted = final_weights(broken), final_weights(whole)
    assert all(torch.equal(resumed[k], uninterrupted[k]) for k in uninterrupted)
    # a resume with other options is refused by name
    result = run("train.py", *args, "--lr", "0.5", "--out", str(broken), "--resume", check=False)
    assert result.returncode and "lr" in result.stderr


def test_resume_accepts_a_checkpoint_older_than_an_option_only_at_its_default(tmp_path):
    args = [*LASA, "--method", "rfmp", "--epochs", "1", "--checkpoint-every", "2"]
    run("train.py", *args, "--max-steps", "2", "--out", str(tmp_path))
    state = policy.load_checkpoint(tmp_path / "ckpt", training=True)
    del state["config"]["prior_scale"]  # as written before that option existed
    policy.save_checkpoint(tmp_path / "ckpt", state)
    run("train.py", *args, "--max-steps", "4", "--out", str(tmp_path), "--resume")
    assert policy.load_checkpoint(tmp_path / "ckpt")["step"] == 4
    result = run("train.py", *args, "--prior-scale", "2", "--max-steps", "6", "--out", str(tmp_path), "--resume",
                 check=False)
    assert result.returncode and "prior_scale" in result.stderr


def test_a_config_older_than_an_option_gets_the_value_its_run_was_trained_with():
    today = {"task": "lasa", "data": "WShape", "obs": "state", "holdout": 0, "method": "rmfp-v"}
    assert checkpoint.upgrade_config(today) == {**today, "weight_velocity": True, "ddim_spacing": "trailing"}
    newer = {**today, "weight_velocity": False, "ddim_spacing": "leading"}
    assert checkpoint.upgrade_config(newer) == newer
    former = checkpoint.upgrade_config({"task": "lasa", "shape": "CShape", "method": "rmfp-v"})
    assert former["data"] == "CShape" and former["weight_velocity"] is True


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    train.main([*LASA, "--max-steps", "2", "--out", str(tmp_path)])
    state = policy.load_checkpoint(tmp_path / "ckpt", training=True)

    def crash(obj, f):
        f.write(b"partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", crash)
    with pytest.raises(KeyboardInterrupt):
        policy.save_checkpoint(tmp_path / "ckpt", {**state, "step": 3})
    left = sorted(p.name for p in tmp_path.iterdir() if p.name not in (curves.FILE, "tensorboard"))
    assert policy.load_checkpoint(tmp_path / "ckpt")["step"] == 2 and left == ["ckpt"]
    # a crash between the two renames leaves the previous checkpoint as ckpt.old, which is read
    (tmp_path / "ckpt").rename(tmp_path / "ckpt.old")
    assert policy.load_checkpoint(tmp_path)["step"] == 2


def test_truncated_and_foreign_checkpoints_get_clear_errors(tmp_path):
    train.main([*LASA, "--max-steps", "2", "--out", str(tmp_path / "run")])
    good = tmp_path / "run" / "ckpt"
    weights = (good / "model.safetensors").read_bytes()
    (good / "model.safetensors").write_bytes(weights[: len(weights) // 2])
    with pytest.raises(ValueError, match="model.safetensors is not readable"):
        policy.load_checkpoint(good)
    (good / "config.json").write_text('{"format": "rmfp-checkpoint-v2", "step"')
    with pytest.raises(ValueError, match="config.json is not a readable checkpoint config"):
        policy.load_checkpoint(good)
    (good / "config.json").write_text('{"model_type": "bert"}')
    with pytest.raises(ValueError, match="config.json is not an RMFP checkpoint"):
        policy.load_checkpoint(good)
    former = tmp_path / "former.pt"
    torch.save({"format": "rmfp-checkpoint-v1", "step": 3, "weights": torch.randn(1000)}, former)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(former.read_bytes()[: former.stat().st_size // 2])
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


def test_a_policy_loads_from_config_and_safetensors_alone_and_acts_as_the_former_file(tmp_path, monkeypatch):
    train.main([*LASA, "--method", "rmfp-v", "--max-steps", "3", "--out", str(tmp_path)])
    state = policy.load_checkpoint(tmp_path / "ckpt", training=True)
    former = {k: v for k, v in state.items() if k != "format"}
    torch.save({"format": "rmfp-checkpoint-v1", **former}, tmp_path / "ckpt.pt")  # the layout before safetensors
    obs = np.zeros((4, 2, 3)) + [0.1, 0.0, 0.99]
    before = policy.policy_from_checkpoint(policy.load_checkpoint(tmp_path / "ckpt.pt"))(
        obs, 2, torch.Generator().manual_seed(0))
    (tmp_path / "ckpt" / "optimizer.pt").unlink()  # a policy needs config.json and model.safetensors only
    import pickle

    def no_pickle(*args, **kwargs):
        raise AssertionError("unpickling while loading a policy")
    monkeypatch.setattr(pickle, "Unpickler", no_pickle)
    monkeypatch.setattr(torch, "load", no_pickle)
    after = policy.Policy.from_pretrained(tmp_path)(obs, 2, torch.Generator().manual_seed(0))
    np.testing.assert_array_equal(after, before)
    config = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert config["manifold"] == "Sphere(2)" and config["net"]["obs_dim"] == 3 and config["horizons"]["prediction"] == 16
    with pytest.raises(FileNotFoundError, match="has no optimizer.pt: it can be evaluated but not resumed"):
        policy.load_checkpoint(tmp_path / "ckpt", training=True)


def test_command_line_comes_from_the_dataclasses():
    docs = cli.field_docs(train.Args)
    assert docs["lambda_semi"].startswith("weight of L_semi") and set(docs) >= {"epochs", "seed", "resume", "method"}
    args = cli.parse(train.Args, ["--epochs", "7", "--down-dims", "8", "16", "--resume", "--lambda-semi", "2"])
    assert args.epochs == 7 and args.net.down_dims == (8, 16) and args.resume and args.lambda_semi == 2.0
    assert cli.from_dict(train.Args, __import__("dataclasses").asdict(args)) == args
    help_text = run("train.py", "--help").stdout
    assert "weight of L_semi" in help_text and "--no-resume" in help_text


def test_lasa_table_benchmark_runs_end_to_end(tmp_path):
    out, results = tmp_path / "table", tmp_path / "results"
    options = ["--out", str(out), "--results", str(results), "--shapes", "CShape", "--methods", "rfmp", "rmfp-v",
               "--epochs", "1"]
    result = run("-m", "benchmarks.lasa_table", *options, "--jobs", "2", "--", *LASA[4:], "--max-steps", "3")
    assert "Table I" in result.stdout and "RMF-v" in result.stdout and "(0.033)" in result.stdout
    table = json.loads((out / "table.json").read_text())
    assert set(table["table"]) == {"rfmp", "rmfp-v"} and len(table["table"]["rfmp"]) == 4
    assert (out / "nfe_sweep.png").read_bytes()[:4] == b"\x89PNG"
    # the result file: a row per method and NFE beside the paper's, the command, and the figure beside it
    record = json.loads((results / "table1_lasa.json").read_text())
    rows = [(r["method"], r["nfe"]) for r in record["rows"]]
    assert rows == [(m, n) for m in ("RFM", "RMF-v") for n in (1, 2, 5, 10)]
    first = record["rows"][0]
    assert first["dtw"] == table["table"]["rfmp"][0][0] and first["dtw_seeds"] == [first["dtw"]]
    assert {"method": "RMF-v", "nfe": 1, "dtw": 0.033, "jerk": 317} in record["paper"] and record["seeds"] == [0]
    assert record["commands"][0].startswith("python -m benchmarks.lasa_table --out ")
    assert "envs/lasa.py" in record["code"]
    assert (results / "table1_lasa.png").read_bytes()[:4] == b"\x89PNG" and record["figure"].endswith("table1_lasa.png")
    # a second call keeps the finished runs instead of training them again
    ckpt = out / "CShape-rfmp-seed0" / "ckpt"
    written = ckpt.stat().st_mtime_ns
    again = run("-m", "benchmarks.lasa_table", *options, "--", *LASA[4:], "--max-steps", "3")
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
    # the other DDIM grid, chosen at evaluation: other levels, other scores, kept apart
    trailing = evaluate.main(["--ckpt", str(ckpt), "--nfe", "1", "--threads", "1", "--ddim-spacing", "trailing"])
    assert trailing[0]["dtw"] != results[0]["dtw"] and state["config"]["ddim_spacing"] == "leading"
    record = json.loads(ckpt.with_name("eval.json").read_text())
    assert record["ddim_spacing"] == "trailing" and [r["nfe"] for r in record["results"]] == [1]


@pytest.mark.parametrize("name", ["SIGINT", "SIGTERM"])
def test_a_signal_checkpoints_the_current_step_and_the_printed_resume_equals_the_uninterrupted_run(tmp_path, name):
    args = [*LASA, "--method", "rmfp-v", "--epochs", "3", "--checkpoint-every", "5"]
    whole, stopped = tmp_path / "whole", tmp_path / "stopped"
    run("train.py", *args, "--out", str(whole))
    result = signalled_at(7, name, [*args, "--out", str(stopped)])  # between two checkpoints
    assert result.returncode == 130 and "Traceback" not in result.stderr, result.stderr
    step = policy.load_checkpoint(stopped / "ckpt")["step"]
    total = policy.load_checkpoint(whole / "ckpt")["step"]
    assert step == 7 and f"stopped by {name} at step 7 of {total}; checkpoint" in result.stderr
    resume = shlex.split(result.stderr.split("resume with: ")[1].splitlines()[0])
    assert resume[:2] == ["python", "train.py"] and resume[-1] == "--resume"
    run(*resume[1:])
    resumed, uninterrupted = final_weights(stopped), final_weights(whole)
    assert all(torch.equal(resumed[k], uninterrupted[k]) for k in uninterrupted)


def test_resume_keeps_the_options_the_run_started_with_and_needs_a_checkpoint(tmp_path):
    train.main([*LASA, "--method", "rfmp", "--epochs", "2", "--lr", "0.01", "--checkpoint-every", "3",
                "--max-steps", "4", "--out", str(tmp_path)])
    train.main(["--task", "lasa", "--data", "CShape", "--method", "rfmp", "--max-steps", "6", "--out", str(tmp_path),
                "--resume", "--threads", "1"])
    config = policy.load_checkpoint(tmp_path / "ckpt")["config"]
    assert config["lr"] == 0.01 and config["epochs"] == 2 and config["checkpoint_every"] == 3
    assert config["net"]["down_dims"] == (8, 16) and config["max_steps"] == 6
    with pytest.raises(FileNotFoundError, match=f"--resume: no checkpoint in {tmp_path / 'none'}"):
        train.main([*LASA, "--out", str(tmp_path / "none"), "--resume"])


@pytest.mark.parametrize("options, message", [
    (["--epochs", "0"], "--epochs must be at least 1, got 0"),
    (["--epochs", "-1"], "--epochs must be at least 1, got -1"),
    (["--method", "rmfp"], "unknown --method 'rmfp'"),
    (["--data", "Wshape"], "--data must be one of Angle"),
    (["--prior", "gauss"], "--prior must be one of wrapped, uni, hemi"),
    (["--task", "pusht", "--data", "missing.zarr"], "--data missing.zarr: no such file or folder"),
    (["--batch-size", "0"], "--batch-size must be at least 1"),
    (["--log-every", "0"], "--log-every must be at least 1, got 0"),
])
def test_a_bad_option_fails_before_any_file_is_written(tmp_path, options, message):
    with pytest.raises((ValueError, FileNotFoundError), match=message):
        train.main([*LASA, *options, "--out", str(tmp_path / "run")])
    assert not (tmp_path / "run").exists()


def test_eval_keeps_the_scores_of_other_nfes_and_names_bad_input(tmp_path):
    import eval as evaluate

    train.main([*LASA, "--method", "rmfp-x1", "--max-steps", "2", "--out", str(tmp_path)])
    evaluate.main(["--ckpt", str(tmp_path), "--nfe", "1", "--threads", "1"])  # a run folder: its ckpt/.pt
    evaluate.main(["--ckpt", str(tmp_path / "ckpt"), "--nfe", "2", "1", "--threads", "1"])
    first = json.loads((tmp_path / "eval.json").read_text())["results"]
    evaluate.main(["--ckpt", str(tmp_path / "ckpt"), "--nfe", "5", "--threads", "1"])
    results = json.loads((tmp_path / "eval.json").read_text())["results"]
    assert [r["nfe"] for r in results] == [1, 2, 5] and results[:2] == first
    evaluate.main(["--ckpt", str(tmp_path / "ckpt"), "--nfe", "5", "--seed", "3", "--threads", "1"])
    assert [r["nfe"] for r in json.loads((tmp_path / "eval.json").read_text())["results"]] == [5]  # other draws
    for nfe in ("0", "-1"):
        with pytest.raises(ValueError, match=f"--nfe must be at least 1 .*got {nfe}"):
            evaluate.main(["--ckpt", str(tmp_path), "--nfe", nfe])
    (tmp_path / "empty.pt").write_bytes(b"")
    (tmp_path / "text.pt").write_text("step: 3\n")
    with pytest.raises(ValueError, match="empty.pt is not a readable checkpoint: the file is empty"):
        policy.load_checkpoint(tmp_path / "empty.pt")
    with pytest.raises(ValueError, match=r"text.pt is not a readable checkpoint: not a torch file \(it starts with"):
        policy.load_checkpoint(tmp_path / "text.pt")
    (tmp_path / "folder").mkdir()
    with pytest.raises(FileNotFoundError, match="is a folder without a checkpoint"):
        evaluate.main(["--ckpt", str(tmp_path / "folder")])
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="--device cuda: torch sees no CUDA device"):
            evaluate.main(["--ckpt", str(tmp_path), "--device", "cuda"])


def test_flags_given_on_the_command_line_and_help_without_empty_defaults():
    assert cli.given(train.Args, ["--task", "pusht", "--lr", "0.1", "--down-dims", "8", "--no-resume"]) == \
        {"task", "lr", "down_dims", "resume"}
    assert cli.given(train.Args, []) == set()
    for script in ("train.py", "eval.py"):
        assert "(default: )" not in run(script, "--help").stdout


def test_the_last_progress_line_is_printed_once(tmp_path):
    err = run("train.py", *LASA, "--max-steps", "3", "--out", str(tmp_path)).stderr
    final = {segment.strip() for segment in re.split(r"[\r\n]", err) if "3/3 [" in segment}
    assert len(final) == 1, final


def test_threads_default_to_one_on_a_busy_machine_and_to_torchs_on_an_idle_one(monkeypatch):
    default = run_control.TORCH_THREADS
    try:
        monkeypatch.setattr(os, "getloadavg", lambda: (1.7, 1.0, 1.0))
        assert run_control.set_threads(None) == 1
        monkeypatch.setattr(os, "getloadavg", lambda: (0.1, 0.1, 0.1))
        assert run_control.set_threads(None) == default and run_control.set_threads(None, processes=2) == 1
        assert run_control.set_threads(3) == 3
    finally:
        torch.set_num_threads(default)


def test_lasa_trains_and_evaluates_without_any_other_tasks_simulator(tmp_path):
    blocked = ["pymunk", "shapely", "gymnasium", "zarr", "mujoco", "robosuite", "h5py", "can", "PIL.ImageDraw"]
    code = (f"import sys\nfor name in {blocked!r}:\n    sys.modules[name] = None\n"
            "import train, eval\n"
            f"train.main({[*LASA, '--max-steps', '2', '--out', str(tmp_path)]!r})\n"
            f"eval.main(['--ckpt', {str(tmp_path)!r}, '--nfe', '1', '--threads', '1'])\n")
    result = run("-c", code)
    assert "RMF-x1" in result.stdout and (tmp_path / "eval.png").exists()


def test_the_help_lists_the_tasks_and_a_tasks_defaults_from_envs():
    import envs
    assert ", ".join(envs.TASK_NAMES) in train.describe([])
    text, task = train.describe(["--task", "lasa", "--help"]), envs.load("lasa")
    assert f"--epochs {task.epochs}," in text and f"--prior {task.prior}," in text
    assert f"--lambda-semi {task.lambda_semi:g}," in text and f"To/Tp/Ta {task.To}/{task.Tp}/{task.Ta}" in text


def test_a_short_run_warms_up_over_a_quarter_of_its_steps_and_a_long_one_over_the_warmup():
    short, long = train.warmup_cosine(500, 240), train.warmup_cosine(500, 2100)
    assert short(59) == 1.0 and short(58) < 1.0 and short(239) < 0.01  # peak at step 60 of 240, then the decay
    assert long(499) == 1.0 and long(498) < 1.0 and long(2099) < 1e-4


def curves_of(folder):
    """The rows of a run's curves.csv without their seconds (the machine's)."""
    return [{k: v for k, v in row.items() if k != "seconds"} for row in curves.read(folder / curves.FILE)]


def test_the_curves_have_a_row_every_log_every_steps_with_the_loss_terms_the_bar_shows(tmp_path):
    err = run("train.py", *LASA, "--method", "rmfp-x1", "--epochs", "1", "--max-steps", "7", "--log-every", "3",
              "--out", str(tmp_path)).stderr
    rows = curves.read(tmp_path / curves.FILE)
    assert [r["step"] for r in rows] == [3, 6, 7]  # and the last step's
    # jump_gap16 (recipes.jump_gap, the flow map's one jump against 16 on a fixed batch): every 10 rows and the last
    assert curves.columns_of(tmp_path / curves.FILE) == ["step", "seconds", "lr", "anchor", "semi", "jump_gap16"]
    assert 0 < rows[-1]["jump_gap16"] < 10
    final = [segment for segment in re.split(r"[\r\n]", err) if "7/7 [" in segment][-1]  # the bar's last line
    assert dict(re.findall(r"(\w+)=([-\d.]+)", final)) == {k: f"{rows[-1][k]:.4f}" for k in ("anchor", "semi")}
    # the rate each step used: 3e-3 times the schedule's factor at the step before (LambdaLR counts from 0);
    # an epoch of CShape is 1400 // 64 = 21 steps
    factor = train.warmup_cosine(2, 21)
    assert [r["lr"] for r in rows] == [3e-3 * factor(step - 1) for step in (3, 6, 7)]


def test_a_killed_and_resumed_run_continues_its_curves_without_repeating_a_step(tmp_path):
    args = [*LASA, "--method", "rmfp-x1", "--epochs", "1", "--max-steps", "10", "--checkpoint-every", "5",
            "--log-every", "2"]
    whole, broken = tmp_path / "whole", tmp_path / "broken"
    run("train.py", *args, "--out", str(whole))
    result = signalled_at(7, "SIGKILL", [*args, "--out", str(broken)])
    assert result.returncode == -signal.SIGKILL, result.stderr
    assert [r["step"] for r in curves_of(broken)] == [2, 4, 6]  # step 6's row is beyond the checkpoint of step 5
    run("train.py", *args, "--out", str(broken), "--resume")
    assert [r["step"] for r in curves_of(broken)] == [2, 4, 6, 8, 10]
    assert curves_of(broken) == curves_of(whole)


def test_the_curves_change_nothing_the_training_computes_and_need_no_tensorboard(tmp_path):
    args = [*LASA, "--method", "rmfp-v", "--epochs", "1", "--max-steps", "6"]
    every, fourth = tmp_path / "every", tmp_path / "fourth"
    train.main([*args, "--log-every", "1", "--out", str(every)])  # with TensorBoard's events where it is installed
    without = "import sys\nsys.modules['tensorboard'] = None\nimport cli, train\ncli.run(lambda: train.main(sys.argv[1:]))"
    run("-c", without, *args, "--log-every", "4", "--out", str(fourth))
    a, b = (policy.load_checkpoint(folder / "ckpt", training=True) for folder in (every, fourth))
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    assert all(torch.equal(a["ema"][k], b["ema"][k]) for k in a["ema"]) and torch.equal(a["rng"], b["rng"])
    assert [r["step"] for r in curves_of(every)] == [1, 2, 3, 4, 5, 6]
    assert curves_of(fourth) == [r for r in curves_of(every) if r["step"] in (4, 6)]
    assert not (fourth / "tensorboard").exists()


def test_tensorboard_gets_the_curves_and_a_resumed_run_hides_the_steps_it_trains_again(tmp_path):
    pytest.importorskip("tensorboard", reason="tensorboard is not installed (pip install -e '.[tensorboard]'); "
                        "the CSV without it: test_the_curves_change_nothing_the_training_computes_and_need_no_tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    args = [*LASA, "--method", "rmfp-x1", "--epochs", "1", "--max-steps", "8", "--checkpoint-every", "5",
            "--log-every", "2"]
    result = signalled_at(7, "SIGKILL", [*args, "--out", str(tmp_path)])  # its events of step 6 on disk
    assert result.returncode == -signal.SIGKILL, result.stderr
    run("train.py", *args, "--out", str(tmp_path), "--resume")
    events = EventAccumulator(str(tmp_path / "tensorboard"))
    events.Reload()
    assert sorted(events.Tags()["scalars"]) == ["anchor", "jump_gap16", "lr", "semi"]
    rows = curves.read(tmp_path / curves.FILE)
    for tag in ("anchor", "lr", "semi"):
        logged = [(e.step, e.value) for e in events.Scalars(tag)]
        assert [step for step, _ in logged] == [2, 4, 6, 8]  # step 6 once: the killed run's is hidden
        assert [value for _, value in logged] == pytest.approx([r[tag] for r in rows], rel=1e-6)  # float32
