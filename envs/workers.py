"""Evaluation episodes whose simulators run in worker processes while the caller keeps the policy: the rollout
loop of the closed-loop tasks (envs/robomimic.py).

    results = rollouts(make_episode, seeds, policy, stack, action_horizon=Ta, horizon=H, keep=To, batch=10)

The episodes run `batch` at a time, in lock step and in seed order. Each round the caller stacks the live episodes'
last `keep` observation records in episode order (`stack(histories)` -> the policy's input), makes one batched
policy call, and sends each episode the first Ta actions of its row; an episode ends when its `advance` says so,
and `horizon` bounds the rounds (ceil(horizon / Ta)). The policy calls, their batch composition and their row
order are those of the serial loop whatever the number of workers, so a policy that draws its prior samples from
one generator gives the same per-episode results with workers as without.

An episode is made by `make_episode()`, which must pickle (a class at a module's top level, or a functools.partial
of one), in the process that runs it:
    reset(seed) -> the first observation record
    advance(actions (Ta, D)) -> (a record per step executed, whether the episode finished)
    result() -> what the caller gets back for the episode (picklable)
    close()

RMFP_EVAL_WORKERS=N (an environment variable, read at each call when `workers` is None; default 0) runs the
simulators in N processes, each holding every N-th episode of a batch (at most one process per episode of a
batch); 0 or 1 runs them in this process, the same code path without processes. A worker runs on one thread
(OMP, MKL and OpenBLAS variables set to 1 at its start, torch.set_num_threads(1)) and ignores Ctrl-C: the caller
ends its workers on any exception, a KeyboardInterrupt included, and re-raises a worker's exception as a
WorkerError with the worker's traceback text; a caller killed outright leaves its workers to end at their next
message, when they find its end of the pipe closed (within a chunk's steps). The simulators of a round run in
parallel; the policy call between rounds runs alone, in the caller.

Workers are started with 'spawn', a fresh interpreter each: forking a caller whose torch has started its thread
pools (or CUDA, with eval.py --device cuda), whose tqdm runs a monitor thread, or whose MuJoCo holds a GL context
can deadlock or crash the child. Spawn costs each worker its imports and its first scene once per call (a few
seconds: torch, robosuite, the caller's main script, which spawn imports again; a Tool Hang episode costs 17-40 s),
works alike on Linux and macOS, and needs what spawn always needs: a script that starts the loop only under
`if __name__ == "__main__":` (eval.py and the benchmarks do).

Exports: VARIABLE, WorkerError, workers_from_environment, Simulators, rollouts.
"""
import contextlib
import multiprocessing
import os
import pickle
import signal
import sys
import traceback

import numpy as np

VARIABLE = "RMFP_EVAL_WORKERS"
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


class WorkerError(RuntimeError):
    """A worker process's exception (its traceback text in the message), or its end before it replied."""


def workers_from_environment():
    """The number of worker processes RMFP_EVAL_WORKERS asks for (unset or empty: 0)."""
    text = os.environ.get(VARIABLE, "").strip()
    if not text:
        return 0
    if not text.isdigit():
        raise ValueError(f"{VARIABLE} must be a whole number >= 0 (evaluation worker processes; 0: the simulators "
                         f"in this process), got {text!r}")
    return int(text)


class Simulators:
    """The episodes of one worker and the requests it serves; the same in a worker process and in the caller.
    A request is (kind, payload): ("reset", seeds) -> their first records; ("advance", [(slot, actions)]) ->
    [(the last `keep` records, steps executed, finished)]; ("results", None) -> every episode's result, the
    episodes then closed."""

    def __init__(self, make_episode, keep):
        self.make_episode, self.keep, self.episodes = make_episode, keep, []

    def handle(self, request):
        kind, payload = request
        if kind == "reset":
            self.close()
            self.episodes = [self.make_episode() for _ in payload]  # all made, then all reset, as the serial loop did
            return [episode.reset(seed) for episode, seed in zip(self.episodes, payload)]
        if kind == "advance":
            replies = []
            for slot, actions in payload:
                records, finished = self.episodes[slot].advance(actions)
                replies.append((records[-self.keep:], len(records), bool(finished)))
            return replies
        if kind == "results":
            results = [episode.result() for episode in self.episodes]
            self.close()
            return results
        raise ValueError(f"unknown request {kind!r}")

    def close(self):
        episodes, self.episodes = self.episodes, []
        for episode in episodes:
            episode.close()


