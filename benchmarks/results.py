"""Result files and the page rendered from them: python -m benchmarks.results [--check].

Every table and figure script ends with `record(name, ...)`, which writes results/<name>.json (atomically): the
numbers (rows of {method, nfe, metric: value, metric_seeds: [...]}) beside the paper's, the exact commands, the
full commit it was recorded at and those its runs were trained at (each run folder's times.json keeps its own, so
that a table re-recorded from kept runs names theirs; and whether the tracked files differed), the seeds, the
budget, the episodes, the wall time with the load average (of the runs, from their times.json, where it has runs;
else of the script), the machine, the behaviour probe of each configuration its runs trained (benchmarks/probe.py: a
short deterministic run through every stage, kept as numbers), and a fingerprint of the code the numbers depend on:
for each file (the method, network, manifold and prior, policy, train.py, eval.py, the run control, the task's env
module and expert, the script) a hash of its code with docstrings and comments left out.

`python -m benchmarks.results` writes RESULTS.md from results/*.json, a section per file in SECTIONS' order: the
command, commit, budget, machine and wall time, our table beside the paper's values (mean ± standard deviation over
training seeds where there are several), the figure, and the notes, whose figures are format fields filled from the
JSON ("{rows[0][dtw]:.3f}"), never typed. A section is marked stale when a probe of its configurations, recomputed
at today's code, moved beyond probe.TOLERANCE, naming the configuration and the stages; a renamed function, a new
option left at its default or a reworded docstring move none. A file recorded before the probes is stale when its
fingerprint no longer matches the code. A table of SECTIONS with no result file is listed as not measured at this
code. `--check` exits 1 when RESULTS.md is not what it would render (a CI test runs it; it recomputes every probe,
about a second a configuration).

Exports: ROOT, RESULTS, SECTIONS, CORE, fingerprint, changed_files, git_state, LoadSampler, Metric, record,
trained_at, probe_now, moved_probes, stale_notice, dumps, render, Args, main.
"""
import ast
import dataclasses
import hashlib
import json
import os
import pathlib
import platform
import re
import statistics
import subprocess
import sys
import threading
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
RESULTS = ROOT / "results"
PAGE = ROOT / "RESULTS.md"

# the code every trained and evaluated number depends on; a table adds its task's env module, expert and script
CORE = ("manifolds.py", "priors.py", "nets.py", "rfmp.py", "rmfp.py", "rdp.py", "policy.py", "checkpoint.py",
        "train.py", "eval.py", "run_control.py", "envs/__init__.py")

from benchmarks.sections import SECTIONS, STAND_INS  # noqa: E402 (the page's sections, in order)


def _code_of(source):
    """The code of a Python source with its docstrings (and every other bare string statement, such as the field
    docstrings of a dataclass) and its comments left out, in ast.unparse's canonical layout."""
    tree = ast.parse(source)
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(body, list):
            kept = [s for s in body if not (isinstance(s, ast.Expr) and isinstance(s.value, ast.Constant)
                                            and isinstance(s.value.value, str))]
            node.body = kept or [ast.Pass()]
    return ast.unparse(tree)


def fingerprint(files, root=None):
    """{path: sha256 of its code (docstrings and comments left out)[:16]} for files relative to root (the
    repository's by default); a missing file maps to None."""
    prints = {}
    for name in files:
        path = pathlib.Path(root or ROOT) / name
        prints[name] = (hashlib.sha256(_code_of(path.read_text()).encode()).hexdigest()[:16]
                        if path.is_file() else None)
    return prints


def changed_files(recorded, root=None):
    """The files of a recorded fingerprint whose code is not what it was (or which are gone)."""
    now = fingerprint(recorded, root)
    return [name for name, value in recorded.items() if now[name] != value]


def _git(*args):
    try:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return ""


def git_state(files=()):
    """(the full commit of HEAD, the tracked files that differ from it: of `files`, or all where none are named)."""
    return _git("rev-parse", "HEAD"), _git("diff", "--name-only", "HEAD", "--", *files).split()


class LoadSampler:
    """The machine's 1-minute load average sampled every `every` seconds on a thread while a run lasts, and its
    wall time: with LoadSampler() as load: ...; load.summary() -> {"wall_s", "load_average": {min, mean, max}}."""

    def __init__(self, every=30.0):
        self.every, self.samples, self.stop = every, [], threading.Event()

    def _sample(self):
        try:
            self.samples.append(os.getloadavg()[0])
        except (AttributeError, OSError):
            pass

    def _run(self):
        while not self.stop.wait(self.every):
            self._sample()

    def __enter__(self):
        self.start = time.time()
        self._sample()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join()
        self._sample()
        self.wall_s = time.time() - self.start

    def summary(self):
        load = ({"min": min(self.samples), "mean": statistics.fmean(self.samples), "max": max(self.samples)}
                if self.samples else None)
        return {"wall_s": round(self.wall_s, 1), "load_average": load}


