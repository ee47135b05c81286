"""The paper's training budgets, one flag away: `python train.py --task pusht --preset paper --data FILE`.

PRESETS = {preset: {task: {train.py option: value}}}, today only "paper", for the tasks of the paper's tables:
lasa (Table I), pusht (II), kitchen (III), toolhang (IV), transport (V). It sets the UNet's widths, the batch,
epochs, learning rate, weight decay, EMA and warm-up, Transport's cameras and the human demonstrations' path under
data/. The other tasks have none, and --preset paper refuses them by name: lift and can (Robomimic tasks the paper
does not report), yam (the arm of Sec. IV-C) and lerobot. `apply(args, given)` fills an Args (train.py) from its
preset: an option given on the command line keeps its value, and one the preset leaves out keeps the task's
default (λ_semi, the prior and the horizons: already the paper's).

Where each value comes from, in this order:
- the paper itself: AdamW, a 500-step linear warm-up then a cosine decay, an EMA of the weights (Sec. III-C);
  Diffusion Policy's 1-D conditional UNet (Sec. III-C); 600 epochs on LASA (Sec. IV-B-1); camera observations on
  Transport (Sec. IV-B-5, Fig. 3c);
- "Batch sizes and epoch budgets follow Ding et al." (Sec. III-C): the code Ding et al. released with RFMP,
  github.com/mrdinghr/fast-flow-based-robot-motion-policy (DING below): its configs
  examples/rfmp/*/refcond_rfm_*.yaml (batch 256, lr 1e-4, weight decay 1e-3, ema_decay 0.999) and its training
  scripts examples/rfmp/*/*_lightning.py (the epochs), its UNet manifm/model/uNet.py (down_dims (256, 512, 1024),
  diffusion_step_embed_dim 256, kernel 5, 8 groups, as its models pass them);
- Diffusion Policy's configs, github.com/real-stanford/diffusion_policy (DP below), where DING has no task
  (Franka Kitchen): diffusion_policy/config/train_diffusion_unet_lowdim_workspace.yaml.

What train.py cannot express, and the nearest it takes:
- EMA: DING's EMA is train.py's, min(ema_decay, (1 + k) / (10 + k)) at step k (manifm/ema.py), so ema_decay is
  its value exactly. DP's EMAModel warms up as 1 - (1 + k)^-0.75 up to max_value 0.9999 (reached at 215k steps);
  on Kitchen the preset takes ema_decay = 0.9999, which our warm-up reaches at 90k steps instead.
- the schedule: DING runs torch's CosineAnnealingLR over 10^6 iterations with no warm-up (so its rate barely
  decays in 50 epochs); the paper states the 500-step warm-up and cosine that train.py runs, to 0 at the run's end,
  as DP does.
- Push-T: DING's Sphere Push-T config (camera observations) has batch 8 under a cap of 10^6 steps; the preset
  keeps its 600 epochs at the batch 256 of DING's other configs (--batch-size 8 gives DING's batch: 600 epochs are
  then 1.9M steps).
- AdamW's betas: torch's (0.9, 0.999), as DING; DP uses (0.95, 0.999). Random crops of the camera frames (DING and
  DP: 76 of 84 pixels), DP's per-epoch validation and its top-k checkpoints by rollout score: not done here;
  eval.py scores the last EMA weights.
- DING trains on robomimic's 90% `train` mask of low_dim_v141.hdf5 (robosuite 1.4.1); train.py reads every demo of
  robomimic's robosuite-1.5 files (`*_v15.hdf5`).

Data: the human demonstrations under one root, data/, each in its own project's layout; docs/usage.md says how to
fetch each. LASA's shapes are bundled (the paper's ten characters are envs/lasa.py's BENCHMARK; --data picks one).
Exports: PRESETS, apply.
"""
import dataclasses

UNET = {"down_dims": (256, 512, 1024), "kernel_size": 5, "n_groups": 8,  # DING's Unet (manifm/model/uNet.py) as its
        "time_embed_dim": 256}  # models build it, and DP's lowdim workspace: 70M parameters (train.py's default: 1.2M)
DING = {**UNET, "batch_size": 256, "lr": 1e-4, "weight_decay": 1e-3, "ema_decay": 0.999,  # DING's optim: blocks
        "warmup_steps": 500}  # the paper's (Sec. III-C); train.py's default already

PRESETS = {"paper": {
    # Sec. IV-B-1: 600 epochs; 1400 windows a shape, 5 steps an epoch at batch 256 (DING has no LASA config)
    "lasa": {**DING, "epochs": 600},
    # DING's sphere_push-T/refcond_rfm_sphere_vision_pusht_lightning.py: max_epochs=600. Its yaml has batch_size 8
    # (under a 10^6-step cap); the preset takes the 256 of DING's other configs. DP's file at DP's path.
    "pusht": {**DING, "epochs": 600, "data": "data/pusht/pusht_cchi_v7_replay.zarr"},
    # DING has no Franka Kitchen: DP's train_diffusion_unet_lowdim_workspace.yaml (batch 256, lr 1e-4, weight decay
    # 1e-6, num_epochs 5000, EMA up to 0.9999); D4RL's demonstrations as minari publishes them, in minari's layout
    "kitchen": {**UNET, "batch_size": 256, "lr": 1e-4, "weight_decay": 1e-6, "ema_decay": 0.9999,
                "warmup_steps": 500, "epochs": 5000, "data": "data/minari/D4RL/kitchen/mixed-v2/data/main_data.hdf5"},
    # DING's robomimic_state/refcond_rfm_euclidean_state_mimic_lightning.py: 50 epochs (save_gap 50 x save_num 1);
    # robomimic's proficient-human low-dim file at its download script's path
    "toolhang": {**DING, "epochs": 50, "data": "data/robomimic/tool_hang/ph/low_dim_v15.hdf5"},
    # DING's robomimic_vision/refcond_rfm_euclidean_image_mimic_lightning.py: max_epochs=300; the cameras and the
    # proprioception of Sec. IV-B-5; robomimic's image file as its extract_obs_from_raw_datasets.sh names it
    "transport": {**DING, "epochs": 300, "obs": "image", "data": "data/robomimic/transport/ph/image_v15.hdf5"},
}}


def apply(args, given=()):
    """args (train.Args) with the values of its preset, except for the options named in `given` (the names
    cli.given returns: those typed on the command line); args itself when args.preset is None. An unknown
    preset, or a task the preset has no budget for, is a ValueError that names --preset and the choices."""
    if args.preset is None:
        return args
    if args.preset not in PRESETS:
        raise ValueError(f"unknown --preset {args.preset!r}; choose one of {', '.join(PRESETS)}")
    budgets = PRESETS[args.preset]
    if args.task not in budgets:
        raise ValueError(f"--preset {args.preset} has no budget for --task {args.task}; it has one for "
                         f"{', '.join(budgets)}")
    values = {k: v for k, v in budgets[args.task].items() if k not in given}
    nets = {f.name for f in dataclasses.fields(args.net)}
    net = dataclasses.replace(args.net, **{k: v for k, v in values.items() if k in nets})
    return dataclasses.replace(args, net=net, **{k: v for k, v in values.items() if k not in nets})
