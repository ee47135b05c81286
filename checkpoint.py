"""The checkpoint on disk: train.py writes it, eval.py, the benchmarks and the robot read it.

A checkpoint is a folder, `runs/<run>/ckpt/`, in the layout of pretrained-model hubs:
    config.json        the training config, step, action manifold (its repr), network arguments, prior (kind,
                       scale, spherical means), normaliser statistics and horizons: plain JSON
    model.safetensors  the EMA weights, the ones a policy runs
    optimizer.pt       for --resume only: the raw weights, optimizer, schedule and RNG state (a torch file)
A policy is rebuilt from the first two alone, with no pickle (`load_checkpoint(path)`; policy.Policy.
from_pretrained). Writing is atomic: the new folder is written beside the old one, then renamed onto it, so a
crash leaves the old checkpoint or the new one (a crash between the two renames leaves `ckpt.old/`, which
load_checkpoint reads). The former single file, `ckpt.pt`, still loads.

Exports: FORMAT, find_checkpoint, save_checkpoint, load_checkpoint, upgrade_config.
"""
import json
import os
import pathlib
import shutil

import torch

FORMAT = "rmfp-checkpoint-v2"
FORMER = "rmfp-checkpoint-v1"  # one torch file, ckpt.pt
CONFIG, WEIGHTS, TRAINING = "config.json", "model.safetensors", "optimizer.pt"


def find_checkpoint(path):
    """The checkpoint that `path` names: a checkpoint folder, a run folder (its ckpt/, or a former ckpt.pt), or a
    former ckpt.pt file; a clear error where there is none."""
    path = pathlib.Path(path)
    for candidate in (path, path / "ckpt", path.with_name(path.name + ".old"), path / "ckpt.old"):
        if (candidate / CONFIG).is_file():
            return candidate
    if path.is_file():
        return path
    if (path / "ckpt.pt").is_file():
        return path / "ckpt.pt"
    if path.is_dir():
        raise FileNotFoundError(f"{path} is a folder without a checkpoint ({CONFIG} or ckpt/ or ckpt.pt)")
    raise FileNotFoundError(f"no checkpoint at {path}")


def _plain(x):
    """Tensors as lists (JSON), recursively."""
    if isinstance(x, torch.Tensor):
        return x.tolist()
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


def _write(path, write):
    with open(path, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())


def save_checkpoint(path, state):
    """Write state (the dict train.py builds: config, step, world_size, model, ema, optimizer, scheduler, rng,
    normalizer, manifold, net, prior, horizons) as the checkpoint folder `path`, atomically."""
    path = pathlib.Path(path)
    new, old = path.with_name(path.name + ".tmp"), path.with_name(path.name + ".old")
    shutil.rmtree(new, ignore_errors=True)
    new.mkdir(parents=True)
    try:
        _write_folder(new, state)
    except BaseException:
        shutil.rmtree(new, ignore_errors=True)
        raise
    if path.exists():
        shutil.rmtree(old, ignore_errors=True)
        os.rename(path, old)
    os.rename(new, path)
    shutil.rmtree(old, ignore_errors=True)


def _write_folder(new, state):
    from safetensors.torch import save_file

    step = state["step"]
    config = {"format": FORMAT, **{k: _plain(state[k]) for k in ("config", "step", "world_size", "manifold", "net",
                                                                   "prior", "normalizer", "horizons")}}
    weights = {k: v.detach().contiguous().cpu() for k, v in state["ema"].items()}
    save_file(weights, str(new / WEIGHTS), metadata={"format": FORMAT, "step": str(step)})
    os.chmod(new / WEIGHTS, 0o644)  # as the other files (safetensors writes 0600)
    _write(new / TRAINING, lambda f: torch.save({"step": step, **{k: state[k] for k in (
        "model", "optimizer", "scheduler", "rng")}}, f))
    _write(new / CONFIG, lambda f: f.write(json.dumps(config, indent=1).encode()))


