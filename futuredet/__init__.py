"""Learned models of fd: a CenterPoint-style PointPillars detector, FutureDet and FaF*.

Modules, each importing only those above it (and `pipeline`'s ground and stages)
    config       typed frozen configs (`make_config(method, preset)`, `apply_overrides`), the
                 run record (`config_to_json`, `config_from_json`, `migrate_config`) and the
                 settings `fd infer --set` may change (`INFERENCE_KEYS`)
    frames       frames from a prepared workspace (sweeps → keyframe LiDAR frame, GT boxes of
                 steps 0 … 6), rigid box transforms
    augment      global flip / rotate / scale augmentation of points and boxes
    targets      CenterPoint targets (heatmaps, regression codes) and peak decoding
    copypaste    trajectory-level copy-paste augmentation (database cached in the run folder)
    data         the torch Dataset (augmentation, targets) and its collate function
    pillars      PointPillars encoder with dense torch scatter ops (no compiled extensions)
    warp         operators of FutureDet's warped recurrence (splat, strongest arrival, …)
    model        BEV backbone / neck and per-step heads (FutureDet recurrent features)
    losses       focal, regression, dense-velocity and warp losses and their total
    rollout      warp-mode rollouts (beam search over the warp's displacement modes)
    association  FutureDet backcast association and FaF* integration
    infer        `fd infer`: detections (detector) or predictions (FutureDet, FaF*) tables
    train        `fd train`: resumable, seeded, bf16 autocast, DDP via torchrun
"""
