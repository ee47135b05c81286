"""envs/workers.py: episodes in worker processes, the policy batched in the caller. With workers the per-episode
results and every policy call (its rows, in order) equal the serial loop's; a worker's exception, its death or a
Ctrl-C in the caller leave no worker behind; RMFP_EVAL_WORKERS is checked."""
import functools
import multiprocessing
import os

import numpy as np
import pytest
import torch

import envs
from envs import kitchen, robomimic, workers

TA, TP, KEEP = 3, 5, 2


class Walk:
    """A toy episode: a point that starts at its seed and moves by each action; it ends once its second coordinate
    passes a bound that depends on the seed, so that episodes end at different rounds. `fail`: raise (or, "exit",
    end the process) at the second advance of that seed."""

    def __init__(self, fail=None, seed_to_fail=None):
        self.fail, self.seed_to_fail = fail, seed_to_fail

    def reset(self, seed):
        self.seed, self.point, self.steps, self.advances = seed, np.array([seed / 10, 0.0]), 0, 0
        return self.point.copy()

    def advance(self, actions):
        self.advances += 1
        if self.seed == self.seed_to_fail and self.advances == 2:
            if self.fail == "exit":
                os._exit(3)
            raise ValueError(f"toy failure at seed {self.seed}")
        records = []
        for action in actions:
            self.point = self.point + action
            self.steps += 1
            records.append(self.point.copy())
            if self.point[1] > 1 + self.seed % 3:
                return records, True
        return records, False

    def result(self):
        return {"steps": self.steps, "point": self.point.tolist(),
                "process": (os.getpid(), torch.get_num_threads(), os.environ.get("OMP_NUM_THREADS"))}

    def close(self):
        pass


def recording_policy(calls, chunk=(TP, 2), interrupt_at=None):
    """A policy of chunks (B, Tp, D) = (B, *chunk) that depend on the observations and on draws from a torch
    generator, as eval.py's do; it keeps each call's input in `calls` and raises KeyboardInterrupt at call
    `interrupt_at`."""
    generator = torch.Generator().manual_seed(0)

    def policy(obs):
        calls.append(np.array(obs["state"] if isinstance(obs, dict) else obs))
        if len(calls) == interrupt_at:
            raise KeyboardInterrupt
        last = torch.as_tensor(calls[-1][:, -1, :chunk[1]], dtype=torch.float64)  # (B, D)
        noise = torch.rand(len(last), *chunk, generator=generator, dtype=torch.float64)  # (B, Tp, D)
        return (0.3 * noise + 0.05 * torch.tanh(last)[:, None, :]).numpy()
    return policy


def stack_points(history):
    return np.stack(history)  # (B, To, 2)


def walk(seeds, batch, n_workers, calls, **episode):
    """The toy episodes' results through rollouts, the policy's inputs appended to calls."""
    return workers.rollouts(functools.partial(Walk, **episode), seeds, recording_policy(calls), stack_points,
                            action_horizon=TA, horizon=30, keep=KEEP, batch=batch, workers=n_workers)


def episodes_only(results):
    return [{k: v for k, v in r.items() if k != "process"} for r in results]


def test_workers_give_the_serial_results_from_the_same_policy_calls():
    """Five episodes in batches of 3 and 2, over two workers (2 + 1 episodes, then 1 + 1): the same results and
    the same policy calls, row by row, as in this process; the episodes ran in two worker processes."""
    serial_calls, parallel_calls, environment = [], [], dict(os.environ)
    serial = walk(range(5), 3, 0, serial_calls)
    parallel = walk(range(5), 3, 2, parallel_calls)
    assert episodes_only(parallel) == episodes_only(serial)
    assert len({r["steps"] for r in serial}) > 1  # episodes ended at different rounds: live rows dropped out
    assert [c.shape[0] for c in parallel_calls] == [c.shape[0] for c in serial_calls]
    for mine, theirs in zip(parallel_calls, serial_calls, strict=True):
        np.testing.assert_array_equal(mine, theirs)
    assert {r["process"][0] for r in serial} == {os.getpid()}
    pids = [r["process"][0] for r in parallel]
    assert os.getpid() not in pids and len(set(pids)) == 2 and pids[0] == pids[2] == pids[3] != pids[1] == pids[4]
    assert {r["process"][1:] for r in parallel} == {(1, "1")}  # one thread in each worker
    assert dict(os.environ) == environment and multiprocessing.active_children() == []


