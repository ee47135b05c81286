"""Training curves, kept out of the paper's steps: every few steps of a run, its loss terms (those the progress bar
shows), its learning rate and its seconds of training, as PyTorch Lightning's CSV and TensorBoard loggers keep them.

    <run>/curves.csv      step,seconds,lr,<term>,...  a row per logged step (the csv module, no dependency)
    <run>/tensorboard/    TensorBoard's event files, when the tensorboard package is installed (else none)

The file is wide: a column per loss term, in the order the terms first appear. A term that appears later (a training
recipe's scalar) rewrites the file under the wider header, the earlier rows empty in its column. Rows are appended
and flushed one at a time (TensorBoard's events with them), and every rewrite goes to a temporary file renamed onto
curves.csv (atomic.py), so that a crash loses at most the row being written. A run resumed at step `first` drops
the rows beyond it, the steps it trains again, and a torn last line; its seconds go on from its last kept row, and
TensorBoard hides the dropped steps' events (SummaryWriter's purge_step).

run_control.TrainingLoop calls it; `python -m benchmarks.curves` draws the files. Exports: Curves, read, FILE.
"""
import csv
import io
import pathlib
import time

from atomic import write_atomically

FILE = "curves.csv"


def read(path):
    """The rows of a curves file, as {column: float, or None where empty}, "step" an int; a last line without its
    end of line (a crash while writing it) is left out."""
    lines = pathlib.Path(path).read_text(encoding="utf-8").splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines = lines[:-1]
    rows = []
    for row in csv.DictReader(lines):
        rows.append({k: None if v in ("", None) else int(v) if k == "step" else float(v) for k, v in row.items()})
    return rows


def columns_of(path):
    """The header of a curves file (the columns in their order)."""
    with open(path, encoding="utf-8", newline="") as f:
        return next(csv.reader(f), [])


class Curves:
    """The curves of the run in `folder`: a row every `every` steps and at the run's last step. `clock` gives the
    seconds (a test's fake clock)."""

    def __init__(self, folder, every, clock=time.monotonic):
        self.folder, self.path, self.every, self.clock = pathlib.Path(folder), pathlib.Path(folder) / FILE, every, clock
        self.columns, self.file, self.events = [], None, None

    def due(self, step, last):
        return step % self.every == 0 or step == last

    def open(self, first):
        """Start at step `first`: a new run (0) starts a new file, a resumed one keeps the rows up to `first`."""
        rows = [r for r in read(self.path) if r["step"] <= first] if first and self.path.exists() else []
        self.columns = columns_of(self.path) if rows else []
        self.offset = rows[-1]["seconds"] if rows else 0.0
        self._rewrite(rows)
        self.start = self.clock()
        try:
            from torch.utils.tensorboard import SummaryWriter  # ImportError without the tensorboard package
        except ImportError:
            self.events = None
        else:
            self.events = SummaryWriter(str(self.folder / "tensorboard"), purge_step=first + 1)
        return self

    def log(self, step, lr, parts):
        """The row of step `step`: the learning rate that step used (None: no column) and its loss terms
        {name: 0-d tensor or float}."""
        values = {"lr": lr} if lr is not None else {}
        values.update((k, float(v)) for k, v in parts.items())
        row = {"step": step, "seconds": round(self.offset + self.clock() - self.start, 3), **values}
        if set(row) - set(self.columns):  # a new column: the file again, under the wider header
            self.columns += [k for k in row if k not in self.columns]
            self._rewrite([*(read(self.path) if self.path.exists() else []), row])
        else:
            self._writer(self.file).writerow(row)
            self.file.flush()
        if self.events is not None:
            for name, value in values.items():
                self.events.add_scalar(name, value, step)
            self.events.flush()  # on disk with the CSV's row, not 2 minutes later (SummaryWriter's flush_secs)

    def close(self):
        if self.file is not None:
            self.file.close()
            self.file = None
        if self.events is not None:
            self.events.close()
            self.events = None

    def _writer(self, f):
        return csv.DictWriter(f, self.columns, restval="", lineterminator="\n")

    def _rewrite(self, rows):
        """curves.csv holds `rows` under self.columns (no file while there are none), then takes appends."""
        if self.file is not None:
            self.file.close()
            self.file = None
        if not self.columns:
            self.path.unlink(missing_ok=True)
            return

        def write(binary):
            text = io.TextIOWrapper(binary, encoding="utf-8", newline="")
            writer = self._writer(text)
            writer.writeheader()
            writer.writerows({k: "" if v is None else v for k, v in r.items()} for r in rows)
            text.flush()
            text.detach()  # write_atomically closes the file itself
        write_atomically(self.path, write)
        self.file = open(self.path, "a", encoding="utf-8", newline="")
