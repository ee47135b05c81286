"""Where Tool Hang policies fail: a few evaluation episodes of trained runs, followed stage by stage, beside the expert
on the same scenes.

    python -m benchmarks.toolhang_failures --runs runs/toolhang_budget/rmfp-v-e24-seed0 [more runs]
        [--nfe 1 10] [--episodes 5] [--results results]

Each run's checkpoint (EMA weights, as eval.py) is rolled out on episodes from seeds 100000 + i (700 steps, the
prior's draws seeded by 0, as eval.py's), and the scripted expert (envs/experts/robomimic_scripts.py) on the same
seeds. After every step the scene is probed with robosuite's own tests and geometry (ToolHang._check_frame_assembled
and _check_tool_on_frame, whose parts are read separately here):
- the stages, in the order the task needs them: frame grasped (robosuite's grasp test on the frame), frame lifted
  (its body 3 cm over where it lay), frame tip at the base (the tip site within robosuite's 5 cm of the stand's
  base), frame in stand (robosuite's whole test: also upright base and the rod between the walls), tool grasped,
  tool ring on hook (robosuite's parts (3) and (5): the ring's centre within its inner radius less half the bar's
  thickness of the hook's line, and 5% to 100% of the way along the hook), success (robosuite's check: the frame in
  the stand and the tool hanging on it, untouched);
- the closest approaches over the episode (mm): the frame tip to the base, and the tool ring's centre to the
  hook's bar (the segment from the hang site to the frame's corner);
- the chunk timing: how far the commanded position (the first three action numbers, scaled by the controller's
  5 cm) jumps from one executed step to the next, between the last action of a chunk and the first of the next
  against the steps inside a chunk (the median of each, mm; a policy whose chunks do not join has a boundary jump
  much larger than its inner ones; the expert's actions, cut into chunks of Ta = 8, give the reference for both).
An episode's failure stage is the first it never reached. Prints a line per run, NFE and episode and the table;
writes results/toolhang_failures.json (benchmarks/results.py), the per-episode records in its "episodes".
"""
import dataclasses
import itertools
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent

import cli
from benchmarks import results as result_files
from benchmarks import runs as run_files
from benchmarks.robomimic_table import EXPERT_CODE
from envs import robomimic

STAGES = ("frame grasped", "frame lifted", "frame tip at base", "frame in stand", "tool grasped",
          "tool ring on hook", "success")
LIFT = 0.03  # m: the frame's body over where it lay at reset counts as lifted
TIP_TOLERANCE = 0.05  # m: robosuite's insertion tolerance in _check_frame_assembled
ACTION_SCALE_MM = 50.0  # OSC_POSE's output_max: an action of 1 is 5 cm of position


class Probe:
    """Per-step readings of a ToolHang scene (robosuite's environment `th`), with the frame's height at reset."""

    def __init__(self, th):
        self.th = th
        self.frame_z0 = float(th.sim.data.body_xpos[th.obj_body_id["frame"]][2])
        self.first = dict.fromkeys(STAGES)
        self.tip_mm, self.ring_mm, self.step = np.inf, np.inf, 0

    def __call__(self, success):
        th, data, site = self.th, self.th.sim.data, self.th.obj_site_id
        base = data.geom_xpos[th.obj_geom_id["stand_base"]]
        tip = data.site_xpos[site.get("frame_tip_site", site["frame_mount_site"])]
        tip_distance = float(np.linalg.norm(tip - base))
        hook_end = data.site_xpos[site["frame_hang_site"]]
        hook = data.site_xpos[site["frame_intersection_site"]] - hook_end
        length = np.linalg.norm(hook)
        hook = hook / length
        ring = data.site_xpos[site["tool_hole1_center"]] - hook_end
        along = float(ring @ hook) / length  # robosuite's normalised insertion along the hook
        line_distance = float(np.linalg.norm(ring - (ring @ hook) * hook))
        ring_distance = float(np.linalg.norm(ring - np.clip(ring @ hook, 0.0, length) * hook))  # to the bar
        ring_tolerance = th.tool_args["inner_radius_1"] - th.frame_args["frame_thickness"] / 2.0
        gripper = th.robots[0].gripper
        reached = {
            "frame grasped": th._check_grasp(gripper=gripper, object_geoms=th.frame),
            "frame lifted": data.body_xpos[th.obj_body_id["frame"]][2] > self.frame_z0 + LIFT,
            "frame tip at base": tip_distance < TIP_TOLERANCE,
            "frame in stand": th._check_frame_assembled(),
            "tool grasped": th._check_grasp(gripper=gripper, object_geoms=th.tool),
            "tool ring on hook": line_distance < ring_tolerance and 0.05 < along < 1.0,
            "success": bool(success)}
        self.step += 1
        for stage, now in reached.items():
            if now and self.first[stage] is None:
                self.first[stage] = self.step
        self.tip_mm = min(self.tip_mm, 1000 * tip_distance)
        self.ring_mm = min(self.ring_mm, 1000 * ring_distance)

    def result(self):
        failed = next((s for s in STAGES if self.first[s] is None), None)
        return {"first_step": dict(self.first), "failed_at": failed, "closest_tip_mm": self.tip_mm,
                "closest_ring_mm": self.ring_mm, "steps": self.step}