def test_lift_evaluation_with_workers_equals_the_serial_loop(monkeypatch):
    """robomimic.evaluate on three short Lift episodes in one batch, serially and over RMFP_EVAL_WORKERS=2 (2 + 1
    episodes): the same scores, and the policy saw the same observation stacks in the same order."""
    options = envs.load("lift").options(episodes=3, horizon=16)
    serial_calls, parallel_calls = [], []
    serial = robomimic.evaluate("lift", recording_policy(serial_calls, (robomimic.Tp, 7)), options, batch=3)
    monkeypatch.setenv(workers.VARIABLE, "2")
    parallel = robomimic.evaluate("lift", recording_policy(parallel_calls, (robomimic.Tp, 7)), options, batch=3)
    assert parallel == serial and serial["steps"] == [16, 16, 16]
    assert len(serial_calls) == 2 and serial_calls[0].shape == (3, robomimic.To, 19)
    for mine, theirs in zip(parallel_calls, serial_calls, strict=True):
        np.testing.assert_array_equal(mine, theirs)
    assert not np.array_equal(serial_calls[1][0], serial_calls[1][1])  # the rows are distinct episodes
    assert multiprocessing.active_children() == []


def test_kitchen_evaluation_with_workers_equals_the_serial_loop(monkeypatch):
    """kitchen.evaluate on three short episodes (two chunks), serially and over RMFP_EVAL_WORKERS=2 (2 + 1
    episodes): the same scores, and the policy saw the same observation stacks (the seeds' noisy measurements of
    the arm the poses moved) in the same order."""
    options = envs.load("kitchen").options(episodes=3, horizon=2 * kitchen.Ta)
    serial_calls, parallel_calls = [], []
    serial = kitchen.evaluate(recording_policy(serial_calls, (kitchen.Tp, 9)), options)
    started, start = [], workers._Process.__init__
    monkeypatch.setattr(workers._Process, "__init__", lambda self, *a: started.append(a[1]) or start(self, *a))
    monkeypatch.setenv(workers.VARIABLE, "2")
    parallel = kitchen.evaluate(recording_policy(parallel_calls, (kitchen.Tp, 9)), options)
    assert started == [0, 1]  # the simulators ran in two worker processes
    assert parallel == serial and serial["per_episode"] == [0, 0, 0]
    assert len(serial_calls) == 2 and serial_calls[0].shape == (3, kitchen.To, 30)
    for mine, theirs in zip(parallel_calls, serial_calls, strict=True):
        np.testing.assert_array_equal(mine, theirs)
    assert not np.array_equal(serial_calls[0][0, -1], serial_calls[0][1, -1])  # each seed its own noise
    assert np.abs(serial_calls[1][0, -1, :7] - serial_calls[0][0, -1, :7]).max() > 0.02  # the poses moved the arm
    assert multiprocessing.active_children() == []


def test_a_workers_exception_reaches_the_caller_with_its_traceback_and_no_worker_is_left():
    with pytest.raises(workers.WorkerError, match=r"(?s)worker 1 .*failed.*in advance.*ValueError: toy failure at "
                                                  r"seed 3"):
        walk(range(4), 4, 2, [], seed_to_fail=3)
    assert multiprocessing.active_children() == []
    with pytest.raises(ValueError, match="toy failure at seed 3"):  # in this process: the exception itself
        walk(range(4), 4, 0, [], seed_to_fail=3)


def test_a_worker_that_dies_is_named_and_the_others_are_ended():
    with pytest.raises(workers.WorkerError, match="worker 0 .*ended with exit code 3"):
        walk(range(4), 4, 2, [], fail="exit", seed_to_fail=2)
    assert multiprocessing.active_children() == []


def test_a_keyboard_interrupt_in_the_caller_ends_the_workers():
    with pytest.raises(KeyboardInterrupt):
        workers.rollouts(functools.partial(Walk), range(4), recording_policy([], interrupt_at=2), stack_points,
                         TA, 30, KEEP, 4, 2)
    assert multiprocessing.active_children() == []


def test_an_episode_factory_that_does_not_pickle_is_refused_before_any_worker_starts():
    with pytest.raises(TypeError, match="make_episode must pickle"):
        workers.rollouts(lambda: Walk(), range(2), recording_policy([]), stack_points, TA, 30, KEEP, 2, 2)
    assert multiprocessing.active_children() == []


def test_rmfp_eval_workers_is_read_and_a_bad_value_is_named(monkeypatch):
    monkeypatch.delenv(workers.VARIABLE, raising=False)
    assert workers.workers_from_environment() == 0
    for text, count in (("", 0), (" 3 ", 3), ("0", 0)):
        monkeypatch.setenv(workers.VARIABLE, text)
        assert workers.workers_from_environment() == count
    for text in ("two", "-1", "1.5"):
        monkeypatch.setenv(workers.VARIABLE, text)
        with pytest.raises(ValueError, match=f"RMFP_EVAL_WORKERS must be a whole number >= 0.*{text!r}"):
            walk(range(2), 2, None, [])
    assert multiprocessing.active_children() == []