def machine():
    import torch
    return {"system": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "python": platform.python_version(), "torch": torch.__version__}


@dataclasses.dataclass
class Metric:
    key: str
    """the rows' key of the value"""
    label: str
    """the column's heading"""
    format: str = ".3f"
    """format spec of a value"""


def record(name, *, rows, metrics, commands, seeds, budget, code, paper=(), episodes=None, timing=None, figure=None,
           notes=(), extra=None, results=RESULTS, configurations=None, runs=None):
    """Write results/<name>.json; returns its path.

    rows: [{"method": str, "nfe": int, <metric key>: mean value, "<key>_seeds": [one value per seed]?, ...}];
    paper: the paper's rows in the same layout; metrics: [Metric]; commands: the exact commands, in order;
    code: the files the numbers depend on (CORE is added); timing: LoadSampler.summary(); notes: sentences whose
    figures are format fields of this JSON; configurations: the probe.Configuration of each distinct run (default:
    those that runs.train_and_eval trained or kept in this process), whose behaviour probes the file keeps; runs:
    the run folders (default: those that runs.train_and_eval trained or kept in this process), whose times.json
    give the commits the runs were trained at (trained_at) and the timing, the sum of their wall times, with timing
    kept as this recording's (recording); without runs, the timing is this recording's."""
    from atomic import write_atomically
    from benchmarks import probe, runs as run_files

    configurations = probe.TRAINED if configurations is None else configurations
    folders = list(dict.fromkeys(run_files.FOLDERS if runs is None else runs))

    files = sorted({*CORE, *code})
    head, changed = git_state(files)
    trained = trained_at(folders, files) if folders else {"timing": timing}
    data = {"name": name, "commit": head, "dirty": bool(changed), **{k: v for k, v in trained.items() if k != "timing"},
            "code": fingerprint(files), "commands": list(commands), "seeds": list(seeds), "budget": budget,
            "episodes": episodes, "metrics": [dataclasses.asdict(m) for m in metrics], "rows": list(rows),
            "paper": list(paper), "timing": trained["timing"], **({"recording": timing} if folders else {}),
            "machine": machine(), "figure": figure, "notes": list(notes),
            "written": time.strftime("%Y-%m-%d %H:%M:%S %Z"), **(extra or {}),
            "probes": {c.key(): probe_now(c.key()) for c in dict.fromkeys(configurations)}}
    _render_notes(data)  # a note that does not format fails here, not on the page
    path = pathlib.Path(results) / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomically(path, lambda f: f.write(dumps(data).encode()))
    return path


def trained_at(folders, files):
    """What the run folders' times.json (benchmarks/runs.py) say of their training: {"trained_at": [{"commit" (None
    where a folder does not say), "dirty" (whether one of `files` differed from it), "runs"}], "timing": {"wall_s":
    the sum of the runs' wall times (training, evaluations), "load_average": over their trainings, "runs": how many
    were summed}}."""
    commits, walls, loads = {}, [], []
    for folder in folders:
        path = pathlib.Path(folder) / "times.json"
        times = json.loads(path.read_text()) if path.exists() else {}
        entry = commits.setdefault(times.get("commit"), {"commit": times.get("commit"), "dirty": False, "runs": 0})
        entry["runs"] += 1
        entry["dirty"] |= bool(set(times.get("dirty") or ()) & set(files))
        seconds = [v for k, v in times.items() if k.endswith("_s") and isinstance(v, (int, float))]
        walls += [sum(seconds)] if seconds else []
        loads += [(times["load_average"], times.get("train_s") or 0)] if times.get("load_average") else []
    weight = sum(w for _, w in loads)  # the mean over the trainings' time, or over the runs where none says
    load = {"min": min(a["min"] for a, _ in loads), "max": max(a["max"] for a, _ in loads),
            "mean": (sum(a["mean"] * w for a, w in loads) / weight if weight
                     else statistics.fmean(a["mean"] for a, _ in loads))} if loads else None
    return {"trained_at": list(commits.values()),
            "timing": {"wall_s": round(sum(walls), 1), "load_average": load, "runs": len(walls)}}


def dumps(data):
    """A result file's text: indented JSON, with each configuration's probe on one line of its own."""
    probes = data.get("probes")
    text = json.dumps({k: v for k, v in data.items() if k != "probes"}, indent=1)
    if probes is None:
        return text + "\n"
    lines = [f"  {json.dumps(key)}: {json.dumps(value, separators=(', ', ': '))}" for key, value in probes.items()]
    return text[:-2] + ',\n "probes": {' + ("\n" + ",\n".join(lines) + "\n " if lines else "") + "}\n}\n"


