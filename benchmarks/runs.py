"""One run of a table script: train.py, then eval.py, as subprocesses, resumable and kept once finished; the harness
that the table scripts share around their runs; and what they share to write their result files
(benchmarks/results.py).

    train_and_eval(folder, train_options, eval_options, epochs) -> (eval JSON, wall times)
    evaluate_again(folder, name, nfe, episodes, options) -> (its eval JSON, wall time or None)

A run whose eval.json was written at `epochs` with the same evaluation options is kept as it is; a trained
one asked for other evaluation options (more episodes, other NFE) is evaluated again without retraining; an
unfinished one resumes from its checkpoint. The output of both scripts goes to folder/log.txt; the commit the run
was trained at, the load average during its training, the wall times and the evaluation options go to
folder/times.json, from which record() takes them (a table re-recorded from kept runs names the runs' commits and
time, not its own). evaluate_again scores a trained run once more, into its own file beside eval.json (a second,
larger evaluation that leaves the table's own untouched), and adds its wall time to times.json.

The table scripts' harness: parse (their options, those after `--` for train.py), run_jobs (the runs in parallel
threads, each announced as it finishes), eval_options (eval.py's options of a table's runs), shared_folder (where
a run that a table and its budget curve share lives), seeds_text and seed_keys (the seeds in a sentence and in a
summary file), print_times (the runs' wall times), draw_budget (a budget curve's figure), write_summary (the
script's summary file and figure), record (its result file, through benchmarks.results.record). For the result
files: command_line (the exact command that ran), example_commands (a run's train.py and eval.py as a user types
them), seeded_row (a row's mean over seeds beside the per-seed values), budget_of (the training budget in a
sentence, from the runs' eval JSON), publish_figure (the figure where the result file names it), key_of (a metric
key from a name such as a task stage's), OWN_SCHEDULE and full_budget_note (what a budget curve's budget and notes
add). A table's --recipe (recipes.py): Recipe (the check, a method's run under it, the result file's name and note).
"""
import concurrent.futures
import json
import os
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


def parse(Args, argv, doc):
    """A table script's command line: (argv, its Args from the options before `--`, the train.py options after it)."""
    import cli

    argv = sys.argv[1:] if argv is None else list(argv)
    split = argv.index("--") if "--" in argv else len(argv)
    return argv, cli.parse(Args, argv[:split], description=doc), argv[split + 1:]


def run_jobs(work, jobs, parallel, name=str, verb="done", start=None):
    """{job: work(*arguments)} for each job -> arguments of `jobs`, started in that order `parallel` at a time (0: one
    per CPU core) in threads that wait on their subprocesses, in the order they finish, each announced as
    "[i/n] <name(job)> <verb> (<seconds since start> s)"."""
    start = time.time() if start is None else start
    done = {}
    with concurrent.futures.ThreadPoolExecutor(parallel or os.cpu_count()) as pool:
        futures = {pool.submit(work, *arguments): job for job, arguments in jobs.items()}
        for i, future in enumerate(concurrent.futures.as_completed(futures), 1):
            done[futures[future]] = future.result()
            print(f"[{i}/{len(futures)}] {name(futures[future])} {verb} ({time.time() - start:.0f} s)", flush=True)
    return done


