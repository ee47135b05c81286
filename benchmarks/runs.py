"""One run of a table script: train.py, then eval.py, as subprocesses, resumable and kept once finished; and what
the table scripts share to write their result files (benchmarks/results.py).

    train_and_eval(folder, train_options, eval_options, epochs) -> (eval JSON, wall times)
    evaluate_again(folder, name, nfe, episodes) -> (its eval JSON, wall time or None)

A run whose eval.json was written at `epochs` with the same evaluation options is kept as it is; a trained
one asked for other evaluation options (more episodes, other NFE) is evaluated again without retraining; an
unfinished one resumes from its checkpoint. The output of both scripts goes to folder/log.txt; the commit the run
was trained at, the load average during its training, the wall times and the evaluation options go to
folder/times.json, from which record() takes them (a table re-recorded from kept runs names the runs' commits and
time, not its own). evaluate_again scores a trained run once more, into its own file beside eval.json (a second,
larger evaluation that leaves the table's own untouched), and adds its wall time to times.json.

For the result files: command_line (the exact command that ran), example_commands (a run's train.py and eval.py
as a user types them), seeded_row (a row's mean over seeds beside the per-seed values), budget_of (the training
budget in a sentence, from the runs' eval JSON), publish_figure (the figure where the result file names it),
key_of (a metric key from a name such as a task stage's).
"""
import json
import pathlib
import re
import shlex
import shutil
import statistics
import subprocess
import sys
import time

from benchmarks import results as result_files

ROOT = pathlib.Path(__file__).resolve().parent.parent
DEFAULT_RESULTS = "results"
"""the folder of the result files that RESULTS.md is rendered from (benchmarks/results.py), relative to ROOT"""


def run_commands(folder, train_options, eval_options, epochs, python=sys.executable, resume=False):
    """The train.py and eval.py command lines (lists) of one run."""
    train = [python, "train.py", *map(str, train_options), "--epochs", str(epochs), "--threads", "1",
             "--out", str(folder), *(["--resume"] if resume else [])]
    evaluate = [python, "eval.py", "--ckpt", str(folder), *map(str, eval_options), "--threads", "1"]
    return train, evaluate


FOLDERS = []
"""the run folders that train_and_eval trained or kept in this process, in order: whose times.json record() reads by
default (benchmarks/results.py)"""


def train_and_eval(folder, train_options, eval_options, epochs):
    """`python train.py *train_options --epochs E --threads 1 --out folder`, then `python eval.py --ckpt
    folder *eval_options --threads 1`; returns the eval JSON and folder/times.json's record of the run:
    {"commit" (HEAD when its training started), "dirty" (the tracked files that differed from it), "resumed",
    "train_s", "load_average" (during the training), "eval_s", "eval_options"}, those of the earlier run for a kept
    one ({} if it has none; a run trained before times.json kept the commit has only the times)."""
    from benchmarks import probe

    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    FOLDERS.append(folder)
    nfe = _nfe_of(eval_options)
    probe.TRAINED.append(probe.configuration_of([*train_options, "--epochs", epochs], nfe))
    scores, times_file = folder / "eval.json", folder / "times.json"
    eval_options = [str(o) for o in eval_options]
    record = json.loads(times_file.read_text()) if times_file.exists() else {}
    trained = scores.exists() and json.loads(scores.read_text())["config"]["epochs"] == epochs
    if trained and record.get("eval_options", eval_options) == eval_options:  # a record without options: kept
        return json.loads(scores.read_text()), record
    begun = any((folder / name).exists() for name in ("ckpt", "ckpt.pt"))  # ckpt.pt: the former layout
    train_cmd, eval_cmd = run_commands(folder, train_options, eval_options, epochs, resume=begun)
    # a trained run evaluated again keeps what its training was
    times = {k: v for k, v in record.items() if k not in ("eval_s", "eval_options")} if trained else {}
    with open(folder / "log.txt", "a") as log:
        if not trained:
            commit, dirty = result_files.git_state()
            with result_files.LoadSampler() as load:
                subprocess.run(train_cmd, cwd=ROOT, stdout=log, stderr=log, check=True)
            times = {"commit": commit, "dirty": dirty, "resumed": begun, "train_s": load.wall_s,
                     "load_average": load.summary()["load_average"]}
        start = time.time()
        subprocess.run(eval_cmd, cwd=ROOT, stdout=log, stderr=log, check=True)
        times["eval_s"] = time.time() - start
    times["eval_options"] = eval_options
    times_file.write_text(json.dumps(times))
    return json.loads(scores.read_text()), times


def _nfe_of(eval_options):
    """The NFEs of eval.py's options (its default, 1, where --nfe is not given)."""
    words, nfe = [str(o) for o in eval_options], []
    if "--nfe" in words:
        for word in words[words.index("--nfe") + 1:]:
            if word.startswith("--"):
                break
            nfe.append(int(word))
    return nfe or [1]


