"""Run a trained policy on the YAM arm in closed loop: python -m deploy.arm --ckpt PATH --can can0
[--nfe 1] [--hz 10] [--steps N] [--dry-run] [--sim], or --onnx policy.onnx, or --server tcp://HOST:PORT.

The policy is a checkpoint's (PyTorch), an exported graph (deploy/export.py, under onnxruntime) or a policy server's
(deploy/serve.py): with --server the next chunk is asked for --lead steps before the current one runs out, while the
arm goes on with the current one (deploy/client.py's AsyncChunks), so the arm does not wait on the network.
--blend blends each chunk into the previous one's continuation on the action manifold and --candidates K
executes the nearest of K prior draws (deploy/blending.py; with --ckpt or --onnx).

Every 1 / hz seconds: observe (the proprioception and the newest frame of each camera, resized to the
training size), and every Ta steps ask the policy for a chunk of Tp targets from the last To observations;
the step's target of the current chunk goes through the driver's safety layer (robot/yam.py) to the control
loop, which walks the arm toward it at no more than --max-velocity. A target the safety layer refuses (not
finite, beyond a joint limit) stops the run: the arm damps, then disables, and the reason is printed.
Ctrl-C does the same. --dry-run enables the arm and holds it where it is, and prints each target the
safety layer would pass instead of sending it. --sim runs on simulated motors (robot/sim.py) and fake cameras.
"""
import collections
import dataclasses
import json
import pathlib
import sys
import time

import numpy as np
import torch

import cli
from manifolds import manifold_from_repr
from policy import load_checkpoint, policy_from_checkpoint
from deploy.client import AsyncChunks, PolicyClient, ServerError
from robot.gravity import MujocoGravity
from robot.yam import ArmConfig, ArmHalted, UnsafeCommand, YAM


@dataclasses.dataclass
class Args:
    ckpt: str = ""
    """checkpoint of a policy trained with train.py --task yam"""
    onnx: str = ""
    """instead of --ckpt: a policy exported by deploy/export.py, run under onnxruntime"""
    server: str = ""
    """instead of --ckpt: a policy server's address (python -m deploy.serve), e.g. tcp://127.0.0.1:5555"""
    lead: int = 2
    """with --server: ask for the next chunk this many steps before the current one runs out"""
    server_timeout: float = 2.0
    """with --server: seconds to wait for a chunk before stopping the arm"""
    blend: bool = False
    """blend each chunk into the previous chunk's continuation on the action manifold (deploy/blending.py)"""
    candidates: int = 1
    """draw this many prior samples per chunk and execute the one nearest the previous continuation"""
    can: str = "can0"
    """SocketCAN interface of the arm"""
    nfe: int = 1
    """network evaluations per chunk"""
    hz: float = 10.0
    """control rate: one target per 1 / hz seconds (the recording rate)"""
    steps: int = 0
    """stop after this many steps (0: until Ctrl-C)"""
    dry_run: bool = False
    """hold the arm where it is and print the targets instead of sending them"""
    gravity_model: str = ""
    """MuJoCo XML of the arm for the gravity feed-forward (needs mujoco); empty: none"""
    front: str = "orbbec"
    """external camera: orbbec, realsense or uvc"""
    wrist: str = "realsense"
    """wrist camera: realsense, orbbec or uvc"""
    front_index: int = 0
    """OpenCV index of the front camera when it is uvc"""
    wrist_index: int = 1
    """OpenCV index of the wrist camera when it is uvc"""
    image_size: tuple[int, ...] = ()
    """height and width of the policy's frames (default: those the checkpoint's encoder was trained on)"""
    seed: int = 0
    """seed of the prior samples"""
    threads: int = 0
    """torch CPU threads (0: torch's default)"""
    sim: bool = False
    """simulated motors on python-can's virtual bus and fake cameras (their command timeout is --motor-timeout, or
    --reply-timeout if longer)"""
    sim_log: str = ""
    """with --sim: write every frame the simulated motors received to this JSON file at the end"""
    arm: ArmConfig = dataclasses.field(default_factory=lambda: ArmConfig(max_velocity=0.5))
    """the driver's settings (robot/config.py's ArmConfig), a flag per field: --rate-hz, --reply-timeout, ...; a
    policy's targets are walked to at 0.5 rad/s unless --max-velocity says otherwise"""


def policy_source(args):
    """(policy(obs, nfe, generator) -> chunk (1, Tp, D), its description: task, manifold, horizons, cameras) of
    --ckpt, --onnx or --server."""
    if sum(map(bool, (args.ckpt, args.onnx, args.server))) != 1:
        raise ValueError("give one of --ckpt (a checkpoint), --onnx (an exported policy) or --server (a policy server)")
    if args.onnx:
        from deploy.export import OnnxPolicy
        policy = OnnxPolicy(args.onnx, args.threads)
        return policy, policy.meta
    if args.server:
        client = PolicyClient(args.server, args.server_timeout)
        return client, client.info()
    checkpoint = load_checkpoint(args.ckpt)
    return policy_from_checkpoint(checkpoint), {
        "task": checkpoint["config"].get("task"), "manifold": checkpoint["manifold"],
        "horizons": checkpoint["horizons"], "cameras": checkpoint["net"].get("cameras") or {}}


def image_sizes(args, cameras):
    """{camera: (H, W)} the policy's encoder takes (its own, or --image-size for all); {} for state."""
    if args.image_size:
        if len(args.image_size) != 2:
            raise ValueError(f"--image-size takes a height and a width, got {args.image_size}")
        return {name: tuple(args.image_size) for name in cameras}
    return {name: tuple(size) for name, size in cameras.items()}


