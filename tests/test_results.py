"""benchmarks/results.py: RESULTS.md is what results/*.json render; the code fingerprint ignores docstrings and comments
and nothing else; a section whose code changed is shown as stale with the files; notes take their figures from the
JSON."""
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
                          results=tmp_path / "results")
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