def evaluate_again(folder, name, nfe, episodes):
    """A trained run (train_and_eval's folder) scored once more, on `episodes` episodes at each of `nfe`, by
    eval.py into folder/<name>.json and folder/<name>.png; kept when that file already scored the run's
    checkpoint step on as many episodes at every one of those NFEs. Returns (its eval JSON, eval.py's wall time,
    None for a kept one)."""
    folder = pathlib.Path(folder)
    scores = folder / f"{name}.json"
    step = json.loads((folder / "eval.json").read_text())["step"]
    if scores.exists():
        earlier = json.loads(scores.read_text())
        if (earlier["step"] == step and earlier["episodes"] == episodes
                and set(nfe) <= {r["nfe"] for r in earlier["results"]}):
            return earlier, None
    cmd = [sys.executable, "eval.py", "--ckpt", str(folder), "--nfe", *map(str, nfe), "--episodes", str(episodes),
           "--json", str(scores), "--figure", str(folder / f"{name}.png"), "--threads", "1"]
    start = time.time()
    with open(folder / "log.txt", "a") as log:
        subprocess.run(cmd, cwd=ROOT, stdout=log, stderr=log, check=True)
    seconds, times_file = time.time() - start, folder / "times.json"
    if times_file.exists():  # the run's wall time counts this evaluation too
        times_file.write_text(json.dumps({**json.loads(times_file.read_text()), f"{name}_s": seconds}))
    return json.loads(scores.read_text()), seconds


def _shown(arg):
    """A command-line argument as a user in the repository root types it: a path inside the repository relative."""
    text = str(arg)
    path = pathlib.Path(text)
    if path.is_absolute() and path.is_relative_to(ROOT):
        return str(path.relative_to(ROOT))
    return text


def command_line(module, argv):
    """The command that ran a benchmark script: `python -m benchmarks.<module> <argv>`."""
    return " ".join(["python -m benchmarks." + module, *([shlex.join(map(str, argv))] if argv else [])])


def example_commands(folder, train_options, eval_options, epochs):
    """The train.py and eval.py command lines of one run as train_and_eval runs them, as a user in the repository
    root types them."""
    train, evaluate = run_commands(folder, train_options, eval_options, epochs, python="python")
    return [shlex.join(map(_shown, cmd)) for cmd in (train, evaluate)]


def seeded_row(method, nfe, **per_seed):
    """A result row: for each metric key, the mean over seeds under the key and the seeds' values under
    <key>_seeds (a single value counts as one seed; None values, a metric a run does not have, give None)."""
    row = {"method": method, "nfe": nfe}
    for key, values in per_seed.items():
        values = list(values) if isinstance(values, (list, tuple)) else [values]
        known = [float(v) for v in values if v is not None]
        row[key] = statistics.fmean(known) if known and len(known) == len(values) else None
        row[f"{key}_seeds"] = values
    return row


def _listed(values, unit=""):
    values = sorted(set(values))
    text = ", ".join(map(str, values[:-1])) + (" and " if len(values) > 1 else "") + str(values[-1])
    return text + unit


def budget_of(scores, data=None, per="per run"):
    """The training budget of runs in a sentence, from their eval JSON (each with the train config and its step):
    epochs (`per` after them), steps, batch, the UNet's widths, the peak learning rate, and the demonstrations."""
    configs = [s["config"] for s in scores]
    epochs = _listed([c["epochs"] for c in configs], " epoch" + ("s" if any(c["epochs"] != 1 for c in configs) else ""))
    steps = _listed([s["step"] for s in scores])
    batch = _listed([c["batch_size"] for c in configs])
    widths = _listed([tuple(c["net"]["down_dims"]) for c in configs])
    rate = _listed([c["lr"] for c in configs])
    text = (f"{epochs}{' ' * bool(per)}{per} ({steps} steps of batch {batch}), UNet widths {widths}, peak learning "
            f"rate {rate} with a linear warm-up and a cosine decay")
    return text + (f"; demonstrations {_shown(data)}" if data is not None else "")


def results_folder(option):
    """The --results option's folder (relative to the repository root unless absolute)."""
    return ROOT / option


def publish_figure(png, name, results):
    """Copy a script's figure to where its result file names it: docs/figures/<name>.png when the result file goes
    to the default folder, beside the result file otherwise (so that a trial or a test leaves docs/ alone).
    Returns the path to record: relative to the repository root where it lies inside it."""
    results = results_folder(results)
    folder = ROOT / "docs" / "figures" if results == ROOT / DEFAULT_RESULTS else results
    target = folder / f"{name}.png"
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(png, target)
    return _shown(target)


def key_of(name):
    """A metric key from a name: 'trash in trash bin' -> 'trash_in_trash_bin'."""
    return re.sub(r"\W+", "_", name.lower()).strip("_")