def _render_notes(data):
    return [note.format(**data) for note in data.get("notes", [])]


def _cell(row, metric):
    if row is None or metric["key"] not in row or row[metric["key"]] is None:
        return "–"
    value = format(row[metric["key"]], metric["format"])
    spread = row.get(f"{metric['key']}_seeds")
    if spread and len(spread) > 1:
        value += f" ± {format(statistics.stdev(spread), metric['format'])}"
    return value


def table(data):
    """Our rows beside the paper's: a line per method, a column per NFE and metric, the paper's value in brackets."""
    metrics, rows = data["metrics"], data["rows"]
    paper = {(r["method"], r.get("nfe")): r for r in data.get("paper", [])}
    methods = list(dict.fromkeys(r["method"] for r in rows))
    nfes = list(dict.fromkeys(r.get("nfe") for r in rows))
    heads = [f"{m['label']} NFE {n}" if n is not None else m["label"] for n in nfes for m in metrics]
    lines = ["| method | " + " | ".join(heads) + " |", "|---" * (len(heads) + 1) + "|"]
    ours = {(r["method"], r.get("nfe")): r for r in rows}
    for method in methods:
        cells = []
        for n in nfes:
            for m in metrics:
                cell = _cell(ours.get((method, n)), m)
                theirs = paper.get((method, n))
                if theirs is not None and theirs.get(m["key"]) is not None:
                    cell += f" ({format(theirs[m['key']], m['format'])})"
                cells.append(cell)
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


OUTSIDE_PATH = re.compile(r"(?<![\w.-])(?:\.\./|/)[^\s;,]*")


def shown_path(text, root=None):
    """Text with every path outside the repository (a relative one that climbs out of it, or an absolute one
    elsewhere) shown as <elsewhere>/NAME: the page names a file, never where it lay on the machine that measured."""
    root = pathlib.Path(root or ROOT).resolve()

    def replace(match):
        path = match.group(0)
        resolved = pathlib.Path(path if path.startswith("/") else root / path).resolve()
        if resolved == root or resolved.is_relative_to(root):
            return path
        return f"<elsewhere>/{pathlib.PurePath(path).name}"
    return OUTSIDE_PATH.sub(replace, text)


_PROBES = {}
"""configuration key -> its probe at today's code, computed once per process"""


def probe_now(key):
    """The behaviour probe of a configuration (its key) at today's code (benchmarks/probe.py), memoised."""
    from benchmarks import probe
    if key not in _PROBES:
        _PROBES[key] = probe.probe(probe.Configuration.from_key(key))
    return _PROBES[key]


def moved_probes(data):
    """{configuration key: the "stage/name" entries of its probe that moved} of a result file's probes."""
    from benchmarks import probe
    moved = {key: probe.compare(recorded, probe_now(key)) for key, recorded in data["probes"].items()}
    return {key: names for key, names in moved.items() if names}


def stale_notice(name, data, root=None):
    """The sentence that marks a section stale, or "" for a current one: by its behaviour probes where the file
    has them, else (files recorded before the probes, or of no configuration) by its code's fingerprint."""
    rerun = f"re-run `{SECTIONS.get(name, ('', data['commands'][0]))[1]}` to bring it up to date"
    if data.get("probes"):
        moved = moved_probes(data)
        if not moved:
            return ""
        changed = changed_files(data["code"], root)
        stages = {key: list(dict.fromkeys(name.split("/")[0] for name in names)) for key, names in moved.items()}
        where = "; ".join(f"`{key}` at {', '.join(stages[key])}" for key in list(moved)[:3])
        more = f"; and {len(moved) - 3} more configurations" if len(moved) > 3 else ""
        return (f"**Stale**: the behaviour it was measured on has moved: {where}{more}"
                + (f" (code changed since: {', '.join(changed)})" if changed else "") + f"; {rerun}.")
    changed = changed_files(data["code"], root)
    return f"**Stale**: measured on code that has since changed ({', '.join(changed)}); {rerun}." if changed else ""


def _commits(data):
    """Where the section's numbers come from: `commit X` (the recording's); with runs, the commits they were trained
    at, and the recording's where it is none of them."""
    if "trained_at" not in data:
        return f"commit `{data['commit']}`"
    several = len(data["trained_at"]) > 1
    named = [(f"`{t['commit']}`" if t["commit"] else "a commit its run folders do not name")
             + (f" ({t['runs']} run{'s' * (t['runs'] != 1)})" if several or not t["commit"] else "")
             for t in data["trained_at"]]
    text = "trained at " + (", ".join(named[:-1]) + " and " if several else "") + named[-1]
    return text + ("" if data["commit"] in {t["commit"] for t in data["trained_at"]}
                   else f"; recorded at `{data['commit']}`")


