"""Scripted experts for Robomimic Transport and Tool Hang, and the offline generator of their demonstrations.

    python -m envs.experts.robomimic --task transport|toolhang [--episodes 20] [--seed 0] [--out FILE] [--cameras]

The robomimic human datasets cannot be downloaded here, so the experts of envs/experts/robomimic_scripts.py (its
docstring says how they work and what they measure) read the privileged simulator state and drive the arms through
waypoints with the environment's own operational-space controller; this file runs them and records.

Demonstrations follow robomimic: at each step the observation before the step, the action, reward, done (1 at
success) and the flattened MuJoCo state, per episode the scene's MJCF XML (`model_file`, which robomimic's
playback loads); an episode ends 10 steps after the task first succeeds, or at 700 steps. Episode e starts
from RobomimicEnv.reset(seed + e); a Transport episode draws a small style from its seed (the lift height, where
the lid goes down, the handover height), so demonstrations of one scene differ (the Tool Hang script draws
nothing: its scenes differ already). Written atomically in robomimic's hdf5 layout (with its 90/10 train/valid
masks), with only the successful episodes unless --keep-failures.

Exports: SCRIPTS, expert_episode, generate, record_default, Args, main.
"""
import dataclasses
import time

import numpy as np

from envs.robomimic import ROBOSUITE, RobomimicEnv, camera_keys, env_args, state_keys, write_hdf5
from envs.experts.robomimic_pick import can_script, lift_script
from envs.experts.robomimic_scripts import toolhang_script, transport_script

SCRIPTS = {"lift": lift_script, "can": can_script, "transport": transport_script, "toolhang": toolhang_script}
# the default recording's episodes; Tool Hang's 100: on 20 (17 successes then) no policy succeeded up to 2,160 steps,
# and 50 against 100 at one budget is results/toolhang_demos.json (the paper's policies learn from 200 human ones)
EPISODES = {"lift": 100, "can": 100, "transport": 20, "toolhang": 100}


def expert_episode(task, seed, cameras=False, max_steps=None, env=None):
    """One expert episode from RobomimicEnv.reset(seed), at most max_steps (default: the task's horizon): a dict
    in the layout write_hdf5 takes, and whether it succeeded."""
    max_steps = max_steps or ROBOSUITE[task]["horizon"]
    env = env or RobomimicEnv(task, cameras=cameras)
    obs = env.reset(seed=seed)
    model_file = env.model_xml()
    arms, scripts = SCRIPTS[task](env, np.random.default_rng(seed))
    keys = state_keys(task) + (camera_keys(task) if cameras else [])
    record = {"obs": [], "next_obs": [], "actions": [], "rewards": [], "dones": [], "states": []}
    first_success = None
    for step in range(max_steps):
        action = []
        for arm, script in zip(arms, scripts):
            try:
                action.append(next(script))
            except StopIteration:
                action.append(arm.stay())
        state = env.sim_state()
        action = np.clip(np.concatenate(action), -1, 1)
        next_obs, reward, success, _ = env.step(action)
        for name, value in (("obs", obs), ("next_obs", next_obs)):
            record[name].append({k: value[k] for k in keys})
        record["actions"].append(action), record["rewards"].append(reward)
        record["dones"].append(int(success)), record["states"].append(state)
        obs = next_obs
        if success and first_success is None:
            first_success = step
        if first_success is not None and step >= first_success + 10:
            break
    demo = {name: {k: np.stack([o[k] for o in record[name]]) for k in keys} for name in ("obs", "next_obs")}
    demo.update({k: np.array(record[k]) for k in ("actions", "rewards", "dones", "states")})
    demo["attrs"] = {"seed": seed, "success": int(first_success is not None), "model_file": model_file}
    return demo, first_success is not None


def generate(task, path, episodes=None, seed=0, cameras=False, keep_failures=False, progress=True):
    """Run the expert on episodes seed .. seed + episodes - 1, write the successful ones (all with keep_failures)
    atomically to path in robomimic's layout; returns the success of each episode."""
    from tqdm import tqdm

    episodes = episodes or EPISODES[task]
    env = RobomimicEnv(task, cameras=cameras)
    demos, successes = [], []
    for e in tqdm(range(episodes), desc=f"{task} expert -> {path}", unit="episode", disable=not progress):
        demo, success = expert_episode(task, seed + e, cameras, env=env)
        successes.append(success)
        if success or keep_failures:
            demos.append(demo)
    if not demos:
        raise RuntimeError(f"the {task} expert succeeded in none of {episodes} episodes; nothing written to {path}")
    attrs = {"expert_episodes": episodes, "expert_successes": int(sum(successes)), "expert_seed": seed}
    write_hdf5(path, demos, env_args(task, cameras), attrs)
    return np.array(successes)


def record_default(task, options):
    """The Task's hook: record the default demonstrations at options.data on first use."""
    generate(task, options.data, cameras=options.obs == "image")


@dataclasses.dataclass
class Args:
    task: str = "transport"
    """transport or toolhang"""
    episodes: int | None = None
    """episodes to run (default: 100 on lift, can and toolhang, 20 on transport)"""
    seed: int = 0
    """seed of the first episode (episode e starts from RobomimicEnv.reset(seed + e))"""
    out: str = ""
    """dataset file; default data/<task>_expert.hdf5"""
    cameras: bool = False
    """record robomimic's camera images too (offscreen rendering)"""
    keep_failures: bool = False
    """write the failed episodes too"""


def main(argv=None):
    import cli
    from envs.robomimic import default_data

    args = cli.parse(Args, argv, description=__doc__)
    if args.task not in ROBOSUITE:
        raise SystemExit(f"--task must be one of {', '.join(ROBOSUITE)}, got {args.task!r}")
    out = args.out or default_data(args.task)
    start = time.time()
    success = generate(args.task, out, args.episodes, args.seed, args.cameras, args.keep_failures)
    print(f"{args.task}: {len(success)} episodes in {time.time() - start:.0f} s, expert success "
          f"{100 * success.mean():.1f}% ({int(success.sum())}/{len(success)}); written {out}")


if __name__ == "__main__":
    main()
