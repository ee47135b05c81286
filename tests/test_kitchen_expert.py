"""envs/experts/kitchen.py: the task sets and orders it draws, the plans it added to the four of the first expert
(microwave, kettle, hinge cabinet, each run alone at the default observation noise), the scores `main` prints and
the attrs the recording writes. About 15 s of simulation in all."""
import itertools

import h5py
import numpy as np
import pytest

from envs import kitchen
from envs.experts import kitchen as expert


def test_task_sets_hold_d4rls_sets_first_and_every_four_of_seven_but_those_with_three_long_ones():
    assert kitchen.NOISE_RATIO == 0.1 and set(expert.PLANNED) == set(kitchen.SUBTASKS)
    assert expert.TASK_SETS[0] == ("microwave", "kettle", "light switch", "slide cabinet")  # kitchen-complete, -partial
    assert expert.TASK_SETS[1] == ("microwave", "kettle", "bottom burner", "light switch")  # kitchen-mixed
    fit = {frozenset(s) for s in itertools.combinations(kitchen.SUBTASKS, 4) if not expert.LONG <= set(s)}
    assert {frozenset(s) for s in expert.TASK_SETS} == fit and len(expert.TASK_SETS) == len(fit) == 35 - 4


def test_draw_order_covers_every_set_in_31_seeds_with_four_distinct_subtasks_in_varied_orders():
    orders = [expert.draw_order(seed)[0] for seed in range(124)]
    assert all(len(set(order)) == 4 for order in orders)
    assert [frozenset(order) for order in orders[:31]] == [frozenset(s) for s in expert.TASK_SETS]
    assert all(frozenset(orders[s]) == frozenset(orders[s % 31]) for s in range(124))
    assert len({orders[s] for s in range(0, 124, 31)}) > 1  # one set, several orders
    assert all(order.index(first) < order.index(then) for order in orders for first, then in expert.BEFORE
               if {first, then} <= set(order))
    hinge_last = [expert.draw_order(s)[0] for s in range(3100) if {"hinge cabinet", "slide cabinet", "top burner"}
                  <= set(expert.TASK_SETS[s % 31])]  # 4 sets, each in the 8 orders with the hinge cabinet after both
    assert len(set(hinge_last)) == 32
    assert orders == [expert.draw_order(seed)[0] for seed in range(124)]  # drawn from the seed alone


def run_alone(task, seed, steps=120):
    """The expert's plan of one subtask from reset(seed), at the default noise, until it has run."""
    env = kitchen.KitchenPoseEnv()
    env.reset(seed=seed)
    plan = expert.Expert(np.random.default_rng(seed), [task])
    for k in range(steps):
        env.step(plan.act(env))
        if plan.done:
            return env, k + 1
    return env, steps


def test_microwave_plan_opens_the_door_and_leaves_it_open():
    env, steps = run_alone("microwave", 7)
    goal = env.kitchen.goal["microwave"][0]
    assert env.completed == ["microwave"] and steps < 80
    assert abs(env.data.joint("microwave").qpos[0] - goal) < 0.3  # still open when the hand has let go


def test_kettle_plan_sets_the_kettle_down_upright_on_the_top_left_burner():
    env, steps = run_alone("kettle", 7)
    goal = env.kitchen.goal["kettle"]
    pose = env.data.joint("kettle").qpos
    assert env.completed == ["kettle"] and steps < 80
    assert np.linalg.norm(pose[:2] - goal[:2]) < 0.12 and abs(pose[2] - goal[2]) < 0.01  # on the stove
    assert abs(pose[3]) > 0.98  # upright: w of its quaternion


def test_hinge_cabinet_plan_opens_the_right_door_past_what_the_subtask_needs():
    env, steps = run_alone("hinge cabinet", 7)
    goal = env.kitchen.goal["hinge cabinet"]  # (left door, right door)
    doors = env.data.joint("left_hinge_cabinet").qpos[0], env.data.joint("right_hinge_cabinet").qpos[0]
    assert env.completed == ["hinge cabinet"] and steps < 100
    assert np.linalg.norm(np.subtract(doors, goal)) < 0.3 and doors[1] > 1.2


def test_recording_writes_each_episodes_task_set_order_and_completions(tmp_path):
    records = [expert.expert_episode(seed, max_steps=1) for seed in (0, 1, 2)]
    expert.generate(tmp_path / "demos.hdf5", seed=0, records=records)
    with h5py.File(tmp_path / "demos.hdf5", "r") as h5:
        assert [str(s) for s in h5.attrs["task_sets"]] == [", ".join(s) for s in expert.TASK_SETS]
        for e, (*_, completed, order) in enumerate(records):
            attrs = h5[f"episode_{e}"].attrs
            assert list(attrs["order"]) == list(order) == list(expert.draw_order(e)[0])
            assert set(expert.TASK_SETS[attrs["task_set"]]) == set(order) and attrs["seed"] == e
            assert list(attrs["completed"]) == (completed or [""])


def test_report_scores_own_subtasks_per_subtask_rates_and_p_n():
    order = ("microwave", "kettle", "light switch", "slide cabinet")
    records = [(None, None, None, list(order), order),  # all four
               (None, None, None, ["kettle", "light switch", "top burner"], order),  # two of its own, one other
               (None, None, None, [], order)]
    summary, per_subtask = expert.report(records, "test")
    assert "3 episodes, 33.3% complete all four" in summary and "p1 0.67 p2 0.67 p3 0.67 p4 0.33" in summary
    assert "microwave 33% of 3" in per_subtask and "kettle 67% of 3" in per_subtask
    assert "top burner" not in per_subtask  # scored only where it was asked for
    with pytest.raises(ValueError, match="no plan for 'oven door'"):
        expert.Expert(np.random.default_rng(0), ["oven door"]).plan(None, "oven door")
