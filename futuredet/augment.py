"""Global BEV augmentation of a frame: flips, rotation about the sensor and scale, applied
consistently to its points and to every step of its boxes (see `futuredet.frames` for the
array layouts)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from futuredet.config import Config


@dataclass(frozen=True)
class GlobalAug:
    """A global BEV similarity: flip y (x axis mirror), flip x, rotate about z, scale."""

    flip_y: bool = False  # y → −y
    flip_x: bool = False  # x → −x
    rot_rad: float = 0.0
    scale: float = 1.0

    @staticmethod
    def sample(rng: np.random.Generator, cfg: Config) -> GlobalAug:
        d = cfg.data
        return GlobalAug(
            flip_y=bool(d.flip and rng.random() < 0.5),
            flip_x=bool(d.flip and rng.random() < 0.5),
            rot_rad=float(rng.uniform(-d.rot_range_rad, d.rot_range_rad)),
            scale=float(rng.uniform(d.scale_min, d.scale_max)),
        )

    def matrix(self) -> np.ndarray:
        """(2, 2) linear map of BEV coordinates (flips first, then rotation, then scale)."""
        f = np.diag([-1.0 if self.flip_x else 1.0, -1.0 if self.flip_y else 1.0])
        c, s = np.cos(self.rot_rad), np.sin(self.rot_rad)
        return self.scale * np.array([[c, -s], [s, c]]) @ f

    def points(self, pts: np.ndarray) -> np.ndarray:
        m = self.matrix().astype(np.float32)
        out = pts.copy()
        out[:, :2] = pts[:, :2] @ m.T
        out[:, 2] = pts[:, 2] * np.float32(self.scale)
        return out

    def boxes(self, boxes: np.ndarray) -> np.ndarray:
        """(…, 9) boxes; NaN entries stay NaN."""
        m = self.matrix()
        out = boxes.copy()
        out[..., 0:2] = boxes[..., 0:2] @ m.T
        out[..., 2] = boxes[..., 2] * self.scale
        out[..., 3:6] = boxes[..., 3:6] * self.scale
        yaw = boxes[..., 6]
        if self.flip_x:
            yaw = np.pi - yaw
        if self.flip_y:
            yaw = -yaw
        yaw = yaw + self.rot_rad
        out[..., 6] = np.arctan2(np.sin(yaw), np.cos(yaw))
        out[..., 7:9] = boxes[..., 7:9] @ m.T
        return out