class Recipe:
    """A table script's --recipe NAME: its RMF methods trained under a recipe beyond the paper (recipes.RECIPES) at
    the paper's compute (the epochs divided by the recipe's step cost), into <table>_<NAME>.json; a method that the
    recipe leaves at the paper's recipe (the baselines, a head it does not change) is the paper table's run itself,
    in the same folder."""

    def __init__(self, name):
        import recipes

        if name not in recipes.RECIPES:
            raise ValueError(f"--recipe must be one of {', '.join(recipes.RECIPES)}, got {name!r}")
        self.name, self.recipe, self.step_cost = name, recipes.RECIPES[name], recipes.step_cost

    def of(self, method):
        """The recipe that trains `method`: None where it is the paper's."""
        import recipes

        head = method.removeprefix("rmfp-") if method.startswith("rmfp-") else None
        return None if head is None or recipes.is_paper(self.recipe, head) else self.recipe

    def run(self, name, method, train_options, epochs):
        """(run name, train.py options, epochs) of `method`'s run `name`: as given where the recipe is the paper's;
        else name-<recipe>, --recipe added, the epochs divided by its step cost."""
        recipe = self.of(method)
        if recipe is None:
            return name, list(train_options), epochs
        return (f"{name}-{recipe.name}", [*train_options, "--recipe", recipe.name],
                max(1, round(epochs / self.step_cost(recipe))))

    def result(self, name):
        """The result file's name: the table's own under the paper's recipe, <name>_<recipe> otherwise."""
        return name if self.name == "paper" else f"{name}_{self.name.replace('-', '_')}"

    def suffix(self):
        """What the table's summary files add to their names: nothing under the paper's recipe."""
        return "" if self.name == "paper" else f"_{self.name}"

    def notes(self, methods, epochs, names, table=None, results=DEFAULT_RESULTS, keys=None):
        """The result file's sentences on the recipe of each method ([] under the paper's; `epochs` a number, or a
        budget curve's list) and, where the paper table's result file `table` is in the folder `results`, its rows
        of the same methods under the paper's recipe (its metrics of `keys`, default its first), to read beside."""
        if self.name == "paper":
            return []
        notes = [f"--recipe {self.name}: " + ", ".join(
            f"{names.get(m, m)} " + ("the paper's recipe (the paper table's runs)" if self.of(m) is None else
                                     f"{self.name} at " + ", ".join(f"{e / self.step_cost(self.of(m)):.0f}" for e in (
                                         epochs if isinstance(epochs, (list, tuple)) else [epochs])) + " epochs")
            for m in methods)]
        path = results_folder(results) / f"{table}.json"
        if table is not None and path.exists():
            paper = json.loads(path.read_text())
            metrics = [m for m in paper["metrics"] if m["key"] in keys] if keys else paper["metrics"][:1]
            rows = {names.get(m, m): [r for r in paper["rows"] if r["method"] == names.get(m, m)] for m in methods
                    if self.of(m) is not None}
            notes.append(f"The same methods under the paper's recipe ({table}.json, trained at "
                         f"{_commits(paper)}, seeds {', '.join(map(str, paper['seeds']))}): " + "; ".join(
                             f"{name} {metric['label']} " + ", ".join(format(r[metric['key']], metric['format'])
                                                                     for r in found)
                             + " at NFE " + ", ".join(str(r["nfe"]) for r in found)
                             for name, found in rows.items() if found for metric in metrics) + ".")
        return notes

    def code(self):
        return [] if self.name == "paper" else ["recipes.py"]


def _commits(data):
    """The short commits a result file's runs were trained at (its own commit where it does not say)."""
    commits = [t["commit"] for t in data.get("trained_at") or [] if t.get("commit")] or [data["commit"]]
    return ", ".join(c[:7] for c in commits)


def eval_options(nfe, episodes=None, horizon=0):
    """eval.py's options of a table's runs: the NFEs, the episodes where given, the horizon where not the task's (0)."""
    return ["--nfe", *nfe, *(["--episodes", episodes] if episodes is not None else []),
            *(["--horizon", horizon] if horizon else [])]


def shared_folder(budget, name, epochs, seed, table=None, without_table=False):
    """The folder of the run `name` (a method, a table's row) at `epochs` and `seed`: the table's,
    table/<name>-seed<seed>, when table/table.json is at that budget (without_table: also while it has none), else
    the budget curve's, budget/<name>-e<epochs>-seed<seed>; so that a table's run is its budget curve's point."""
    if table is not None:
        table_file = pathlib.Path(table) / "table.json"
        if json.loads(table_file.read_text())["epochs"] == epochs if table_file.exists() else without_table:
            return pathlib.Path(table) / f"{name}-seed{seed}"
    return pathlib.Path(budget) / f"{name}-e{epochs}-seed{seed}"


def seeds_text(seeds):
    """The training seeds of a table in words: its seed, or the mean over its seeds."""
    return f"seed {seeds[0]}" if len(seeds) == 1 else f"the mean over seeds {', '.join(map(str, seeds))}"


def seed_keys(seeds, **several):
    """A summary file's seeds: "seed" for one; "seeds" and `several` (such as each seed's table) for more."""
    return {"seed": seeds[0]} if len(seeds) == 1 else {"seeds": list(seeds), **several}


