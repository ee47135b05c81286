"""Run control, kept out of the paper's steps: torch's threads, the processes under torchrun (DDP), a stop on
Ctrl-C or SIGTERM, the progress bar, the training curves' and the checkpoint's cadence of the training loop, and
what --resume may change. train.py and eval.py import it; it imports nothing of the project (train.py hands it the
curves, curves.Curves).

    loop = TrainingLoop(first, last, save, ...)        # train.py's loop, one call of loop.done per step
    with loop:
        while ...:
            ... one step of Algorithm 1 ...
            if loop.done(step, parts):                # bar, curves, stop request, checkpoint when due
                break
    loop.finish(argv)                                 # the stop's resume command (exit 130) or the summary

Exports: TORCH_THREADS, set_threads, start_processes, end_processes, agreed_stop, StopRequest, TrainingLoop,
RESUMABLE, FIRST_CHECKPOINT, resumed_values.
"""
import os
import shlex
import signal
import sys
import time

import torch
from tqdm import tqdm

TORCH_THREADS = torch.get_num_threads()  # torch's default, one per core
# the options that may change on --resume
RESUMABLE = ("resume", "max_steps", "threads", "checkpoint_every", "log_every", "device")
FIRST_CHECKPOINT = 50  # steps: a short or interrupted first run still leaves a checkpoint


def set_threads(requested, processes=1):
    """torch's CPU threads: `requested`, or by default torch's (one per core) when the machine is idle and one
    when other work keeps its cores busy (load average above half a core), or under torchrun. Several threads
    compete with that work and slow every step."""
    if requested is None:
        try:
            busy = os.getloadavg()[0] > 0.5
        except (AttributeError, OSError):  # no load average (Windows): assume other work
            busy = True
        requested = 1 if busy or processes > 1 else TORCH_THREADS
    torch.set_num_threads(requested)
    return requested


def start_processes(device):
    """(rank, world size, device): (0, 1, device) for `python train.py`; under torchrun (which sets RANK) the
    process group (gloo on CPU, nccl on GPU) is started, for one process too (so that a 1-GPU torchrun runs
    DDP over nccl), and each process takes its GPU."""
    if "RANK" not in os.environ:
        return 0, 1, torch.device(device)
    world = int(os.environ["WORLD_SIZE"])
    rank = int(os.environ["RANK"])
    if device == "cuda":
        device = f"cuda:{int(os.environ.get('LOCAL_RANK', rank))}"
        torch.cuda.set_device(device)
    torch.distributed.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    return rank, world, torch.device(device)


def end_processes():
    if torch.distributed.is_initialized():
        torch.distributed.barrier()  # no process tears the group down while another still talks to it
        torch.distributed.destroy_process_group()


def agreed_stop(name, world, device):
    """The signal's name once any process got one (all processes stop at the same step), else None."""
    if world == 1:
        return name
    flag = torch.tensor([0.0 if name is None else 1.0], device=device)
    torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
    return (name or "a signal to another process") if flag.item() else None


class StopRequest:
    """SIGINT (Ctrl-C) or SIGTERM asks the training loop to stop after its current step, with a checkpoint;
    a second one stops it at once."""

    def __enter__(self):
        self.name = None
        self.previous = {s: signal.signal(s, self.handle) for s in (signal.SIGINT, signal.SIGTERM)}
        return self

    def handle(self, signum, frame):
        if self.name is not None:
            raise KeyboardInterrupt
        self.name = signal.Signals(signum).name

    def __exit__(self, *exc):
        for s, handler in self.previous.items():
            signal.signal(s, handler)


class TrainingLoop:
    """What happens around each training step: the progress bar (rank 0's), a row of the training curves (rank 0's)
    when `curves` (curves.Curves, or None) has one due, a stop request agreed by every process, the checkpoint every
    `checkpoint_every` steps, at FIRST_CHECKPOINT, at the last step and at a stop. `learning_rate()` gives the rate
    the next step will use (the optimiser's), for the curves, and `diagnostics(step)` more of a row's columns
    ({name: float}: what a recipe moves, the flow map's jump gap), not shown on the bar. `on_step(step)`, if given, is called after each step
    before the stop request is read: a test's hook (it may send the process a signal at a known step)."""

    def __init__(self, first, last, save, checkpoint_every, desc, rank=0, world=1, device="cpu", on_step=None,
                 curves=None, learning_rate=None, diagnostics=None):
        self.first, self.last, self.save, self.every = first, last, save, checkpoint_every
        self.rank, self.world, self.device, self.on_step = rank, world, device, on_step
        self.desc, self.stopped, self.step = desc, None, first
        self.curves, self.learning_rate = curves if rank == 0 else None, learning_rate
        self.diagnostics = diagnostics

    def __enter__(self):
        self.request = StopRequest().__enter__()
        self.bar = tqdm(total=self.last, initial=self.first, desc=self.desc, unit="step", dynamic_ncols=True,
                        disable=self.rank != 0)
        self.start = time.time()
        if self.curves is not None:
            self.curves.open(self.first)
        self.lr = self.learning_rate() if self.learning_rate else None  # the rate of step first + 1
        return self

    def done(self, step, parts):
        """After step `step` (counted from 1): True when the loop ends here (the last step, or a stop)."""
        self.step = step
        self.bar.set_postfix({k: f"{v.item():.4f}" for k, v in parts.items()}, refresh=False)
        lr, self.lr = self.lr, self.learning_rate() if self.learning_rate else None  # this step's, the next one's
        if self.curves is not None and self.curves.due(step, self.last):  # before the checkpoint: its rows are kept
            self.curves.log(step, lr, {**parts, **(self.diagnostics(step) if self.diagnostics else {})})
        if step < self.last:
            self.bar.update()
        else:  # close() draws the last line: once, not twice
            self.bar.n = step
        if self.on_step is not None:
            self.on_step(step)
        self.stopped = agreed_stop(self.request.name, self.world, self.device)
        if self.rank == 0 and (step % self.every == 0 or step in (FIRST_CHECKPOINT, self.last) or self.stopped):
            self.save(step)
        return step == self.last or self.stopped is not None

    def __exit__(self, *exc):
        self.bar.close()
        if self.curves is not None:
            self.curves.close()
        self.request.__exit__(*exc)

    def finish(self, argv, path):
        """End the processes; after a stop print the command that resumes the run and exit with 130."""
        end_processes()
        if self.stopped:
            if self.rank == 0:
                again = shlex.join(["python", "train.py", *[a for a in argv if a != "--resume"], "--resume"])
                print(f"stopped by {self.stopped} at step {self.step} of {self.last}; checkpoint {path}\n"
                      f"resume with: {again}", file=sys.stderr)
            raise SystemExit(130)
        if self.rank == 0:
            done = f"steps {self.first + 1} to {self.step}" if self.first else f"{self.step} steps"
            print(f"{done} in {time.time() - self.start:.0f} s; checkpoint {path}")


def resumed_values(now, stored, given, path):
    """--resume: the options {name: value} of the resumed run. Every option not given again takes the checkpoint's
    value (`stored`); a given one that differs from it is refused by name, except those of RESUMABLE."""
    changed = [k for k in sorted(given) if k not in RESUMABLE and now[k] != stored[k]]
    if changed:
        raise ValueError(f"{path} was written with other values of {', '.join(changed)}; resume with the same "
                         "options, or leave them out to keep the run's")
    return {k: now[k] if k in given or k == "resume" else stored[k] for k in now}
