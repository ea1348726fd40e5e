"""Per-frame point cache: a frame's accumulated sweeps (`frames.load_points`, already in the
keyframe LiDAR frame) stored once as a `.npy` file and memory-mapped on later reads, so that
loading a training sample is one file read instead of `nsweeps` reads and transforms.

An entry is `<root>/<sample_token>.npy` with `<sample_token>.json` beside it, written last:
{"key": …, "crc32": …, "shape": …}. The key is a hash of everything the points depend on —
the source files (path, size, modification time), the sweep transforms and lags, and
`data.remove_close_m`, `data.nsweeps`, `data.allow_missing_sweeps` through them — so a change
of the data config or of a source file misses the entry and rebuilds it. An entry whose
record or array is unreadable, of another shape, or whose bytes fail the CRC is rebuilt, with
one warning per cache; a cached frame is never used unchecked. The cache lives in the
workspace (`W/.fd-cache/points/`, hidden from `fd query`); where it cannot be written the
points are loaded uncached, with one warning.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
import zlib
from pathlib import Path

import numpy as np

from futuredet.config import Config
from futuredet.frames import Frame, load_points
from pipeline.io import atomic_path

CACHE_SUBDIR = Path(".fd-cache") / "points"
FORMAT = 1  # bump when the entry layout or `load_points` changes what it returns


def entry_key(frame: Frame, cfg: Config) -> str:
    """Hash of the inputs of `load_points(frame, cfg)` (see module doc); OSError when a
    source file cannot be read."""
    h = hashlib.sha256(f"fd-points/{FORMAT}/{cfg.data.remove_close_m!r}".encode())
    for path in frame.paths:
        st = os.stat(path)
        h.update(f"\0{path}\0{st.st_size}\0{st.st_mtime_ns}".encode())
    h.update(np.ascontiguousarray(frame.sweep_to_keyframe, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(frame.dt_s, dtype=np.float64).tobytes())
    return h.hexdigest()


class PointCache:
    """`load(frame, cfg)` = `load_points(frame, cfg)`, through the cache folder `root`."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self._writable: bool | None = None
        self._warned_corrupt = False
        self.hits = self.misses = self.rebuilt = 0

    @classmethod
    def of_workspace(cls, workspace: Path) -> PointCache:
        return cls(Path(workspace) / CACHE_SUBDIR)

    def _paths(self, frame: Frame) -> tuple[Path, Path]:
        return self.root / f"{frame.sample_token}.npy", self.root / f"{frame.sample_token}.json"

    def _read(self, frame: Frame, key: str) -> np.ndarray | None:
        """The cached points, or None when there is no entry for `key` (missing or stale);
        raises ValueError for a corrupt entry."""
        npy, rec = self._paths(frame)
        try:
            record = json.loads(rec.read_text())
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as exc:
            raise ValueError(f"unreadable record {rec}: {exc}") from exc
        if not isinstance(record, dict) or record.get("key") != key:
            return None  # stale (other config or source files): rebuilt silently
        try:
            arr = np.load(npy, mmap_mode="r", allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise ValueError(f"unreadable array {npy}: {exc}") from exc
        if (arr.dtype != np.float32 or arr.ndim != 2 or arr.shape[1] != 5
                or list(arr.shape) != record.get("shape")):
            raise ValueError(f"{npy}: shape {arr.shape} {arr.dtype}, recorded {record.get('shape')}")
        out = np.array(arr)  # one read; the copy is writable, the map is closed with `arr`
        if zlib.crc32(out.tobytes()) != record.get("crc32"):
            raise ValueError(f"{npy}: checksum mismatch")
        return out

    def _write(self, frame: Frame, key: str, pts: np.ndarray) -> None:
        npy, rec = self._paths(frame)
        with atomic_path(npy) as tmp, open(tmp, "wb") as fh:
            np.save(fh, pts, allow_pickle=False)
        record = {"key": key, "crc32": zlib.crc32(pts.tobytes()), "shape": list(pts.shape)}
        with atomic_path(rec) as tmp:  # the record last: it commits the entry
            tmp.write_text(json.dumps(record))

    def _can_write(self) -> bool:
        if self._writable is None:
            try:
                self.root.mkdir(parents=True, exist_ok=True)
                self._writable = os.access(self.root, os.W_OK)
            except OSError:
                self._writable = False
            if not self._writable:
                warnings.warn(f"point cache {self.root} cannot be written; loading the sweeps "
                              "uncached", stacklevel=3)
        return self._writable

    def load(self, frame: Frame, cfg: Config) -> np.ndarray:
        """(N, 5) float32 points of `frame`, bit-identical to `load_points(frame, cfg)`."""
        if not self._can_write():
            return load_points(frame, cfg)
        key = entry_key(frame, cfg)
        try:
            pts = self._read(frame, key)
        except ValueError as exc:
            if not self._warned_corrupt:
                warnings.warn(f"point cache: corrupt entry rebuilt ({exc})", stacklevel=2)
                self._warned_corrupt = True
            self.rebuilt += 1
            pts = None
        if pts is not None:
            self.hits += 1
            return pts
        self.misses += 1
        pts = load_points(frame, cfg)
        try:
            self._write(frame, key, pts)
        except OSError as exc:
            warnings.warn(f"point cache entry not written ({exc}); loading uncached",
                          stacklevel=2)
            self._writable = False
        return pts


__all__ = ["CACHE_SUBDIR", "PointCache", "entry_key"]