def load_checkpoint(path, training=False):
    """The checkpoint at `path` (see find_checkpoint) as the dict save_checkpoint took: without `training`, only
    config.json and model.safetensors are read (no pickle) and "model" (the raw weights) is absent; with it,
    optimizer.pt adds the raw weights, optimizer, schedule and RNG state. Clear errors for missing, truncated
    or foreign files."""
    path = find_checkpoint(path)
    if path.is_file():
        return _load_former(path)
    from safetensors import SafetensorError, safe_open
    from safetensors.torch import load_file

    try:
        config = json.loads((path / CONFIG).read_text())
    except (ValueError, UnicodeDecodeError) as error:
        raise ValueError(f"{path / CONFIG} is not a readable checkpoint config (truncated or not JSON): {error}") \
            from None
    if not isinstance(config, dict) or config.get("format") != FORMAT:
        raise ValueError(f"{path / CONFIG} is not an RMFP checkpoint (expected format {FORMAT!r})")
    if not (path / WEIGHTS).is_file():
        raise FileNotFoundError(f"{path} has {CONFIG} but no {WEIGHTS}")
    try:
        with safe_open(str(path / WEIGHTS), "pt") as f:
            written = (f.metadata() or {}).get("step")
        ema = load_file(str(path / WEIGHTS))
    except (SafetensorError, OSError, ValueError) as error:
        raise ValueError(f"{path / WEIGHTS} is not readable (truncated or not safetensors): {error}") from None
    if written != str(config["step"]):
        raise ValueError(f"{path}: {WEIGHTS} is of step {written}, {CONFIG} of {config['step']}")
    state = {**config, "config": upgrade_config(config["config"]), "ema": ema,
             "normalizer": {k: torch.tensor(v, dtype=torch.float32) for k, v in config["normalizer"].items()},
             "prior": {**config["prior"], "means": [torch.tensor(m, dtype=torch.float32)
                                                    for m in config["prior"]["means"]]}}
    state["config"]["net"]["down_dims"] = tuple(state["config"]["net"]["down_dims"])
    if training:
        if not (path / TRAINING).is_file():
            raise FileNotFoundError(f"{path} has no {TRAINING}: it can be evaluated but not resumed (nor --raw)")
        extra = _torch_file(path / TRAINING)
        if extra.get("step") != config["step"]:
            raise ValueError(f"{path}: {TRAINING} is of step {extra.get('step')}, {CONFIG} of {config['step']}")
        state.update(extra)
    return state


def _torch_file(path):
    with open(path, "rb") as f:
        head = f.read(4)
    if not head:
        raise ValueError(f"{path} is not a readable checkpoint: the file is empty")
    if head != b"PK\x03\x04":  # torch.save writes a zip archive
        raise ValueError(f"{path} is not a readable checkpoint: not a torch file (it starts with {head!r}; a "
                         "checkpoint is the zip archive that torch.save writes)")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:
        reason = str(error).strip() or type(error).__name__
        raise ValueError(f"{path} is not a readable checkpoint (truncated or damaged): {reason}") from None


def _load_former(path):
    """A ckpt.pt of the former single-file layout."""
    checkpoint = _torch_file(path)
    if not isinstance(checkpoint, dict) or checkpoint.get("format") != FORMER:
        raise ValueError(f"{path} is not an RMFP checkpoint (expected format {FORMAT!r} or {FORMER!r})")
    if "config" in checkpoint:
        checkpoint["config"] = upgrade_config(checkpoint["config"])
    return checkpoint


# train.py's task options before they became --data, --obs and --holdout: task -> (data, obs, holdout) keys
_FORMER_OPTIONS = {"lasa": ("shape", None, None), "pusht": ("pusht_data", "pusht_obs", None),
                   "kitchen": ("kitchen_data", None, None), "yam": ("yam_data", "yam_obs", "yam_holdout"),
                   "toolhang": ("robomimic_data", "robomimic_obs", None),
                   "transport": ("robomimic_data", "robomimic_obs", None)}
_FORMER_KEYS = {"shape", "pusht_data", "pusht_obs", "kitchen_data", "yam_data", "yam_obs", "yam_holdout",
                "robomimic_data", "robomimic_obs"}


# options added since, with the value that earlier runs were trained with: until the pole weight left the
# velocity head (Sec. III-B-2) both heads were weighted; the diffusion methods always sampled on the trailing grid
_ADDED = {"weight_velocity": True, "ddim_spacing": "trailing"}


def upgrade_config(config):
    """A config written before the task options became generic or before the options of _ADDED, in today's keys;
    today's pass unchanged."""
    if "data" not in config:
        data, obs, holdout = _FORMER_OPTIONS[config["task"]]
        new = {k: v for k, v in config.items() if k not in _FORMER_KEYS}
        new["data"] = config.get(data) or f"data/{config['task']}_expert.hdf5"  # robomimic's empty default
        new["obs"] = config[obs] if obs else "state"
        new["holdout"] = config[holdout] if holdout else 0
        config = new
    return {**_ADDED, **config}