def open_setup(args, cameras_needed, world=None):
    """(arm, cameras, simulator or None); the arm not yet enabled, the cameras not started; with --sim and a
    robot.lockstep.World, the simulated arm and cameras in lock step on its clock (no thread)."""
    # the motors' own timeout may be as long as the driver's deadline
    config = dataclasses.replace(args.arm, motor_timeout=max(args.arm.motor_timeout, args.arm.reply_timeout))
    gravity = MujocoGravity(args.gravity_model) if args.gravity_model else None
    if args.sim:
        from robot.sim import sim_cameras, simulated_arm
        arm, sim = simulated_arm("yam-deploy", config, gravity, world)
        return arm, (sim_cameras(sim) if cameras_needed else {}), sim
    from robot.cameras import open_camera
    cameras = {}
    if cameras_needed:
        options = {"uvc": lambda i: {"index": i}}
        cameras = {"front": open_camera(args.front, **options.get(args.front, lambda i: {})(args.front_index)),
                   "wrist": open_camera(args.wrist, **options.get(args.wrist, lambda i: {})(args.wrist_index))}
    return YAM(args.can, config=config, gravity=gravity), cameras, None


def main(argv=None, world=None):
    """Run the policy as the arguments say; `world`, a robot.lockstep.World, runs --sim in lock step on its clock
    (the loop's sleeps run the simulation)."""
    args = cli.parse(Args, argv, description=__doc__)
    if world is not None and not args.sim:
        raise ValueError("a lock-step world runs the simulated arm only: give --sim")
    if args.threads:
        torch.set_num_threads(args.threads)
    policy, description = policy_source(args)
    if description.get("task") != "yam":
        raise ValueError(f"{args.ckpt or args.onnx or args.server} was trained on --task {description.get('task')}, not yam")
    if args.server and (args.blend or args.candidates > 1):
        raise ValueError("--blend and --candidates run with --ckpt or --onnx (a server's chunks arrive asynchronously)")
    obs_horizon, action_horizon = description["horizons"]["observation"], description["horizons"]["action"]
    sizes = image_sizes(args, description["cameras"])
    with_cameras = bool(sizes)
    generator = torch.Generator().manual_seed(args.seed)
    if args.blend or args.candidates > 1:
        from deploy.blending import ChunkExecutor
        executor = ChunkExecutor(policy, manifold_from_repr(description["manifold"]), action_horizon, args.blend,
                                 args.candidates, args.nfe, generator)
        policy = lambda obs, nfe, generator: executor(obs)  # noqa: E731 (the executor holds nfe and generator)
    ahead = None
    if args.server:
        ahead = AsyncChunks(policy, action_horizon, args.lead)

    arm, cameras, sim = open_setup(args, with_cameras, world)
    clock, sleep = (time.monotonic, time.sleep) if world is None else (world.monotonic, world.sleep)
    unknown = set(sizes) - set(cameras)
    if unknown:
        raise ValueError(f"the policy sees cameras {sorted(sizes)}, the arm has {sorted(cameras)}")
    history = collections.deque(maxlen=obs_horizon)
    sent, refused, chunk, step = 0, None, None, 0
    try:
        if world is None:
            for camera in cameras.values():
                camera.start()
            arm.enable()
        else:
            world.watch(cameras)
            world.enable(arm)
        period, wake, start = 1.0 / args.hz, clock(), clock()
        while not args.steps or step < args.steps:
            frame = {"state": arm.state().proprioception()}
            for name, camera in cameras.items():
                frame[name] = camera.latest(size=sizes[name], max_age=0.5)[1]
            history.append(frame)
            while len(history) < obs_horizon:  # the first observation repeated, as the training windows pad
                history.appendleft(frame)
            if with_cameras:
                obs = {k: np.stack([h[k] for h in history])[None] for k in frame}
            else:
                obs = np.stack([h["state"] for h in history])[None]
            if ahead is not None:
                target = ahead.act(obs)
            else:
                if step % action_horizon == 0:
                    chunk = policy(obs, args.nfe, generator)[0]  # (Tp, 7)
                target = chunk[step % action_horizon]
            try:
                safe = arm.check(target[:6], target[6])
            except UnsafeCommand as error:
                refused = str(error)
                raise
            if args.dry_run:
                print(f"step {step}: would send joints {np.round(safe[:6], 4).tolist()} gripper {safe[6]:.3f}")
            else:
                arm.command(safe[:6], safe[6])
                sent += 1
            step += 1
            wake += period
            sleep(max(0.0, wake - clock()))
        waited = f"; the arm waited for {ahead.waits} of {ahead.switches} chunks" if ahead is not None else ""
        print(f"{step} steps in {clock() - start:.1f} s, {sent} targets sent{waited}")
    except KeyboardInterrupt:
        print(f"stopped by Ctrl-C after {step} steps; damping, then disabling", file=sys.stderr)
    except UnsafeCommand:
        print(f"policy output refused at step {step}: {refused}; damping, then disabling", file=sys.stderr)
        raise ValueError(f"the policy's target at step {step} was refused: {refused}") from None
    except ArmHalted as error:
        raise ValueError(f"the arm halted at step {step}: {error}") from None
    except (TimeoutError, ServerError) as error:  # the policy server's silence or its error reply
        print(f"no chunk at step {step}: {error}; damping, then disabling", file=sys.stderr)
        raise ValueError(f"the policy server gave no chunk at step {step}: {error}") from None
    finally:
        if world is not None:
            world.halt()  # the damping, then the disable frames, as the loop thread sends them on close()
        arm.close()
        if args.server:
            policy.close()
        for camera in cameras.values():
            camera.stop()
        if sim is not None:
            sim.stop()
            if args.sim_log:
                pathlib.Path(args.sim_log).write_text(json.dumps(sim.frames()))
    return {"steps": step, "sent": sent}


if __name__ == "__main__":
    cli.run(main)