class ProbedEpisode(robomimic.Episode):
    """robomimic.Episode on Tool Hang with a Probe after each simulator step and the executed actions kept, chunk
    by chunk (for the joins)."""

    def __init__(self, horizon):
        super().__init__("toolhang", False, horizon)
        step = self.env.step

        def probed(action):
            out = step(action)
            self.probe(out[2])
            self.chunks[-1].append(np.asarray(action, float))
            return out
        self.env.step = probed

    def reset(self, seed):
        record = super().reset(seed)
        self.probe, self.chunks = Probe(self.env.env), []
        return record

    def advance(self, actions):
        self.chunks.append([])
        return super().advance(actions)

    def result(self):
        return {**super().result(), **self.probe.result(), **jumps(self.chunks)}


def jumps(chunks):
    """Median position jump (mm of command) between consecutive executed steps inside chunks and across joins."""
    inner = [np.linalg.norm(b[:3] - a[:3]) for c in chunks for a, b in itertools.pairwise(c)]
    joins = [np.linalg.norm(b[0][:3] - a[-1][:3]) for a, b in itertools.pairwise(chunks) if a and b]
    return {"inner_jump_mm": float(ACTION_SCALE_MM * np.median(inner)) if inner else None,
            "join_jump_mm": float(ACTION_SCALE_MM * np.median(joins)) if joins else None}


def expert_episode(seed, horizon):
    """The scripted expert on RobomimicEnv.reset(seed), probed as the policies are; it stops at success. Its jumps
    are read on its actions cut into chunks of Ta, as the policies execute theirs (it has no chunks: a reference for
    both)."""
    from envs.experts.robomimic import SCRIPTS

    env = robomimic.RobomimicEnv("toolhang")
    try:
        env.reset(seed=seed)
        probe, actions = Probe(env.env), []
        (arm,), (script,) = SCRIPTS["toolhang"](env, np.random.default_rng(seed))
        for _ in range(horizon):
            try:
                action = next(script)
            except StopIteration:
                action = arm.stay()
            actions.append(np.clip(action, -1, 1))
            _, _, success, _ = env.step(actions[-1])
            probe(success)
            if success:
                break
        chunks = [actions[k:k + robomimic.Ta] for k in range(0, len(actions), robomimic.Ta)]
        return {"success": bool(success), **probe.result(), **jumps(chunks)}
    finally:
        env.env.close()


def policy_episodes(run, nfe, episodes, horizon):
    """The probed episodes of a run's checkpoint at one NFE (eval.py's policy and seeding), and its label."""
    import functools

    import torch

    from checkpoint import find_checkpoint, load_checkpoint
    from envs.workers import rollouts
    from policy import PAPER_NAMES, policy_from_checkpoint

    checkpoint = load_checkpoint(find_checkpoint(run))
    if checkpoint["config"]["task"] != "toolhang":
        raise SystemExit(f"--runs: {run} is a {checkpoint['config']['task']} run, not toolhang")
    if checkpoint["config"]["obs"] != "state":
        raise SystemExit(f"--runs: {run} observes {checkpoint['config']['obs']!r}; this script probes state runs")
    policy = policy_from_checkpoint(checkpoint)
    generator = torch.Generator().manual_seed(0)
    results = rollouts(functools.partial(ProbedEpisode, horizon),
                       [robomimic.EVAL_SEED + i for i in range(episodes)],
                       lambda obs: policy(obs, nfe, generator), functools.partial(robomimic._stack, cams=[]),
                       action_horizon=robomimic.Ta, horizon=horizon, keep=robomimic.To, batch=episodes, workers=0,
                       desc=f"{pathlib.Path(run).name} NFE {nfe}")
    method = checkpoint["config"]["method"]
    return f"{PAPER_NAMES.get(method, method)} {checkpoint['step']} steps", results


