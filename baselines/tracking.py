"""`fd track`: detections → tracks, by CenterPoint's public tracker (`--rule centerpoint`,
the default) or by fd's own variant of it (`--rule fd`).

Rule `centerpoint` is PubTracker (tianweiy/CenterPoint, tools/nusc_tracking/pub_tracker.py with
pub_test.py's driver and track_utils.greedy_assignment) rule for rule. Per scene, keyframe by
keyframe in time order, with Δt the real time since the scene's previous keyframe (0 at the
scene's first keyframe):
1. a covered keyframe without detections deletes every track (PubTracker's empty-frame reset);
2. every detection (score ≥ `score_threshold`) is cast back by its own velocity × Δt; distances
   to the tracks' centres are taken in float32, as PubTracker does;
3. detections in the detector's order, score descending then ascending detection_id (the order
   of its NMS output), each take the nearest live track of the same class whose centre is
   within the class's gate (`gate_m`, CenterPoint's nuScenes table: car 4 m, pedestrian 1 m; a
   distance equal to it still matches); equally near tracks go to the earlier track in
   PubTracker's list order (matched, then new, then coasting);
4. an unmatched detection starts a track; a matched or new track stores its displacement
   v × Δt of that keyframe;
5. an unmatched track lives on while its age (keyframes since it was last matched, 1 when
   matched) is below `max_age`, moved each coasted keyframe by the displacement stored at its
   last match — not by the current Δt: a track born at a scene's first keyframe (Δt 0) does
   not move while it coasts; a coasting track writes no row, so a track can bridge up to
   `max_age − 1` missed keyframes.

Rule `fd` is fd's own variant, kept for comparison: (1) a covered empty keyframe lets tracks
coast instead of deleting them; (3) equal scores go nearest-first (the detection closest to a
track it may join, then ascending detection_id), so ground truth given as detections (all
scores 1) keeps every identity where a new object appears beside a tracked one; (5) a coasting
track moves by its velocity × the current keyframe's Δt; distances in float64.

Both rules: a keyframe the detections do not cover (not listed in their covered samples, or
without any row when the table records no coverage) breaks every track (PubTracker has no such
case: it runs on every keyframe of a scene); the summary counts such breaks. Velocities are
required (NULL velocity is an error).
"""

from __future__ import annotations

import dataclasses
import enum
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from baselines.track_tables import (  # noqa: F401  (re-exported: the tracks contract)
    TRACKS,
    TrackSummary,
    frames,
    greedy_assign,
    sequence_columns,
    tracks_as_detections,
)
from pipeline.classes import CLASSES, PerClass
from pipeline.errors import FdInputError
from pipeline.io import read_table, write_json_atomic, write_parquet_atomic
from pipeline.methods import Provenance
from pipeline.schemas import (
    DETECTIONS,
    SAMPLES,
    check_method_name,
    conform,
    listed_sample_tokens,
    validate,
    with_covered_samples,
)
from pipeline.workspace import Workspace, resolve_table

# CenterPoint's NUSCENE_CLS_VELOCITY_ERROR for fd's classes, m (class codes: CLASSES order)
CENTERPOINT_GATE_M = PerClass(car=4.0, pedestrian=1.0)


class TrackRule(str, enum.Enum):
    """Which tracker rules `track` follows (module doc)."""

    CENTERPOINT = "centerpoint"  # PubTracker exactly
    FD = "fd"  # fd's own variant: coast by the current Δt, ties nearest-first, no empty reset


def parse_rule(value: str | TrackRule) -> TrackRule:
    try:
        return TrackRule(value)
    except ValueError:
        raise FdInputError(f"unknown tracker rule {value!r} (known: "
                           + ", ".join(r.value for r in TrackRule) + ")") from None


