"""Record demonstrations on the YAM arm: python -m robot.record --out data/yam --episodes 60 --source leader
--leader-can can1 [--can can0] [--seconds 30] [--hz 10]; --source hand for hand guiding; --sim for the
simulated arm with a scripted hand and fake cameras.

Sources: `leader`, a second YAM (the leader) on its own bus, limp (kp = 0) with its gravity feed-forward,
moved by the operator; the follower tracks it through the safety layer and the action recorded at a step is
the leader's reading sent then. `hand`, the arm itself limp and gravity compensated (give --gravity-model,
a MuJoCo XML of the arm), moved by hand; the action recorded at a step is the position reached at the next one.

Every step (at --hz) stores the proprioception (j1..j6 and the gripper opening), velocities, torques, both
camera frames resized to --image-size with their capture times, and the action. One file per episode,
written atomically once the episode ends, so that a crash or Ctrl-C loses at most the episode in progress:

    OUT/meta.json            {"format": "rmfp-yam-v1", "hz", "image_size", "cameras", "state", "action", "source"}
    OUT/episode_0000.npz     state (T, 7), action (T, 7), velocity (T, 7), torque (T, 7), time (T,),
                             front, wrist (T, H, W, 3) uint8, front_time, wrist_time (T,)

Episodes already in OUT are kept and numbered after; envs/yam.py reads the folder for train.py --task yam.

--format lerobot writes LeRobot's dataset format (v3.0) instead, for train.py --task lerobot --data OUT
(envs/lerobot_format.py, needs the lerobot extra): action and observation.state (j1..j6 and the gripper,
as above), observation.velocity and observation.effort (the torques), observation.images.front and
observation.images.wrist as mp4, at fps = --hz (a whole number), each episode with the --task string.
"""
import dataclasses
import io
import json
import pathlib
import sys
import time

import numpy as np
from tqdm import tqdm

import cli
from atomic import write_atomically
from robot.gravity import MujocoGravity
from robot.yam import NAMES, ArmConfig, ArmHalted, YAM

FORMAT = "rmfp-yam-v1"
CAMERAS = ("front", "wrist")


@dataclasses.dataclass
class Args:
    out: str = "data/yam"
    """folder of the demonstrations (meta.json and one episode_NNNN.npz per episode)"""
    episodes: int = 1
    """episodes to record in this session"""
    seconds: float = 30.0
    """length of each episode"""
    hz: float = 10.0
    """recording rate: one step of observation and action per 1 / hz seconds (the policy's control rate)"""
    source: str = "leader"
    """leader (a second YAM on --leader-can) or hand (gravity-compensated hand guiding of the arm itself)"""
    can: str = "can0"
    """SocketCAN interface of the arm"""
    leader_can: str = "can1"
    """SocketCAN interface of the leader arm"""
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
    image_size: tuple[int, ...] = (96, 96)
    """height and width the frames are stored at (the policy's input)"""
    sim: bool = False
    """use simulated motors on python-can's virtual bus, a scripted hand and fake cameras (their command timeout
    is --motor-timeout, or --reply-timeout if longer)"""
    wait: bool = True
    """wait for Enter before each episode (always off with --sim)"""
    format: str = "rmfp"
    """rmfp (meta.json and episode_NNNN.npz, for train.py --task yam) or lerobot (LeRobot's dataset v3.0, for
    train.py --task lerobot)"""
    task: str = "demonstration"
    """--format lerobot: the task string stored with every episode (LeRobot's meta/tasks.parquet)"""
    arm: ArmConfig = dataclasses.field(default_factory=ArmConfig)
    """the driver's settings (robot/config.py's ArmConfig), a flag per field: --rate-hz, --reply-timeout, ..."""


def write_meta(folder, meta):
    """Write meta.json, or check that the one already there describes the same recording setup."""
    path = pathlib.Path(folder) / "meta.json"
    if path.exists():
        old = json.loads(path.read_text())
        changed = [k for k in ("format", "hz", "image_size", "cameras", "state", "action") if old.get(k) != meta[k]]
        if changed:
            raise ValueError(f"{path} was recorded with other {', '.join(changed)}: {[old.get(k) for k in changed]}; "
                             "record into another folder")
        return
    write_atomically(path, lambda f: f.write(json.dumps(meta, indent=2).encode()))