def row(label, nfe, episodes):
    """A table row: the share (%) of episodes that reached each stage, the median closest approaches and jumps."""
    def median(key):
        values = [e[key] for e in episodes if e[key] is not None and np.isfinite(e[key])]
        return float(np.median(values)) if values else None
    return {"method": label if nfe is None else f"{label}, NFE {nfe}", "nfe": None, "at_nfe": nfe,
            **{key_of(s): float(100 * np.mean([e["first_step"][s] is not None for e in episodes])) for s in STAGES},
            "tip_mm": median("closest_tip_mm"), "ring_mm": median("closest_ring_mm"),
            "inner_jump_mm": median("inner_jump_mm"), "join_jump_mm": median("join_jump_mm")}


def key_of(stage):
    return run_files.key_of(stage)


def describe(label, nfe, seed, e):
    firsts = ", ".join(f"{s} {e['first_step'][s]}" for s in STAGES if e["first_step"][s] is not None)
    joins = (f"; jumps inner {e['inner_jump_mm']:.1f} / join {e['join_jump_mm']:.1f} mm"
             if e.get("join_jump_mm") is not None else "")
    return (f"{label:<22} {'NFE ' + str(nfe) if nfe else 'expert':<7} seed {seed}: failed at "
            f"{e['failed_at'] or '-'}; closest tip {e['closest_tip_mm']:.0f} mm, ring {e['closest_ring_mm']:.0f} mm; "
            f"first steps: {firsts or 'none'}{joins}")


@dataclasses.dataclass
class Args:
    runs: tuple[str, ...] = ()
    """run folders (or checkpoints) of Tool Hang state policies, at least one"""
    nfe: tuple[int, ...] = (1, 10)
    """network evaluations per chunk"""
    episodes: int = 5
    """episodes per run and NFE, from seed 100000"""
    horizon: int = 700
    """steps per episode (the protocol's 700); shorter for tests only"""
    results: str = run_files.DEFAULT_RESULTS
    """folder of the result file toolhang_failures.json (benchmarks/results.py)"""


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    args = cli.parse(Args, argv, description=__doc__)
    if not args.runs:
        raise SystemExit("--runs: give at least one Tool Hang run folder")
    if args.episodes < 1 or args.horizon < 1 or min(args.nfe) < 1:
        raise SystemExit("--episodes, --horizon and --nfe must be at least 1")
    seeds = [robomimic.EVAL_SEED + i for i in range(args.episodes)]
    rows, records = [], []
    with result_files.LoadSampler() as load:
        start = time.time()
        expert = [expert_episode(seed, args.horizon) for seed in seeds]
        for seed, e in zip(seeds, expert):
            print(describe("expert", None, seed, e), flush=True)
        rows.append(row("expert", None, expert))
        records.append({"method": "expert", "nfe": None, "episodes": expert})
        for run in args.runs:
            for nfe in args.nfe:
                label, episodes = policy_episodes(ROOT / run, nfe, args.episodes, args.horizon)
                for seed, e in zip(seeds, episodes):
                    print(describe(label, nfe, seed, e), flush=True)
                rows.append(row(label, nfe, episodes))
                records.append({"method": label, "nfe": nfe, "run": run_files._shown(ROOT / run),
                                "episodes": episodes})
    metrics = [*(result_files.Metric(key_of(s), f"{s} %", ".0f") for s in STAGES),
               result_files.Metric("tip_mm", "closest tip mm", ".0f"),
               result_files.Metric("ring_mm", "closest ring mm", ".0f"),
               result_files.Metric("inner_jump_mm", "jump in chunk mm", ".1f"),
               result_files.Metric("join_jump_mm", "jump at join mm", ".1f")]
    table = result_files.table({"metrics": [dataclasses.asdict(m) for m in metrics], "rows": rows})
    print(f"\nTool Hang, {args.episodes} episodes from seed {robomimic.EVAL_SEED} ({time.time() - start:.0f} s)\n"
          + table)
    path = result_files.record(
        "toolhang_failures", rows=rows, metrics=metrics, episodes=args.episodes,
        commands=[run_files.command_line("toolhang_failures", argv)], seeds=[0],
        budget="the runs' own (each row names its training steps); the expert row is the scripted expert on the "
               "same scenes, stopped at success",
        code=["envs/robomimic.py", *EXPERT_CODE, "benchmarks/toolhang_failures.py"],
        timing=load.summary(), results=run_files.results_folder(args.results),
        notes=[("A stage's % is the share of episodes that reached it at some step; closest tip: the frame tip's "
               "nearest approach to the stand's base (robosuite's tolerance 50 mm); closest ring: the tool ring's "
               "centre to the hook's bar; jumps: the median change of the commanded position between executed "
               "steps inside a chunk and across a chunk's join (the module docstring).")],
        extra={"episodes_probed": records})
    print(f"written: {path}")


if __name__ == "__main__":
    cli.run(main)
