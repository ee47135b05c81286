"""One run of a table script: train.py, then eval.py, as subprocesses, resumable and kept once finished.

    train_and_eval(folder, train_options, eval_options, epochs) -> (eval JSON, wall times)

A run whose eval.json was written at `epochs` with the same evaluation options is kept as it is; a trained
one asked for other evaluation options (more episodes, other NFE) is evaluated again without retraining; an
unfinished one resumes from its checkpoint. The output of both scripts goes to folder/log.txt; their wall
times and the evaluation options go to folder/times.json.
"""
import json
import pathlib
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent


def train_and_eval(folder, train_options, eval_options, epochs):
    """`python train.py *train_options --epochs E --threads 1 --out folder`, then `python eval.py --ckpt
    folder *eval_options --threads 1`; returns the eval JSON and {"train_s", "eval_s", "eval_options"}
    (those of the earlier run for a kept one, or {} if it has none)."""
    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    scores, times_file = folder / "eval.json", folder / "times.json"
    eval_options = [str(o) for o in eval_options]
    record = json.loads(times_file.read_text()) if times_file.exists() else {}
    trained = scores.exists() and json.loads(scores.read_text())["config"]["epochs"] == epochs
    if trained and record.get("eval_options", eval_options) == eval_options:  # a record without options: kept
        return json.loads(scores.read_text()), record
    commands = []
    if not trained:
        train_cmd = [sys.executable, "train.py", *map(str, train_options), "--epochs", str(epochs), "--threads", "1",
                     "--out", str(folder)]
        begun = any((folder / name).exists() for name in ("ckpt", "ckpt.pt"))  # ckpt.pt: the former layout
        commands.append(("train_s", train_cmd + (["--resume"] if begun else [])))
    commands.append(("eval_s", [sys.executable, "eval.py", "--ckpt", str(folder), *eval_options,
                                "--threads", "1"]))
    times = {"train_s": record["train_s"]} if trained and "train_s" in record else {}
    with open(folder / "log.txt", "a") as log:
        for name, cmd in commands:
            start = time.time()
            subprocess.run(cmd, cwd=ROOT, stdout=log, stderr=log, check=True)
            times[name] = time.time() - start
    times["eval_options"] = eval_options
    times_file.write_text(json.dumps(times))
    return json.loads(scores.read_text()), times