def _serve(connection, pickled_episode, keep):
    """A worker process's loop: requests in, ("ok", reply) or ("error", traceback text) out, until None or the
    caller's end of the pipe closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole process group; the caller ends us
    simulators = None
    try:
        simulators = Simulators(pickle.loads(pickled_episode), keep)
        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(1)
        while True:
            try:
                request = connection.recv()
            except EOFError:
                return
            if request is None:
                return
            connection.send(("ok", simulators.handle(request)))
    except BaseException:
        with contextlib.suppress(OSError):
            connection.send(("error", traceback.format_exc()))
    finally:
        with contextlib.suppress(BaseException):
            if simulators is not None:
                simulators.close()


class _InProcess:
    """Simulators in the caller, behind the interface of a worker process."""

    def __init__(self, make_episode, keep):
        self.simulators, self.reply = Simulators(make_episode, keep), None

    def send(self, request):
        self.reply = self.simulators.handle(request)

    def receive(self):
        return self.reply

    def stop(self, now):
        self.simulators.close()


class _Process:
    """Simulators in a worker process, spoken to over a pipe."""

    def __init__(self, context, index, pickled_episode, keep):
        self.index = index
        self.connection, theirs = context.Pipe()
        self.process = context.Process(target=_serve, args=(theirs, pickled_episode, keep), daemon=True,
                                       name=f"rmfp-eval-worker-{index}")
        self.process.start()
        theirs.close()  # so that a worker's end shows here as EOF

    def send(self, request):
        try:
            self.connection.send(request)
        except OSError:
            raise self._ended() from None

    def receive(self):
        try:
            status, value = self.connection.recv()
        except (EOFError, OSError):
            raise self._ended() from None
        if status == "error":
            raise WorkerError(f"evaluation worker {self.index} (pid {self.process.pid}) failed:\n{value}")
        return value

    def _ended(self):
        self.process.join(5)
        return WorkerError(f"evaluation worker {self.index} (pid {self.process.pid}) ended with exit code "
                           f"{self.process.exitcode} before it replied")

    def stop(self, now):
        if not now:
            with contextlib.suppress(OSError):
                self.connection.send(None)
            self.process.join(10)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(5)
        if self.process.is_alive():
            self.process.kill()
            self.process.join()
        self.connection.close()


@contextlib.contextmanager
def _one_thread_each():
    """The thread variables at 1 while workers start (a spawned child copies the environment)."""
    saved = {name: os.environ.get(name) for name in THREAD_VARIABLES}
    os.environ.update(dict.fromkeys(THREAD_VARIABLES, "1"))
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def _exchange(simulators, kind, payloads):
    """Every simulator's reply to its request; the requests all go out before the first reply is read."""
    for simulator, payload in zip(simulators, payloads):
        simulator.send((kind, payload))
    return [simulator.receive() for simulator in simulators]


def _batch(simulators, seeds, policy, stack, action_horizon, horizon, keep, bar):
    """The results of one batch of episodes run in lock step, in the order of seeds."""
    count = len(simulators)
    owner = [(j % count, j // count) for j in range(len(seeds))]  # episode -> (its simulator, its slot there)
    first = _exchange(simulators, "reset", [seeds[w::count] for w in range(count)])
    history = [[first[w][slot]] * keep for w, slot in owner]
    steps, live = [0] * len(seeds), list(range(len(seeds)))
    for _ in range(0, horizon, action_horizon):
        chunk = np.asarray(policy(stack([history[j] for j in live])))  # (B, Tp, D), rows in episode order
        requests = [[] for _ in simulators]
        for row, j in enumerate(live):
            requests[owner[j][0]].append((owner[j][1], chunk[row, :action_horizon]))
        replies = [iter(reply) for reply in _exchange(simulators, "advance", requests)]
        for j in list(live):
            records, executed, finished = next(replies[owner[j][0]])
            history[j] = (history[j] + records)[-keep:]
            steps[j] += executed
            bar.update(executed)
            if finished:
                live.remove(j)
                bar.update(horizon - steps[j])
        if not live:
            break
    results = _exchange(simulators, "results", [None] * count)
    return [results[w][slot] for w, slot in owner]


def rollouts(make_episode, seeds, policy, stack, action_horizon, horizon, keep, batch, workers=None,
             desc="rollouts"):
    """Every episode's result, in the order of seeds (see the module's docstring). workers: the number of worker
    processes (None: RMFP_EVAL_WORKERS; 0 or 1: in this process)."""
    from tqdm import tqdm

    seeds = list(seeds)
    workers = workers_from_environment() if workers is None else workers
    if workers < 0 or batch < 1:
        raise ValueError(f"workers must be >= 0 and batch >= 1, got {workers} and {batch}")
    processes = min(workers, batch, len(seeds))
    simulators, results, failed = [], [], True
    bar = tqdm(total=len(seeds) * horizon, desc=desc, unit="step", leave=False)
    try:
        if processes <= 1:
            simulators.append(_InProcess(make_episode, keep))
        else:
            try:
                pickled = pickle.dumps(make_episode)
            except (pickle.PicklingError, AttributeError, TypeError) as error:
                raise TypeError(f"make_episode must pickle to run in worker processes (a class or function at a "
                                f"module's top level, or a functools.partial of one): {error}") from error
            context = multiprocessing.get_context("spawn")
            with _one_thread_each():
                for index in range(processes):
                    simulators.append(_Process(context, index, pickled, keep))
        for first in range(0, len(seeds), batch):
            results += _batch(simulators, seeds[first:first + batch], policy, stack, action_horizon, horizon, keep,
                              bar)
        failed = False
    finally:
        for simulator in simulators:
            simulator.stop(now=failed)
        bar.close()
    return results