@dataclasses.dataclass(frozen=True)
class TrackerConfig:
    """Options of `track` (recorded beside its output)."""

    rule: TrackRule = TrackRule.CENTERPOINT
    score_threshold: float = 0.0  # detections below it are not tracked (and get no row)
    # per class: the largest distance (m) between a cast-back detection and a track it joins
    # (a {class: m} mapping is accepted and kept as PerClass)
    gate_m: PerClass = CENTERPOINT_GATE_M
    max_age: int = 3  # CenterPoint's max_age: a track may miss max_age − 1 keyframes

    def __post_init__(self) -> None:
        object.__setattr__(self, "rule", parse_rule(self.rule))
        if not self.max_age >= 1:
            raise FdInputError(f"max_age must be ≥ 1, got {self.max_age}")
        if isinstance(self.gate_m, dict):
            if set(self.gate_m) != set(CLASSES):
                raise FdInputError(f"gate_m must give one gate per class ({', '.join(CLASSES)}),"
                                   f" got {', '.join(map(str, self.gate_m)) or 'none'}")
            object.__setattr__(self, "gate_m", PerClass(**{c: float(self.gate_m[c])
                                                           for c in CLASSES}))
        for cls, gate in zip(CLASSES, self.gate_m.values(CLASSES)):
            if not (np.isfinite(gate) and gate > 0):
                raise FdInputError(f"gate_m[{cls}] must be a number > 0, got {gate}")
        if not np.isfinite(self.score_threshold):
            raise FdInputError("score_threshold must be a finite number")

    def gates(self) -> np.ndarray:
        """(n_classes,) m by class code (`CLASSES` order)."""
        return np.array(self.gate_m.values(CLASSES), np.float64)


@dataclasses.dataclass
class _Live:
    """The live tracks of one scene: M rows, in PubTracker's list order."""

    xy: np.ndarray  # (M, 2) last (or coasted) centre, m
    v: np.ndarray  # (M, 2) velocity of the last detection, m/s
    off: np.ndarray  # (M, 2) displacement stored at the last match: v × that keyframe's Δt, m
    cls: np.ndarray  # (M,) int class code
    tid: np.ndarray  # (M,) int64 track id
    n: np.ndarray  # (M,) detections so far
    first: np.ndarray  # (M,) frame of the first detection
    last: np.ndarray  # (M,) frame of the last detection
    age: np.ndarray  # (M,) keyframes since last matched (1 when matched)

    @classmethod
    def empty(cls) -> _Live:
        z = np.zeros(0, np.int64)
        return cls(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2)), z, z, z, z, z, z)

    def take(self, keep: np.ndarray) -> _Live:
        return _Live(*(getattr(self, f.name)[keep] for f in dataclasses.fields(self)))


def _distances(back: np.ndarray, live_xy: np.ndarray, exact32: bool) -> np.ndarray:
    """(N, 2) cast-back detections, (M, 2) track centres → (N, M) distances, m; `exact32`:
    PubTracker's float32 arithmetic (both sides rounded to float32, the distance in float32)."""
    if exact32:
        b, t = back.astype(np.float32), live_xy.astype(np.float32)
        return np.sqrt(((t[None, :, :] - b[:, None, :]) ** 2).sum(2)).astype(np.float64)
    return np.hypot(back[:, None, 0] - live_xy[None, :, 0], back[:, None, 1] - live_xy[None, :, 1])