def save_episode(folder, index, steps):
    """Stack the steps of one episode and write episode_{index:04d}.npz atomically; returns its path."""
    arrays = {key: np.stack([s[key] for s in steps]) for key in steps[0]}
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    path = pathlib.Path(folder) / f"episode_{index:04d}.npz"
    write_atomically(path, lambda f: f.write(buffer.getvalue()))
    return path


def next_index(folder):
    found = sorted(pathlib.Path(folder).glob("episode_*.npz"))
    return int(found[-1].stem.split("_")[1]) + 1 if found else 0


def lerobot_writer(args):
    """The LeRobot dataset writer of --format lerobot, its features those of save_episode's steps."""
    try:
        from envs.lerobot_format import Writer
    except ModuleNotFoundError as missing:
        raise ModuleNotFoundError(f"--format lerobot needs {missing.name}: pip install -e \".[lerobot]\"",
                                  name=missing.name) from None
    vectors = {"action": NAMES, "observation.state": NAMES, "observation.velocity": NAMES,
               "observation.effort": NAMES}
    return Writer(args.out, args.hz, vectors, {f"observation.images.{c}": tuple(args.image_size) for c in CAMERAS},
                  robot_type="i2rt_yam")


def save_lerobot_episode(writer, steps, task):
    """One episode's steps into the LeRobot dataset; returns its meta/episodes file."""
    arrays = {"action": [s["action"] for s in steps], "observation.state": [s["state"] for s in steps],
              "observation.velocity": [s["velocity"] for s in steps],
              "observation.effort": [s["torque"] for s in steps],
              **{f"observation.images.{c}": np.stack([s[c] for s in steps]) for c in CAMERAS}}
    return writer.save_episode(arrays, task)


def observe(arm, cameras, size, start, previous=None, sleep=time.sleep):
    """One step of observation begun at `start` (the recording's clock): proprioception and, of each camera, the newest
    frame captured after the one `previous` step recorded, so that no frame is recorded twice; waiting for it up to
    0.5 s of the cameras' clock by `sleep` (time.sleep beside time.monotonic, or a lock-step world's, which
    runs the simulation and its cameras meanwhile)."""
    state = arm.state()
    step = {"state": state.proprioception(), "velocity": state.velocities.copy(), "torque": state.torques.copy(),
            "time": np.float64(start)}
    for name, camera in cameras.items():
        after = previous[f"{name}_time"] if previous is not None else None
        stamp, image = camera.latest(size=size, max_age=0.5, wait=0.5, after=after, sleep=sleep)
        step[name], step[f"{name}_time"] = image, np.float64(stamp)
    return step


def record_episode(arm, leader, cameras, args, bar=None, clock=time.monotonic, sleep=time.sleep):
    """One episode of args.seconds at args.hz, timed by `clock` and `sleep` (a robot.lockstep.World's: its sleep
    runs the simulation; the cameras' waits sleep by it too); returns its steps (dicts of arrays)."""
    size, period, steps = tuple(args.image_size), 1.0 / args.hz, []
    start = clock()
    for _ in range(int(round(args.seconds * args.hz))):
        step = observe(arm, cameras, size, start, steps[-1] if steps else None, sleep)
        if leader is not None:
            action = leader.state().proprioception()
            target = arm.check(action[:6], action[6])  # what the follower is sent, clipped onto the limits
            arm.command(target[:6], target[6])
            step["action"] = target
        steps.append(step)
        if bar is not None:
            bar.update()
        wake = start + period  # a step that ran late delays the next rather than crowding it: steps stay a period apart
        while (start := clock()) < wake:
            sleep(wake - start)
    if leader is None:  # hand guiding: the action at a step is where the arm is at the next one
        for now, following in zip(steps, steps[1:] + steps[-1:]):
            now["action"] = following["state"].copy()
    return steps


