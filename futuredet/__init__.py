"""Learned models of fd: a CenterPoint-style PointPillars detector, FutureDet and FaF*.

Modules
    config       typed frozen configs (`make_config(method, preset)`, `apply_overrides`)
    data         frames from a prepared workspace (sweeps → keyframe LiDAR frame, GT boxes of
                 steps 0 … 6), global flip / rotate / scale augmentation, torch Dataset
    copypaste    trajectory-level copy-paste augmentation (database cached in the run folder)
    pillars      PointPillars encoder with dense torch scatter ops (no compiled extensions)
    targets      CenterPoint targets (heatmaps, regression codes) and peak decoding
    model        BEV backbone / neck and per-step heads (FutureDet recurrent features), losses
    association  FutureDet backcast association and FaF* integration
    train        `fd train`: resumable, seeded, bf16 autocast, DDP via torchrun
    infer        `fd infer`: detections (detector) or predictions (FutureDet, FaF*) tables
    toyworld     a tiny synthetic workspace for tests and benchmarks
"""