def track_arrays(frame: np.ndarray, dt_s: np.ndarray, covered: np.ndarray, xy: np.ndarray,
                 v: np.ndarray, cls: np.ndarray, score: np.ndarray, order_key: np.ndarray,
                 gate_m: np.ndarray, max_age: int, rule: TrackRule = TrackRule.CENTERPOINT
                 ) -> tuple[np.ndarray, ...]:
    """Track one scene by `rule` (module doc).

    frame: (N,) int keyframe index of each detection (0 … F−1); dt_s: (F,) seconds since the
    previous keyframe (0 at the first); covered: (F,) bool; xy, v: (N, 2) m, m/s; cls: (N,)
    int class code; score, order_key: (N,) priority: descending score, then (rule fd only) the
    detection nearest to a track it may join, then ascending key; gate_m: (n_classes,) m per
    class code. Returns (track (N,) int64 scene-local track number 0 …, index (N,), age (N,),
    gap (N,) int64, breaks: uncovered keyframes between the first and the last covered one).
    """
    cp = TrackRule(rule) is TrackRule.CENTERPOINT
    n = frame.size
    track = np.full(n, -1, np.int64)
    index, age_f, gap = (np.zeros(n, np.int64) for _ in range(3))
    frame_rows = np.argsort(frame, kind="stable")
    starts = np.searchsorted(frame[frame_rows], np.arange(dt_s.size + 1))
    live, next_id = _Live.empty(), 0
    spanned = np.nonzero(covered)[0]
    breaks = int((~covered[spanned[0]:spanned[-1] + 1]).sum()) if spanned.size else 0
    for f in range(dt_s.size):
        rows = frame_rows[starts[f]:starts[f + 1]]
        if not covered[f] or (cp and rows.size == 0):
            live = _Live.empty()
            continue
        back = xy[rows] - v[rows] * dt_s[f]  # cast back to the previous keyframe
        d = _distances(back, live.xy, cp)
        d = np.where((cls[rows][:, None] == live.cls[None, :])
                     & (d <= gate_m[cls[rows]][:, None]), d, np.inf)
        if cp:
            prio = np.lexsort((order_key[rows], -score[rows]))
        else:
            prio = np.lexsort((order_key[rows], d.min(1, initial=np.inf), -score[rows]))
        rows, d = rows[prio], d[prio]
        col = greedy_assign(d)
        hit = col >= 0
        m, new = col[hit], rows[~hit]
        track[rows[hit]] = live.tid[m]
        index[rows[hit]] = live.n[m]
        age_f[rows[hit]] = f - live.first[m]
        gap[rows[hit]] = f - live.last[m] - 1
        track[new] = next_id + np.arange(new.size)
        # tracks after this keyframe: matched (updated), new, coasting (moved)
        unmatched = np.setdiff1d(np.arange(live.tid.size), m)
        coast = live.take(unmatched[live.age[unmatched] < max_age])
        coast.xy = coast.xy + (coast.off if cp else coast.v * dt_s[f])
        coast.age = coast.age + 1
        upd = np.concatenate([rows[hit], new])
        live = _Live(
            xy=np.concatenate([xy[upd], coast.xy]),
            v=np.concatenate([v[upd], coast.v]),
            off=np.concatenate([v[upd] * dt_s[f], coast.off]),
            cls=np.concatenate([cls[upd], coast.cls]),
            tid=np.concatenate([live.tid[m], track[new], coast.tid]),
            n=np.concatenate([live.n[m] + 1, np.ones(new.size, np.int64), coast.n]),
            first=np.concatenate([live.first[m], np.full(new.size, f), coast.first]),
            last=np.concatenate([np.full(upd.size, f), coast.last]),
            age=np.concatenate([np.ones(upd.size, np.int64), coast.age]))
        next_id += new.size
    return track, index, age_f, gap, breaks


def track(detections: pa.Table, samples: pa.Table, config: TrackerConfig = TrackerConfig(),
          covered: set[str] | None = None) -> tuple[pa.Table, TrackSummary]:
    """DETECTIONS (one method) + their samples → (TRACKS table, summary).

    `covered`: the sample tokens the detections cover (None: those with a row). Scenes are
    taken in scene-name order, keyframes in frame_idx order; only the scenes the detections
    touch are tracked.
    """
    det = conform(detections, DETECTIONS, "detections")
    methods = det.column("method").unique().to_pylist()
    if len(methods) > 1:
        raise FdInputError(f"detections hold {len(methods)} methods ({', '.join(methods[:3])}…); "
                           "track one method at a time")
    det = det.filter(pc.greater_equal(det.column("score"), config.score_threshold))
    for c in ("vx_mps", "vy_mps"):
        if det.column(c).null_count:
            raise FdInputError(f"detections: {det.column(c).null_count} row(s) without velocity "
                               f"({c} NULL); tracking casts each detection back by its velocity")
    need = ("sample_token", "scene_name", "frame_idx", "timestamp_us")
    samples = conform(samples, pa.schema([SAMPLES.field(c) for c in need]), "samples")
    tok = np.asarray(samples.column("sample_token").to_pylist(), object)
    scene = np.asarray(samples.column("scene_name").to_pylist(), object)
    fidx = samples.column("frame_idx").to_numpy()
    ts = samples.column("timestamp_us").to_numpy()
    pos = pc.index_in(det.column("sample_token"), value_set=pa.array(tok, pa.string()))
    if pos.null_count:
        bad = pc.filter(det.column("sample_token"), pc.is_null(pos)).unique()
        raise FdInputError(f"detections reference {len(bad)} sample(s) not in the samples table, "
                           f"e.g. {bad[0].as_py()}")
    d_sample = pos.to_numpy().astype(np.int64)
    cover = np.isin(tok, list(covered)) if covered is not None else np.isin(
        np.arange(tok.size), d_sample)
    d_cls = np.array([CLASSES.index(c) for c in det.column("class").to_pylist()], np.int64)
    xy = np.stack([det.column("x_m").to_numpy(), det.column("y_m").to_numpy()], 1)
    v = np.stack([det.column("vx_mps").to_numpy(), det.column("vy_mps").to_numpy()], 1)
    score = det.column("score").to_numpy()
    did = det.column("detection_id").to_numpy()

    n = det.num_rows
    tid, index, age, gap = (np.zeros(n, np.int64) for _ in range(4))
    offset, breaks, scenes = 0, 0, sorted(set(scene[d_sample]))
    for name in scenes:
        s_rows = np.nonzero(scene == name)[0]
        s_rows = s_rows[np.argsort(fidx[s_rows], kind="stable")]
        local = np.full(tok.size, -1, np.int64)
        local[s_rows] = np.arange(s_rows.size)
        rows = np.nonzero(local[d_sample] >= 0)[0]
        dt = np.diff(ts[s_rows], prepend=ts[s_rows[0]]) / 1e6
        t, i, a, g, b = track_arrays(local[d_sample[rows]], dt, cover[s_rows], xy[rows], v[rows],
                                     d_cls[rows], score[rows], did[rows], config.gates(),
                                     config.max_age, config.rule)
        tid[rows], index[rows], age[rows], gap[rows] = t + offset, i, a, g
        offset += int(t.max()) + 1 if t.size else 0
        breaks += b
    out = det.select(DETECTIONS.names).append_column("track_id", pa.array(tid)) \
        .append_column("track_index", pa.array(index.astype(np.int32))) \
        .append_column("age_frames", pa.array(age.astype(np.int32))) \
        .append_column("gap_frames", pa.array(gap.astype(np.int16))).cast(TRACKS)
    out = out.sort_by([("sample_token", "ascending"), ("detection_id", "ascending")])
    return out, TrackSummary(detections=n, tracks=offset, scenes=len(scenes), breaks=breaks)


