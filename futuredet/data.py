"""The torch Dataset of the learned models: frames (`futuredet.frames`) → points (and, with
`model.map_channel`, the map raster) and, for training, copy-paste and global augmentation and
the CenterPoint targets; and the collate function that batches them."""

from __future__ import annotations

import numpy as np
import torch

from futuredet.augment import GlobalAug
from futuredet.config import Config
from futuredet.copypaste import TrajectoryDB, paste
from futuredet.frames import Frame, load_points
from futuredet.maps import bev_raster, frame_layer, lidar_to_global_xy
from futuredet.pointcache import PointCache
from futuredet.targets import build_targets


class FrameDataset(torch.utils.data.Dataset):
    """Frames → model inputs and targets. Augmentation is seeded by (seed, epoch, index), so
    a resumed run sees the same samples as an uninterrupted one. Points come through
    `point_cache` when given (bit-identical to `load_points`)."""

    def __init__(self, frames: list[Frame], cfg: Config, train: bool, seed: int = 0,
                 database: TrajectoryDB | None = None, point_cache: PointCache | None = None):
        self.frames, self.cfg, self.train, self.seed = frames, cfg, train, seed
        self.database = database
        self.point_cache = point_cache
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> dict:
        frame = self.frames[i]
        pts = (self.point_cache.load(frame, self.cfg) if self.point_cache is not None
               else load_points(frame, self.cfg))
        boxes, labels = frame.boxes, frame.labels
        aug = None
        layer = frame_layer(frame, self.cfg.grid) if self.cfg.model.map_channel else None
        if self.train:
            keep = frame.num_lidar_pts >= self.cfg.data.min_lidar_pts
            boxes, labels = boxes[keep], labels[keep]
            if self.cfg.data.augment and self.cfg.data.copy_paste and self.database is not None:
                rng = np.random.default_rng([self.seed, self.epoch, i, 1])
                on_map = None if layer is None else \
                    (lambda xy: layer.lookup(lidar_to_global_xy(xy, frame.lidar_to_global)))
                pts, boxes, labels, _ = paste(pts, boxes, labels, self.database, rng, self.cfg,
                                              occupied=frame.boxes, on_map=on_map)
            if self.cfg.data.augment:
                aug = GlobalAug.sample(np.random.default_rng([self.seed, self.epoch, i]), self.cfg)
                pts, boxes = aug.points(pts), aug.boxes(boxes)
        item = {"index": i, "points": torch.from_numpy(pts)}
        if layer is not None:  # (1, ny, nx), transformed like the points
            item["map"] = torch.from_numpy(bev_raster(layer, frame.lidar_to_global, self.cfg.grid,
                                                      None if aug is None else aug.matrix()))
        if self.train:
            item.update({k: torch.from_numpy(v) for k, v in
                         build_targets(boxes, labels, self.cfg).items()})
        return item


def collate(items: list[dict]) -> dict:
    """Stack targets; concatenate points with a leading batch index column → (N, 6)."""
    pts = [torch.cat([torch.full((len(it["points"]), 1), float(b)), it["points"]], 1)
           for b, it in enumerate(items)]
    out = {"index": torch.tensor([it["index"] for it in items]), "points": torch.cat(pts),
           "batch_size": len(items)}
    for k in items[0]:
        if k not in out:
            out[k] = torch.stack([it[k] for it in items])
    return out