def section(name, data, root=None):
    title = SECTIONS.get(name, (data.get("title", name),))[0]
    stale = stale_notice(name, data, root)
    lines = [f"## {title}", ""]
    if stale:
        lines += [stale, ""]
    elif data.get("dirty") or any(t["dirty"] for t in data.get("trained_at", ())):
        lines += ["**Measured on uncommitted changes** to the files below (the commit does not hold them).", ""]
    timing = data.get("timing") or {}
    load = timing.get("load_average")
    summed = f"{timing.get('runs')} runs'" if timing.get("runs") != 1 else "1 run's"
    commands, budget = [shown_path(c, root) for c in data["commands"]], shown_path(data["budget"], root)
    lines += ["Commands:", "", "```", *commands, "```", "",
              *(["(<elsewhere>/NAME: a file outside the repository; docs/usage.md says where to download it.)", ""]
                if "<elsewhere>/" in "".join(commands) + budget else []),
              f"- {_commits(data)}; seeds {', '.join(map(str, data['seeds']))}; budget: {budget}"
              + (f"; {data['episodes']} episodes per score" if data.get("episodes") else ""),
              f"- {data['machine']['cpus']} CPUs ({data['machine']['processor']}), torch {data['machine']['torch']}"
              + (f"; wall time {timing['wall_s'] / 60:.1f} min" if timing.get("wall_s") else "")
              + (f", the sum over its {summed} training and evaluation (their run folders' times.json)"
                 if timing.get("wall_s") and timing.get("runs") else "")
              + (f", load average {load['min']:.1f}–{load['max']:.1f} (mean {load['mean']:.1f})" if load else "")
              + (" during their training" if load and timing.get("runs") else ""),
              "", "Ours" + (", the paper's in brackets" if data.get("paper") else "") +
              (" (mean ± standard deviation over the training seeds)" if len(data["seeds"]) > 1 and any(
                  key.endswith("_seeds") for row in data["rows"] for key in row) else "") + ":", "",
              table(data), ""]
    if data.get("figure"):
        lines += [f"![{title}]({data['figure']})", ""]
    lines += [f"- {note}" for note in _render_notes(data)]
    return "\n".join(lines).rstrip() + "\n"



def render(results=RESULTS, root=None):
    """The text of RESULTS.md from the result files."""
    files = {p.stem: json.loads(p.read_text()) for p in sorted(pathlib.Path(results).glob("*.json"))}
    order = [n for n in SECTIONS if n in files] + sorted(n for n in files if n not in SECTIONS)
    missing = [n for n in SECTIONS if n not in files]
    parts = ["# Results", "",
             "Written by `python -m benchmarks.results` from the result files in `results/`, which the benchmark "
             "scripts write; do not edit it by hand (CI checks it with `--check`). Each section names the commit its "
             "runs were trained at; one whose measured behaviour has moved since (its behaviour probes, "
             "benchmarks/probe.py) is marked stale. Earlier, hand-written versions of this page are in git's "
             "history.", ""]
    parts += [f"{SECTIONS[n][0]} is not measured at the paper's protocol: {STAND_INS[n][1]}; the section "
              f"\"{SECTIONS[STAND_INS[n][0]][0]}\" stands in for it (`{SECTIONS[n][1]}` writes it)." + "\n"
              for n in missing if n in STAND_INS and STAND_INS[n][0] in files]
    missing = [n for n in missing if n not in STAND_INS or STAND_INS[n][0] not in files]
    if missing:
        parts += ["Not measured at this code yet: " + "; ".join(f"{SECTIONS[n][0]} (`{SECTIONS[n][1]}`)"
                                                               for n in missing) + ".", ""]
    return "\n".join(parts) + "\n" + "\n".join(section(n, files[n], root) for n in order)


@dataclasses.dataclass
class Args:
    check: bool = False
    """write nothing; exit 1 when RESULTS.md is not what results/*.json render"""


def main(argv=None):
    import cli
    args = cli.parse(Args, sys.argv[1:] if argv is None else list(argv), description=__doc__)
    text = render()
    if args.check:
        if not PAGE.exists() or PAGE.read_text() != text:
            print("RESULTS.md is not what results/*.json render: run python -m benchmarks.results", file=sys.stderr)
            return 1
        print("RESULTS.md is up to date")
        return 0
    PAGE.write_text(text)
    print(f"written: {PAGE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