def _default_suffix(config: TrackerConfig, oracle: bool) -> str:
    if oracle:
        return "oracle"
    return "track" if config.rule is TrackRule.CENTERPOINT else f"track-{config.rule.value}"


def write_tracks(workspace: Path, detections: str, out: Path | None = None,
                 split: str | None = None, method: str | None = None,
                 config: TrackerConfig = TrackerConfig(), oracle: bool = False,
                 provenance: Provenance | None = None) -> tuple[Path, pa.Table, TrackSummary]:
    """Track the detections `NAME_OR_PATH` of workspace W; write the TRACKS table atomically.

    `oracle`: ground-truth identities instead of the tracker (`oracle_tracks`). `method`
    (default `<detections method>-track`, `-track-fd` for rule fd, or `-oracle`) names the table and its `method`
    column; `out` defaults to W/tracks/<method>.parquet, with the resolved config and summary
    beside it as <out stem>.json. `split` keeps the detections of that split's samples.
    Coverage: the sample tokens the detections list (`listed_sample_tokens`) and those of
    their rows.
    """
    ws = Workspace(Path(workspace))
    record = (provenance or Provenance()).recorder(ws.root)  # its methods row
    samples = ws.read("samples")
    det_path = resolve_table(ws.root, "detections", detections)
    raw = read_table(det_path, "detections")
    covered = set(listed_sample_tokens(raw)) | set(raw.column("sample_token").to_pylist())
    det = validate(raw, DETECTIONS, f"detections {det_path}")
    if split is not None:
        in_split = [t for t, s in zip(samples.column("sample_token").to_pylist(),
                                      samples.column("split").to_pylist()) if s == split]
        if not in_split:
            raise FdInputError(f"split {split!r} not in the workspace")
        det = det.filter(pc.is_in(det.column("sample_token"), pa.array(in_split, pa.string())))
        samples = samples.filter(pc.equal(samples.column("split"), split))
    names = det.column("method").unique().to_pylist()
    base = names[0] if names else Path(det_path).stem
    name = check_method_name(method if method is not None
                             else f"{base}-{_default_suffix(config, oracle)}")
    if oracle:
        tracks, summary = oracle_tracks(det, samples, ws.read("gt_tracks"), ws.read("gt_boxes"),
                                        config)
    else:
        tracks, summary = track(det, samples, config, covered)
    tracks = tracks.set_column(0, "method", pa.array([name] * tracks.num_rows, pa.string()))
    tracks = with_covered_samples(tracks, covered & set(samples.column("sample_token").to_pylist()))
    path = Path(out) if out is not None else ws.root / "tracks" / f"{name}.parquet"
    write_parquet_atomic(tracks, path)
    write_json_atomic({"config": config, "summary": summary, "detections": str(det_path),
                       "split": split, "method": name, "oracle": oracle,
                       "rule": None if oracle else config.rule},
                      path.with_suffix(".json"))
    record([name], producer="track", kind="tracks", output=path,
           config={"tracker": config, "oracle": oracle, "split": split}, source=det_path,
           source_method=base if names else None)
    return path, tracks, summary


