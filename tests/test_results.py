"""benchmarks/results.py: RESULTS.md is what results/*.json render; the code fingerprint ignores docstrings and comments
and nothing else; a section whose code changed is shown as stale with the files; notes take their figures from the
JSON; a table written from kept runs names the commits and time of their training (their times.json)."""
import json

import pytest

from benchmarks import results

CODE = '''"""A module docstring."""
import math


def f(x):
    """f's docstring."""
    return math.sqrt(x)  # a comment
'''


def test_results_md_is_what_the_result_files_render():
    assert results.main(["--check"]) == 0, "run python -m benchmarks.results and commit RESULTS.md"


def test_the_fingerprint_ignores_docstrings_and_comments_and_sees_code(tmp_path):
    path = tmp_path / "m.py"
    path.write_text(CODE)
    before = results.fingerprint(["m.py"], tmp_path)["m.py"]
    path.write_text(CODE.replace("f's docstring.", "reworded").replace("# a comment", "# another").replace(
        '"""A module docstring."""', '"""Another one,\non two lines."""'))
    assert results.fingerprint(["m.py"], tmp_path)["m.py"] == before
    path.write_text(CODE.replace("math.sqrt(x)", "math.sqrt(x) + 0"))
    assert results.fingerprint(["m.py"], tmp_path)["m.py"] != before
    assert results.fingerprint(["gone.py"], tmp_path) == {"gone.py": None}


def written(tmp_path, monkeypatch, notes=()):
    """A result file recorded over a code tree of one file, m.py, in tmp_path/code."""
    code = tmp_path / "code"
    code.mkdir()
    (code / "m.py").write_text(CODE)
    monkeypatch.setattr(results, "CORE", ())
    monkeypatch.setattr(results, "ROOT", code)
    rows = [{"method": "RMF-x1", "nfe": 1, "dtw": 0.05, "dtw_seeds": [0.04, 0.06]},
            {"method": "RMF-x1", "nfe": 10, "dtw": 0.03, "dtw_seeds": [0.03, 0.03]}]
    path = results.record("table1_lasa", rows=rows, metrics=[results.Metric("dtw", "DTW", ".3f")],
                          commands=["python -m benchmarks.lasa_table"], seeds=[0, 1], budget="100 epochs",
                          code=["m.py"], paper=[{"method": "RMF-x1", "nfe": 1, "dtw": 0.022}], notes=notes,
                          timing={"wall_s": 600.0, "load_average": {"min": 1.0, "mean": 1.5, "max": 2.0}},
                          results=tmp_path / "results", runs=[], configurations=[])  # none of this process's runs
    return path, code


def test_a_section_shows_our_values_with_their_spread_beside_the_papers(tmp_path, monkeypatch):
    path, code = written(tmp_path, monkeypatch, notes=["RMF-x1 at NFE 1: {rows[0][dtw]:.3f} rad"])
    page = results.render(tmp_path / "results", code)
    assert "| RMF-x1 | 0.050 ± 0.014 (0.022) | 0.030 ± 0.000 |" in page  # stdev of 0.04, 0.06
    assert "- RMF-x1 at NFE 1: 0.050 rad" in page and "Stale" not in page
    assert "wall time 10.0 min, load average 1.0–2.0 (mean 1.5)" in page
    assert "Not measured at this code yet: Table II" in page  # the tables without a file are named
    data = json.loads(path.read_text())
    assert data["seeds"] == [0, 1] and len(data["commit"]) in (0, 40) and set(data["code"]) == {"m.py"}


def test_a_section_whose_code_changed_is_marked_stale_with_the_files(tmp_path, monkeypatch):
    _, code = written(tmp_path, monkeypatch)
    (code / "m.py").write_text(CODE.replace("# a comment", "# a comment reworded"))
    assert "Stale" not in results.render(tmp_path / "results", code)
    (code / "m.py").write_text(CODE.replace("sqrt", "exp"))
    assert "**Stale**: measured on code that has since changed (m.py)" in results.render(tmp_path / "results", code)


def test_a_note_that_names_a_missing_figure_fails_when_it_is_recorded(tmp_path, monkeypatch):
    with pytest.raises(KeyError):
        written(tmp_path, monkeypatch, notes=["{no_such_value}"])


def test_paths_outside_the_repository_are_shown_by_their_name():
    root = results.ROOT
    line = (f"python train.py --data ../shared/data/pusht/x.zarr --out runs/a --results {root / 'results'} "
            "--json /tmp/elsewhere/e.json; demonstrations ../shared/d.hdf5, data/kitchen_expert.hdf5")
    assert results.shown_path(line) == (f"python train.py --data <elsewhere>/x.zarr --out runs/a --results "
                                        f"{root / 'results'} --json <elsewhere>/e.json; demonstrations <elsewhere>/d.hdf5, "
                                        "data/kitchen_expert.hdf5")
    assert results.shown_path("python -m benchmarks.lasa_table --jobs 2") == "python -m benchmarks.lasa_table --jobs 2"


