"""benchmarks/probe.py and the staleness it gives benchmarks/results.py: a section goes stale when the behaviour of a
configuration it trained moves, and only then. The changes are made in a temporary copy of the repository, whose
scripts run as subprocesses (so that the copy's modules, not this checkout's, are imported)."""
import json
import re
import shutil
import subprocess
import sys

import pytest

from benchmarks import probe, results

RECORD = """
from benchmarks import results, probe
C = probe.configuration_of
runs = {"lasa_rfm": [C(["--task", "lasa", "--method", "rfmp"], [1, 2])],
        "lasa_rmf": [C(["--task", "lasa", "--method", "rmfp-x1"], [1, 2])],
        "pusht_rmf": [C(["--task", "pusht", "--method", "rmfp-v", "--epochs", "30"], [1, 2])]}
for name, configurations in runs.items():
    results.record(name, rows=[{"method": name, "nfe": 1, "x": 1.0}], metrics=[results.Metric("x", "x")],
                   commands=["python -m benchmarks." + name], seeds=[0], budget="3 steps", code=[],
                   configurations=configurations)
"""
CHECK = """
import json
from benchmarks import results
print(json.dumps({p.stem: results.stale_notice(p.stem, json.loads(p.read_text()))
                  for p in sorted(results.RESULTS.glob("*.json"))}))
"""


def run(copy, script):
    done = subprocess.run([sys.executable, "-c", script], cwd=copy, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


@pytest.fixture(scope="module")
def copy(tmp_path_factory):
    """A copy of the repository's tracked files with three result files of its own, recorded there."""
    root = tmp_path_factory.mktemp("repository")
    tracked = subprocess.run(["git", "ls-files"], cwd=results.ROOT, capture_output=True, text=True,
                             check=True).stdout.split()
    for name in tracked:
        source = results.ROOT / name
        if source.is_file() and not name.startswith("results/"):
            (root / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, root / name)
    run(root, RECORD)
    return root


def stale_after(copy, edits):
    """{section: its stale notice} with the edits {file: (pattern, replacement)} made in the copy, then undone."""
    before = {name: (copy / name).read_text() for name in edits}
    try:
        for name, (pattern, replacement) in edits.items():
            text, count = re.subn(pattern, replacement, before[name], flags=re.M)
            assert count, f"{pattern!r} not in {name}"
            (copy / name).write_text(text)
        return json.loads(run(copy, CHECK))
    finally:
        for name, text in before.items():
            (copy / name).write_text(text)


def test_a_renamed_function_an_unused_option_and_a_reworded_docstring_leave_every_section_current(copy):
    notices = stale_after(copy, {
        "rmfp.py": (r"sample_semigroup_times|Riemannian MeanFlow Policy, RMFP", lambda m: {
            "sample_semigroup_times": "draw_semigroup_times"}.get(m.group(0), "RMFP, the Riemannian MeanFlow Policy")),
        "train.py": (r"^    net: NetArgs", '    unused_option: int = 0\n    """read by nothing"""\n    net: NetArgs')})
    assert notices == {"lasa_rfm": "", "lasa_rmf": "", "pusht_rmf": ""}


def test_a_changed_default_of_one_task_marks_its_sections_stale_and_no_other(copy):
    notices = stale_after(copy, {"envs/lasa.py": (r"^EPOCHS = 100\b", "EPOCHS = 50")})
    assert notices["pusht_rmf"] == ""
    for name in ("lasa_rfm", "lasa_rmf"):
        assert notices[name].startswith("**Stale**: the behaviour it was measured on has moved: `lasa ")
        assert " at schedule, train, sample, env;" in notices[name]  # the warm-up is a quarter of a short run
    notices = stale_after(copy, {"envs/pusht.py": (r"^EPOCHS = 30\b", "EPOCHS = 20")})
    assert notices["lasa_rfm"] == notices["lasa_rmf"] == ""
    assert "`pusht rmfp-v | nfe 1 2` at schedule, train, sample, env;" in notices["pusht_rmf"]  # --epochs 30 was the default


def test_a_changed_time_law_marks_every_rmf_section_stale_and_no_rfm_one(copy):
    notices = stale_after(copy, {"rmfp.py": (r"Beta\(torch\.tensor\(1\.9", "Beta(torch.tensor(2.1")})
    assert notices["lasa_rfm"] == ""
    assert " at draws, train, sample, env (code changed since: rmfp.py);" in notices["lasa_rmf"]
    assert " at draws, train, sample, env (code changed since: rmfp.py);" in notices["pusht_rmf"]


def test_the_keys_round_trip_and_the_run_options_are_left_out():
    c = probe.configuration_of(["--task", "kitchen", "--method", "rfmp", "--prior", "uni", "--seed", "3", "--out",
                                "runs/x", "--threads", "1", "--resume", "--epochs", "60", "--lambda-semi", "2"],
                               [10, 1, 1])
    assert c == probe.Configuration("kitchen", "rfmp", ("--prior", "uni", "--lambda-semi", "2"), (1, 10))
    assert probe.Configuration.from_key(c.key()) == c  # --epochs 60 is kitchen's default: left out
    assert probe.Configuration.from_key(probe.Configuration("toolhang").key()) == probe.Configuration("toolhang")


def test_compare_names_what_moved_within_the_tolerance():
    recorded = {"draws": {"s": [1.0, 2.0], "t": [3.0]}, "env": {"observations": [10.0, 0.0]}}
    assert probe.compare(recorded, json.loads(json.dumps(recorded))) == []
    near = {"draws": {"s": [1.0 + 5e-6, 2.0], "t": [3.0]}, "env": {"observations": [10.0, 5e-7]}}
    assert probe.compare(recorded, near) == []  # 5e-6 relative; 5e-7 absolute beside a 10
    far = {"draws": {"s": [1.0 + 5e-5, 2.0]}, "env": {"observations": [10.0, 0.0], "score x": [1.0]}}
    assert probe.compare(recorded, far) == ["draws/s", "draws/t", "env/score x"]  # in the probe's order
    assert probe.compare({"absent": {"data": "x"}}, far) == []  # data absent: its stages are not compared


def test_a_probe_is_the_same_twice_and_moves_with_the_method():
    lasa = probe.configuration_of(["--task", "lasa", "--method", "rmfp-x1"], [1])
    first = probe.probe(lasa)
    assert probe.compare(first, probe.probe(lasa)) == []
    other = probe.probe(probe.configuration_of(["--task", "lasa", "--method", "rmfp-v"], [1]))
    moved = probe.compare(first, other)
    assert "windows/chunks" not in moved and "train/loss" in moved and "sample/nfe 1" in moved