def oracle_tracks(detections: pa.Table, samples: pa.Table, gt_tracks: pa.Table,
                  gt_boxes: pa.Table, config: TrackerConfig = TrackerConfig(),
                  match_m: float = 2.0) -> tuple[pa.Table, TrackSummary]:
    """Ground-truth identities for the detector's boxes: per sample and class, detections in
    descending score take the nearest untaken ground-truth object closer than `match_m`; a
    matched detection joins its object's track, an unmatched one is a track of its own.

    Separates the cost of tracking from the cost of forecasting. Returns (TRACKS, summary;
    breaks 0)."""
    det = conform(detections, DETECTIONS, "detections")
    det = det.filter(pc.greater_equal(det.column("score"), config.score_threshold))
    gt = gt_boxes.filter(pc.equal(gt_boxes.column("step"), 0))
    key_gt = pc.binary_join_element_wise(gt.column("sample_token"), gt.column("instance_token"), "|")
    key_tr = pc.binary_join_element_wise(gt_tracks.column("sample_token"),
                                         gt_tracks.column("instance_token"), "|")
    gt_cls = pc.take(gt_tracks.column("class"), pc.index_in(key_gt, value_set=key_tr)).to_numpy(
        zero_copy_only=False)
    inst = pc.dictionary_encode(gt.column("instance_token")).combine_chunks()
    gt_inst = inst.indices.to_numpy().astype(np.int64)
    gt_sample = pc.index_in(gt.column("sample_token"), value_set=samples.column("sample_token"))
    d_sample = pc.index_in(det.column("sample_token"), value_set=samples.column("sample_token"))
    if d_sample.null_count:
        raise FdInputError("detections reference samples not in the samples table")
    gs = np.asarray(gt_sample.to_numpy(zero_copy_only=False), dtype=np.float64)
    ds = d_sample.to_numpy().astype(np.int64)
    gxy = np.stack([gt.column("x_m").to_numpy(), gt.column("y_m").to_numpy()], 1)
    dxy = np.stack([det.column("x_m").to_numpy(), det.column("y_m").to_numpy()], 1)
    dcls = det.column("class").to_numpy(zero_copy_only=False)
    score, did = det.column("score").to_numpy(), det.column("detection_id").to_numpy()
    n = det.num_rows
    key = -1 - np.arange(n, dtype=np.int64)  # unmatched: a track of its own
    d_order = np.lexsort((did, -score, ds))
    d_start = np.searchsorted(ds[d_order], np.arange(samples.num_rows + 1))
    g_order = np.argsort(gs, kind="stable")
    g_start = np.searchsorted(gs[g_order], np.arange(samples.num_rows + 1))
    for s_i in np.unique(ds):
        rows = d_order[d_start[s_i]:d_start[s_i + 1]]
        cand = g_order[g_start[s_i]:g_start[s_i + 1]]
        dist = np.hypot(dxy[rows, None, 0] - gxy[None, cand, 0],
                        dxy[rows, None, 1] - gxy[None, cand, 1])
        ok = (dcls[rows][:, None] == gt_cls[cand][None, :]) & (dist < match_m)
        col = greedy_assign(np.where(ok, dist, np.inf))
        hit = col >= 0
        key[rows[hit]] = gt_inst[cand[col[hit]]]
    scene, frame = frames(samples, det.column("sample_token"))
    tid, index, age, gap = sequence_columns(key, scene, frame)
    out = det.select(DETECTIONS.names).append_column("track_id", pa.array(tid)) \
        .append_column("track_index", pa.array(index.astype(np.int32))) \
        .append_column("age_frames", pa.array(age.astype(np.int32))) \
        .append_column("gap_frames", pa.array(gap.astype(np.int16))).cast(TRACKS)
    out = out.sort_by([("sample_token", "ascending"), ("detection_id", "ascending")])
    return out, TrackSummary(detections=n, tracks=int(tid.max()) + 1 if n else 0,
                             scenes=int(np.unique(scene).size), breaks=0)