def test_a_table_re_recorded_from_a_kept_run_names_the_commit_and_time_the_run_was_trained_at(tmp_path, monkeypatch):
    """train_and_eval keeps in the run folder the commit its run trained at and its times; a table written later from
    the kept run (here: after the run's times.json is made to say another commit) takes them from there, not from
    the re-recording, and the page says so."""
    from benchmarks import runs
    from conftest import TINY

    monkeypatch.setattr(runs, "FOLDERS", [])
    folder = tmp_path / "run"
    options = (["--task", "lasa", "--method", "rfmp", "--data", "CShape", *TINY, "--max-steps", "2"], ["--nfe", 1], 1)
    _, times = runs.train_and_eval(folder, *options)
    head, _ = results.git_state()
    assert times["commit"] == head and len(head) == 40 and times["train_s"] > 0 and times["eval_s"] > 0
    assert json.loads((folder / "times.json").read_text()) == times and times["load_average"]["max"] >= 0
    earlier = {**times, "commit": "1" * 40, "dirty": ["rmfp.py"], "train_s": 500.0, "eval_s": 100.0,
               "load_average": {"min": 1.0, "mean": 1.5, "max": 2.0}}
    (folder / "times.json").write_text(json.dumps(earlier))
    assert runs.train_and_eval(folder, *options)[1] == earlier  # kept: neither trained nor evaluated again
    path = results.record("table1_lasa", rows=[{"method": "RFM", "nfe": 1, "dtw": 0.1}],
                          metrics=[results.Metric("dtw", "DTW")], commands=["python -m benchmarks.lasa_table"],
                          seeds=[0], budget="2 steps", code=["envs/lasa.py"], configurations=[],
                          timing={"wall_s": 0.4, "load_average": None}, results=tmp_path / "results")
    data = json.loads(path.read_text())
    assert data["trained_at"] == [{"commit": "1" * 40, "dirty": True, "runs": 1}] and data["commit"] == head
    assert data["timing"] == {"wall_s": 600.0, "load_average": earlier["load_average"], "runs": 1}
    assert data["recording"] == {"wall_s": 0.4, "load_average": None}
    page = results.section("table1_lasa", data)
    assert f"- trained at `{'1' * 40}`; recorded at `{head}`; seeds 0" in page
    assert ("wall time 10.0 min, the sum over its 1 run's training and evaluation (their run folders' times.json), "
            "load average 1.0–2.0 (mean 1.5) during their training") in page
    assert "**Measured on uncommitted changes**" in page  # rmfp.py, one of the files the numbers depend on, differed


def test_runs_at_several_commits_are_each_named_with_their_count_and_the_wall_time_is_their_sum(tmp_path):
    folders = []
    for i, (commit, seconds) in enumerate([("a" * 40, 60.0), ("b" * 40, 120.0), ("a" * 40, 30.0), (None, 90.0)]):
        folders.append(tmp_path / str(i))
        folders[-1].mkdir()
        times = {"train_s": seconds, "eval_s": 10.0, "eval_500_s": 5.0, "eval_options": ["--nfe", "1"]}
        if commit:
            times.update(commit=commit, dirty=["README.md"], load_average={"min": i, "mean": i + 0.5, "max": i + 1})
        (folders[-1] / "times.json").write_text(json.dumps(times))
    facts = results.trained_at(folders, ["rmfp.py"])
    assert facts["trained_at"] == [{"commit": "a" * 40, "dirty": False, "runs": 2},
                                   {"commit": "b" * 40, "dirty": False, "runs": 1},
                                   {"commit": None, "dirty": False, "runs": 1}]
    assert facts["timing"]["wall_s"] == 60 + 120 + 30 + 90 + 4 * 15 and facts["timing"]["runs"] == 4
    load = facts["timing"]["load_average"]  # over the three trainings that kept it, weighted by their time
    assert (load["min"], load["max"]) == (0, 3) and load["mean"] == pytest.approx((60 * .5 + 120 * 1.5 + 30 * 2.5) / 210)
    data = {"commit": "c" * 40, **facts}
    assert results._commits(data) == (f"trained at `{'a' * 40}` (2 runs), `{'b' * 40}` (1 run) and a commit its run "
                                      f"folders do not name (1 run); recorded at `{'c' * 40}`")


def test_a_paper_table_not_measured_at_its_protocol_names_the_section_that_stands_in_and_why(tmp_path, monkeypatch):
    path, code = written(tmp_path, monkeypatch)
    page = results.render(tmp_path / "results", code)
    assert "Table IV: Robomimic Tool Hang (`" in page.split("Not measured at this code yet:")[1]  # no stand-in yet
    path.rename(path.with_name("toolhang_budget.json"))
    page = results.render(tmp_path / "results", code)
    assert ("Table IV: Robomimic Tool Hang is not measured at the paper's protocol: the paper's budget costs about 54 "
            "CPU hours here" in page)
    assert 'the section "Tool Hang against the training budget" stands in for it' in page
    assert "Table IV: Robomimic Tool Hang (`" not in page and "Table V: Robomimic Transport (`" in page
