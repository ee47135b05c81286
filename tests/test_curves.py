"""The training curves (curves.py) and their figure (benchmarks/curves.py); train.py's use of them is tested in
tests/test_train_eval.py. The clock is a fake one: no number here depends on the machine's speed."""
import os

import pytest
import torch

import curves
from conftest import run


class Clock:
    """A clock that moves 1.5 s each time it is read."""

    def __init__(self):
        self.now = 100.0

    def __call__(self):
        self.now += 1.5
        return self.now


def write(folder, first, steps, every=2, last=None, parts=lambda step: {"anchor": torch.tensor(step / 10)}):
    log = curves.Curves(folder, every, clock=Clock()).open(first)
    try:
        for step in range(first + 1, steps + 1):
            if log.due(step, steps if last is None else last):
                log.log(step, 1e-3 * step, parts(step))
    finally:
        log.close()


def test_a_row_every_few_steps_and_at_the_last_with_the_exact_values(tmp_path):
    write(tmp_path, 0, 7, every=3)
    rows = curves.read(tmp_path / curves.FILE)
    assert [r["step"] for r in rows] == [3, 6, 7]
    assert [r["anchor"] for r in rows] == [float(torch.tensor(s / 10)) for s in (3, 6, 7)]  # float32's, exactly
    assert [r["lr"] for r in rows] == [1e-3 * s for s in (3, 6, 7)]
    assert [r["seconds"] for r in rows] == [1.5, 3.0, 4.5]  # from the clock's first reading at open
    assert curves.columns_of(tmp_path / curves.FILE) == ["step", "seconds", "lr", "anchor"]


def test_a_term_that_appears_later_gets_its_column_and_the_earlier_rows_leave_it_empty(tmp_path):
    write(tmp_path, 0, 6, parts=lambda step: {"anchor": step, **({"weight": step / 2} if step > 2 else {})})
    assert curves.columns_of(tmp_path / curves.FILE) == ["step", "seconds", "lr", "anchor", "weight"]
    rows = curves.read(tmp_path / curves.FILE)
    assert [(r["step"], r["anchor"], r["weight"]) for r in rows] == [(2, 2, None), (4, 4, 2.0), (6, 6, 3.0)]
    assert not list(tmp_path.glob("*.tmp"))


def test_a_resumed_run_drops_the_rows_beyond_its_checkpoint_and_a_torn_line_and_goes_on(tmp_path):
    path = tmp_path / curves.FILE
    write(tmp_path, 0, 8, last=20)  # killed after step 8, its checkpoint at step 5
    path.write_text(path.read_text() + "9,13.5,0.009,0.9")  # and while writing a row: no end of line
    assert [r["step"] for r in curves.read(path)] == [2, 4, 6, 8]
    write(tmp_path, 5, 10)
    rows = curves.read(path)
    assert [r["step"] for r in rows] == [2, 4, 6, 8, 10]
    assert [r["seconds"] for r in rows] == [1.5, 3.0, 4.5, 6.0, 7.5]  # on from step 4's
    whole = tmp_path / "whole"
    write(whole, 0, 10)
    assert [{k: v for k, v in r.items() if k != "seconds"} for r in rows] == \
        [{k: v for k, v in r.items() if k != "seconds"} for r in curves.read(whole / curves.FILE)]


def test_a_new_run_in_the_folder_starts_a_new_file(tmp_path):
    write(tmp_path, 0, 8)
    write(tmp_path, 0, 4)
    assert [r["step"] for r in curves.read(tmp_path / curves.FILE)] == [2, 4]


def test_a_crash_while_the_header_grows_keeps_the_earlier_rows(tmp_path, monkeypatch):
    log = curves.Curves(tmp_path, 1, clock=Clock()).open(0)
    log.log(1, 0.1, {"anchor": 1.0})
    log.log(2, 0.1, {"anchor": 2.0})

    def crash(source, target):  # the new file written, the process killed before its rename
        raise KeyboardInterrupt
    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(KeyboardInterrupt):
        log.log(3, 0.1, {"anchor": 3.0, "weight": 1.0})
    assert [(r["step"], r["anchor"]) for r in curves.read(tmp_path / curves.FILE)] == [(1, 1.0), (2, 2.0)]
    assert [p.name for p in tmp_path.iterdir() if p.is_file()] == [curves.FILE]  # no temporary file left
    log.close()


def test_the_curves_script_draws_two_runs(tmp_path):
    write(tmp_path / "rmfp", 0, 6)
    write(tmp_path / "rfmp", 0, 4, parts=lambda step: {"rcfm": 1 / step})
    out = tmp_path / "curves.png"
    run("-m", "benchmarks.curves", "--runs", str(tmp_path / "rmfp"), str(tmp_path / "rfmp"), "--out", str(out))
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    result = run("-m", "benchmarks.curves", "--runs", str(tmp_path / "none"), "--out", str(out), check=False)
    assert result.returncode and "no curves.csv" in result.stderr and "Traceback" not in result.stderr