def _nfe_of(eval_options):
    """The NFEs of eval.py's options (its default, 1, where --nfe is not given)."""
    words, nfe = [str(o) for o in eval_options], []
    if "--nfe" in words:
        for word in words[words.index("--nfe") + 1:]:
            if word.startswith("--"):
                break
            nfe.append(int(word))
    return nfe or [1]


def evaluate_again(folder, name, nfe, episodes=None, options=()):
    """A trained run (train_and_eval's folder) scored once more, on `episodes` episodes (None: the task's) at each
    of `nfe` with eval.py's other `options`, by eval.py into folder/<name>.json and folder/<name>.png; kept when that
    file already scored the run's checkpoint step on as many episodes at every one of those NFEs. Returns (its eval
    JSON, eval.py's wall time, None for a kept one)."""
    folder = pathlib.Path(folder)
    scores = folder / f"{name}.json"
    step = json.loads((folder / "eval.json").read_text())["step"]
    if scores.exists():
        earlier = json.loads(scores.read_text())
        if (earlier["step"] == step and earlier["episodes"] == episodes
                and set(nfe) <= {r["nfe"] for r in earlier["results"]}):
            return earlier, None
    cmd = [sys.executable, "eval.py", "--ckpt", str(folder), "--nfe", *map(str, nfe),
           *(["--episodes", str(episodes)] if episodes is not None else []), *map(str, options),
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


def print_times(runs):
    """Each run's train and eval wall times, runs: [(its name, train_and_eval's record)]; a run whose record has no
    training time is left out."""
    for name, times in runs:
        if times.get("train_s") is not None:
            print(f"  {name}: train {times['train_s']:.0f} s, eval {times['eval_s']:.0f} s")


OWN_SCHEDULE = ("; one run per budget with its own warm-up and cosine decay (a run shorter than four warm-ups warms up "
                "over a quarter of its steps)")
"""what a budget curve's budget sentence adds to budget_of's"""


def full_budget_note(what, nfes, full, unit=""):
    """A budget curve's note of the paper's values at its full budget (full: {name: a value per NFE}, which the
    result file keeps as paper_full_budget), or none without values."""
    return [f"The paper's {what} at its full budget, NFE {', '.join(map(str, nfes))}: "
            + "; ".join(f"{name} " + ", ".join(f"{{paper_full_budget[{name}][{i}]}}{unit}" for i in range(len(nfes)))
                        for name in full) + "."] if full and nfes else []


def draw_budget(path, curves, metric, paper, ylabel, title, legend="lower right", nfes=(1, 2, 5, 10)):
    """A budget curve's figure: `metric` at NFE 1 and at NFE 10 against the training steps, a line per curve
    (curves: {name: [{"steps", metric: a value per NFE of nfes}]}), the paper's value at its full budget dashed
    (paper: {name: a value per NFE})."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), sharey=True)
    for ax, nfe in zip(axes, (1, 10)):
        for i, (name, points) in enumerate(curves.items()):
            ax.plot([p["steps"] for p in points], [p[metric][nfes.index(nfe)] for p in points], "o-", color=f"C{i}",
                    label=name)
            if name in paper:
                ax.axhline(paper[name][nfes.index(nfe)], color=f"C{i}", ls="--", lw=1, label=f"{name}, paper")
        ax.set_title(f"NFE {nfe}")
        ax.set_xlabel("training steps (batch 64)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel(ylabel)
    axes[1].legend(fontsize=8, loc=legend)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_summary(summary, data, figure, draw, name, results):
    """A table script's own files beside its runs: `data` as JSON at `summary` and the figure that draw(figure)
    makes, published as the result file `name`'s figure (publish_figure, whose path it returns)."""
    summary.parent.mkdir(parents=True, exist_ok=True)
    summary.write_text(json.dumps(data, indent=2))
    draw(figure)
    print(f"written: {summary}, {figure}")
    return publish_figure(figure, name, results)


def record(name, script, argv, example, load, results, code, **fields):
    """benchmarks.results.record of a table script's result file `name`: as its commands the script's (python -m
    benchmarks.<script> argv) and a run's train.py and eval.py (example), as its code `code` with this file and
    the script's, its LoadSampler's timing, its --results folder; the other fields as given."""
    return result_files.record(name, commands=[command_line(script, argv), *example], timing=load.summary(),
                               code=[*code, "benchmarks/runs.py", f"benchmarks/{script}.py"],
                               results=results_folder(results), **fields)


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