def open_setup(args, world=None):
    """(follower, leader or None, cameras, simulators) for the arguments, the arms enabled; with --sim and a
    robot.lockstep.World, the simulated arms and cameras in lock step on its clock (no thread)."""
    # the motors' own timeout may be as long as the driver's deadline
    config = dataclasses.replace(args.arm, motor_timeout=max(args.arm.motor_timeout, args.arm.reply_timeout))
    gravity = MujocoGravity(args.gravity_model) if args.gravity_model else None
    sims = []
    if args.sim:
        from robot.sim import sim_cameras, simulated_arm
        arm, follower_sim = simulated_arm("yam-record-follower", config, gravity, world)
        sims.append(follower_sim)
        cameras = sim_cameras(follower_sim)
        leader = None
        if args.source == "leader":
            leader, leader_sim = simulated_arm("yam-record-leader", config, gravity, world)
            sims.append(leader_sim)
    else:
        from robot.cameras import open_camera
        arm = YAM(args.can, config=config, gravity=gravity)
        leader = YAM(args.leader_can, config=config, gravity=gravity) if args.source == "leader" else None
        options = {"uvc": lambda i: {"index": i}}
        cameras = {"front": open_camera(args.front, **options.get(args.front, lambda i: {})(args.front_index)),
                   "wrist": open_camera(args.wrist, **options.get(args.wrist, lambda i: {})(args.wrist_index))}
    if world is None:
        for camera in cameras.values():
            camera.start()
    else:
        world.watch(cameras)
    enable = YAM.enable if world is None else world.enable
    enable(arm)
    if leader is not None:
        enable(leader)
        leader.passive()
    else:
        arm.passive()
    return arm, leader, cameras, sims


def main(argv=None, world=None):
    """Record as the arguments say; `world`, a robot.lockstep.World, runs --sim in lock step on its clock."""
    args = cli.parse(Args, argv, description=__doc__)
    if world is not None and not args.sim:
        raise ValueError("a lock-step world runs the simulated arm only: give --sim")
    if args.source not in ("leader", "hand"):
        raise ValueError(f"--source must be leader or hand, got {args.source!r}")
    if len(args.image_size) != 2 or min(args.image_size) < 1:
        raise ValueError(f"--image-size takes a height and a width, got {args.image_size}")
    if args.format not in ("rmfp", "lerobot"):
        raise ValueError(f"--format must be rmfp or lerobot, got {args.format!r}")
    writer = lerobot_writer(args) if args.format == "lerobot" else None
    if writer is None:
        write_meta(args.out, {"format": FORMAT, "hz": args.hz, "image_size": list(args.image_size),
                              "cameras": list(CAMERAS), "state": list(NAMES), "action": list(NAMES),
                              "source": args.source})
    arm, leader, cameras, sims = open_setup(args, world)
    clock, sleep = (time.monotonic, time.sleep) if world is None else (world.monotonic, world.sleep)
    saved, index = [], 0
    try:
        for _ in range(args.episodes):
            index = next_index(args.out) if writer is None else len(writer.episodes())
            if args.sim:
                from robot.sim import scripted_hand
                sims[-1].guide(scripted_hand(index))
            elif args.wait:
                input(f"episode {index}: press Enter to start recording {args.seconds:.0f} s ")
            with tqdm(total=int(round(args.seconds * args.hz)), desc=f"episode {index}", unit="step",
                      disable=not sys.stderr.isatty()) as bar:
                steps = record_episode(arm, leader, cameras, args, bar, clock, sleep)
            saved.append(save_episode(args.out, index, steps) if writer is None else
                         save_lerobot_episode(writer, steps, args.task))
    except KeyboardInterrupt:
        print("stopped; the episode in progress was not saved", file=sys.stderr)
    except ArmHalted as error:
        raise ValueError(f"the arm halted during episode {index}: {error}; the {len(saved)} episodes before it "
                         "are saved") from None
    finally:
        if world is not None:
            world.halt()  # the damping, then the disable frames, as a loop thread sends them on close()
        for device in [arm, leader, *cameras.values(), *sims]:
            if device is None:
                continue
            device.stop() if hasattr(device, "stop") else device.close()
    print(f"{len(saved)} episodes saved in {args.out}" + (f" ({saved[0].name} .. {saved[-1].name})" if saved else ""))
    return saved


if __name__ == "__main__":
    cli.run(main)
