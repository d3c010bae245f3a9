"""``hcap body track``'s library half: a folder of depth frames tracked into ``joints.npy``,
``pose.npz`` and ``motion.bvh``, resumable from a checkpoint (:mod:`hcap.body.track.checkpoint`)."""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import logging
from pathlib import Path

import numpy as np

from hcap.body.bvh import write_bvh
from hcap.body.confidence import pose_confidences
from hcap.body.segment_check import ConfidenceConfig
from hcap.body.depth import FacingHints, NoPersonError, SegmentWorker, previous_person, segment_person, segment_take
from hcap.body.energies import PosePriorEnergy
from hcap.io import write_text_atomic
from hcap.io.frames import list_depth_files, read_raw_depth
from hcap.body.lbs import pose_in_camera
from hcap.body.model import SkinnedBody
from hcap.body.prior import PosePrior
from hcap.body.retarget import body_motion_to_bvh
from hcap.body.track.checkpoint import resume, save_checkpoint, take_fingerprint
from hcap.body.track.config import TrackConfig
from hcap.body.track.frame_fit import BodyTracker
from hcap.body.track.offline import NoPersonInTake, TakeProgress, run_passes
from hcap.body.track.parallel import FileTake, PassWorkers, default_workers
from hcap.body.track.segment_cache import SegmentCache
from hcap.camera import Camera
from hcap.config import load_config
from hcap.errors import InputError
from hcap.io.atomic import atomic_path, save_npz_atomic
from hcap.io.run_dir import holds_run_lock

log = logging.getLogger("hcap.body.track")


@holds_run_lock("out_dir")
def track_folder(depth_dir, intrinsics, out_dir, body="default", prior="default", config_path=None,
                 scale_m: float | None = None, select: str | None = None, fps: float = 30.0,
                 max_frames: int | None = None, restart: bool = False, checkpoint_every: int = 25,
                 passes: int | None = None, realtime: bool = False, pattern: str = "*",
                 facing: str | None = None, workers: int | None = None) -> dict:
    """Track a folder of uint16 depth frames; write ``joints.npy``, ``pose.npz``, ``motion.bvh`` to ``out_dir``.

    Offline: ``TrackConfig.passes`` passes over the frames (forward, backward, forward with another
    seed, ...), then the refinement (``refine_iterations``; with ``refine_every_pass`` of every pass's
    pose of a frame, along its pass, the pass each frame reports chosen over the take by
    :func:`~hcap.body.track.offline.choose_passes`) and the smoothing over time
    (``output_smoothing_frames``), by :func:`~hcap.body.track.offline.run_passes` (as
    :meth:`BodyTracker.fit`); ``passes`` overrides the config's; ``pattern`` picks the depth files of
    the folder (a glob, default all images: a folder that also holds the colour images needs one).
    ``workers``: processes the passes run on (default :func:`~hcap.body.track.parallel.default_workers`;
    the same poses on any number, :class:`~hcap.body.track.parallel.PassWorkers`).

    ``realtime``: the live tracker instead, what ``hcap capture`` runs and the frame-rate target is
    measured on: one forward pass, no refinement and no smoothing over time, so each frame's pose
    comes from that frame and the ones before it; a worker process segments the frames ahead of the
    fit (:class:`~hcap.body.depth.SegmentWorker`).  It is ~20x faster and less accurate (see
    docs/body_tracking.md).

    A checkpoint (``out_dir/track_checkpoint.npz``, written atomically every ``checkpoint_every``
    frames) lets an interrupted run resume from its last finished frame, when the input, the
    intrinsics, the body, the prior and the settings are the same.

    Raises ValueError for arguments out of range (``max_frames``, ``scale_m``, ``passes``, ``fps``) and
    :class:`~hcap.errors.InputError` naming the file for bad input.
    """
    _check_arguments(max_frames, scale_m, passes, realtime, fps)
    out = Path(out_dir)
    camera = Camera.load(intrinsics)
    files = list_depth_files(depth_dir, pattern)
    if max_frames is not None:
        files = files[:max_frames]
    cfg = _settings(config_path, scale_m, select, passes, realtime)
    if facing is not None:
        if facing not in ("toward", "away", "auto"):
            raise InputError("--facing", f"must be 'toward', 'away' or 'auto', got {facing!r}")
        cfg.facing = facing
    skinned = SkinnedBody.load(body)
    tracker = _tracker(skinned, camera, prior, cfg, config_path)
    fp = take_fingerprint(files, camera, cfg, str(body), str(prior))
    ckpt = out / "track_checkpoint.npz"
    try:
        Q, progress = track_files(tracker, files, ckpt, fp, restart=restart, realtime=realtime,
                                  checkpoint_every=checkpoint_every, workers=workers)
    except NoPersonInTake as exc:
        raise InputError(depth_dir, f"no person found in any of its {exc.n_frames} frames"
                                    + (f" (the first: {exc.first_missing})" if exc.first_missing is not None else "")
                         ) from None
    if not len(Q):
        raise InputError(depth_dir, "no frames to track")
    quality = _reported_quality(tracker, files, camera, cfg, progress, Q)
    _write_outputs(out, tracker, progress, Q, files, camera, cfg, fps, quality)
    ckpt.unlink(missing_ok=True)
    meta = progress.records
    n_tracked = int(sum(1 for t in meta["tracked"] if t > 0.5))
    n_reseeded = int(sum(1 for r in meta["reseeded"] if r > 0))
    n_relocated = int(sum(1 for r in meta["relocated"] if r > 0.5))
    from_later = [int(sum(1 for x in meta["pass"] if int(x) == p)) for p in range(1, max(1, cfg.passes))]
    log.info("tracked %d frames (%d with a person; a limb re-seeded on %d, the body found again on %d; "
             "from the later passes: %s) into %s", len(Q), n_tracked, n_reseeded, n_relocated, from_later or "none", out)
    n_flagged = int(quality["flagged"].sum())
    if n_flagged:
        log.warning("%d of %d frames flagged: the reported pose's confidence is below %.2f or the segment is no "
                    "person (see frames.csv: %s)", n_flagged, len(Q), ConfidenceConfig().min_confidence,
                    "; ".join(sorted(set(r for r in quality["reason"] if r)))[:300])
    return {"frames": int(len(Q)), "tracked": n_tracked, "reseeded": n_reseeded, "relocated": n_relocated,
            "from_later_passes": from_later, "flagged": n_flagged,
            "confidence_median": float(np.nanmedian(quality["confidence"])) if np.isfinite(quality["confidence"]).any()
            else float("nan"), "out": str(out)}


def _reported_quality(tracker: BodyTracker, files, camera: Camera, cfg: TrackConfig, progress: TakeProgress,
                      Q: np.ndarray) -> dict:
    """Per frame, the quality of the REPORTED pose Q[i] (after the passes, the refinement and the
    smoothing): its confidence against the frame's person (:func:`hcap.body.confidence.pose_confidences`),
    the shares behind it, whether it is flagged and why.  A frame whose segment is no person (a
    board, furniture) is flagged with the segment's problems and never counts as tracked."""
    segs, reasons_seg = [], []
    for k, f in enumerate(files):
        try:
            seg = segment_person(read_raw_depth(f, k), camera, cfg.depth, floor=progress.floor, source=f)
        except NoPersonError:
            seg = None
        segs.append(seg)
        reasons_seg.append("" if seg is None or seg.is_person else "; ".join(seg.problems))
    conf = pose_confidences(tracker, [s if s is not None and s.is_person else None for s in segs], Q)
    n = len(Q)
    out = {"confidence": np.full(n, np.nan), "coverage": np.full(n, np.nan), "overreach": np.full(n, np.nan),
           "unexplained": np.full(n, np.nan), "flagged": np.zeros(n, bool), "reason": [""] * n}
    tracked = np.asarray(progress.records["tracked"]) > 0.5
    for i, c in enumerate(conf):
        if reasons_seg[i]:
            out["flagged"][i], out["reason"][i] = True, "no person: " + reasons_seg[i]
        elif c is not None:
            out["confidence"][i], out["coverage"][i] = c.confidence, c.coverage
            out["overreach"][i], out["unexplained"][i] = c.overreach, c.unexplained
            if c.flagged and tracked[i]:
                out["flagged"][i], out["reason"][i] = True, "; ".join(c.problems)
    return out


def track_files(tracker: BodyTracker, files: list, checkpoint_path: Path, fingerprint: str, restart: bool = False,
                realtime: bool = False, checkpoint_every: int = 25, facing=None,
                workers: "int | PassWorkers | None" = None) -> tuple[np.ndarray, TakeProgress]:
    """Track the depth ``files`` by :func:`~hcap.body.track.offline.run_passes` (``realtime``: the one
    forward pass, its frames segmented ahead in a worker process; else the passes on ``workers``
    processes, default :func:`~hcap.body.track.parallel.default_workers`, or a started
    :class:`~hcap.body.track.parallel.PassWorkers`, used up), checkpointed to ``checkpoint_path``
    and resumed from it when its ``fingerprint`` (:func:`take_fingerprint`, with the same ``facing``)
    matches (unless ``restart``).  ``facing``: a facing hint per file ("toward", "away", "" unknown;
    capture's face camera seeing the face says "toward"), set on each frame's segment
    (``PersonSegment.facing``, by :class:`~hcap.body.depth.FacingHints`, in every process): where a
    pass starts afresh on it, the tracker fits that facing only (:meth:`BodyTracker.facings`).
    Returns the poses reported (F, D) and the take's :class:`TakeProgress`.  Raises
    :class:`~hcap.body.track.offline.NoPersonInTake`."""
    camera, depth_cfg = tracker.camera, tracker.config.depth
    resumed = (resume(checkpoint_path, fingerprint, tracker, len(files), camera.size[::-1], files)
               if checkpoint_path.is_file() and not restart else None)
    progress, previous_mask = resumed if resumed is not None else (TakeProgress.start(tracker, len(files)), None)
    if facing is not None and len(facing) != len(files):
        raise ValueError(f"facing has {len(facing)} hints for {len(files)} files")

    segments = SegmentCache(scale_m=depth_cfg.scale_m)

    def _take(order, done: int):
        # The frames order[done:] as segment_take cuts them (the floor found once, each frame from the
        # previous one's segment, None without a person); a resumed stage goes on from the silhouette
        # its checkpoint saved of the frame before them.
        previous = None
        if 0 < done < len(order):
            previous = previous_person(files[order[done - 1]], camera, depth_cfg, previous_mask, order[done - 1])
        if realtime and done < len(order):   # (its one stage: the frames segmented ahead, beside the fit)
            return SegmentWorker(files, camera, depth_cfg, progress.floor, previous, order[done:])
        if done == 0 and progress.floor is not None and len(order) and order[0] <= order[-1]:
            # (a later forward pass or the refinement, which read the take in the same order: kept
            # once, read again from memory; the backward reads, one fewer, are cut each time)
            floor = progress.floor
            return segments.frames(order, floor, lambda: segment_take(files, camera, depth_cfg, floor, None, order))
        return segment_take(files, camera, depth_cfg, progress.floor, previous, order[done:])

    def take(order, done: int):
        frames = _take(order, done)
        return frames if facing is None or not any(facing) else FacingHints(frames, facing)

    def checkpoint(progress, last_segment, sequence):
        save_checkpoint(checkpoint_path, fingerprint, progress, last_segment, sequence, files)

    if isinstance(workers, PassWorkers):
        runner = workers
    else:
        n_workers = default_workers(len(files), tracker.config.passes) if workers is None else int(workers)
        runner = PassWorkers(None, n_workers) if n_workers > 1 else None
    if runner is not None:
        runner.source = FileTake(tuple(files), camera, depth_cfg, tuple(facing) if facing is not None else ())
    try:
        Q = run_passes(tracker, take, progress, checkpoint=checkpoint, checkpoint_every=checkpoint_every,
                       runner=runner)
    finally:
        if runner is not None:
            runner.close()   # (workers started ahead that this take did not use)
    return Q, progress


def _check_arguments(max_frames, scale_m, passes, realtime: bool, fps) -> None:
    """ValueError for an argument of :func:`track_folder` out of range (the CLI checks its flags first)."""
    if max_frames is not None and max_frames <= 0:
        raise ValueError(f"max_frames must be positive, got {max_frames}")
    if scale_m is not None and not scale_m > 0:
        raise ValueError(f"scale_m must be positive, got {scale_m}")
    if passes is not None and not (isinstance(passes, int) and passes >= 1):
        raise ValueError(f"passes must be a whole number >= 1, got {passes!r}")
    if realtime and passes not in (None, 1):
        raise ValueError(f"realtime tracks in one forward pass; got passes={passes}")
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")


def _settings(config_path, scale_m, select, passes, realtime: bool) -> TrackConfig:
    """The config file's settings (InputError naming it for one out of range) with the arguments'."""
    cfg = load_config(TrackConfig, config_path)
    if scale_m is not None:
        cfg.depth.scale_m = float(scale_m)
    if select is not None:
        cfg.depth.select = select
    if passes is not None:
        cfg.passes = passes
    if realtime:
        cfg.passes, cfg.refine_iterations, cfg.output_smoothing_frames = 1, 0, 0.0
    if not (isinstance(cfg.passes, int) and cfg.passes >= 1):
        raise InputError(config_path or "passes", f"passes must be a whole number >= 1, got {cfg.passes!r}")
    if not (isinstance(cfg.refine_iterations, int) and cfg.refine_iterations >= 0):
        raise InputError(config_path or "refine_iterations",
                         f"refine_iterations must be a whole number >= 0, got {cfg.refine_iterations!r}")
    return cfg


def _tracker(skinned: SkinnedBody, camera: Camera, prior, cfg: TrackConfig, config_path) -> BodyTracker:
    """The tracker of ``skinned`` with the prior named by ``prior`` ('none': without one)."""
    prior_energy = None
    if str(prior) != "none":
        pp = PosePrior.load(prior)
        pp.check_body(skinned)
        prior_energy = PosePriorEnergy.from_pose_prior(pp)
    try:
        return BodyTracker(skinned, camera, prior_energy, cfg)
    except ValueError as exc:   # settings the body cannot take (a re-seeding limb it does not have)
        raise InputError(config_path if config_path is not None else "the tracker's settings", str(exc)) from None


def _write_outputs(out: Path, tracker: BodyTracker, progress: TakeProgress, Q: np.ndarray, files, camera: Camera,
                   cfg: TrackConfig, fps: float, quality: dict) -> None:
    """``joints.npy``, ``pose.npz``, ``frames.csv`` and ``motion.bvh`` of the reported poses Q (F, D),
    each written atomically; ``quality`` (:func:`_reported_quality`) describes those poses."""
    skinned, meta = tracker.body, progress.records
    Q_frames = np.asarray(progress.poses)
    joints = tracker.joints(Q).astype(np.float32)
    with atomic_path(out / "joints.npy", suffix=".npy") as tmp:
        np.save(tmp, joints)
    M = world_from_camera(progress.floor)
    tracked = (np.asarray(meta["tracked"]) > 0.5) & ~np.array([r.startswith("no person") for r in quality["reason"]])
    save_npz_atomic(out / "pose.npz", q=Q, q_per_frame=Q_frames, tracked=tracked,
                    confidence=quality["confidence"], coverage=quality["coverage"], overreach=quality["overreach"],
                    unexplained_reported=quality["unexplained"], flagged=quality["flagged"],
                    flag_reason=np.array(quality["reason"]),
                    energy=np.asarray(meta["energy"]), icp_rms_m=np.asarray(meta["icp_rms_m"]),
                    reseeded=np.asarray(meta["reseeded"], dtype=np.int64),
                    unexplained=np.asarray(meta["unexplained"], dtype=np.float64),
                    relocated=np.asarray(meta["relocated"]) > 0.5,
                    pass_index=np.asarray(meta["pass"], dtype=np.int64),
                    head_center=np.asarray(meta["head"]).reshape(-1, 3), world_from_camera=M,
                    joint_names=np.array(skinned.joint_names), frames=np.array([f.name for f in files]),
                    K=camera.K, size=np.array(camera.size), fps=np.array(fps),
                    config=np.array(json.dumps(dataclasses.asdict(cfg), default=str)))
    _write_frames_csv(out / "frames.csv", files, tracked, quality)
    _write_bvh(out / "motion.bvh", skinned, Q, M, fps)


def _write_frames_csv(path: Path, files, tracked: np.ndarray, quality: dict) -> None:
    """``frames.csv``: a row a frame: its file, tracked, the reported pose's confidence and shares, flagged, why."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["frame", "file", "tracked", "confidence", "coverage", "overreach", "unexplained", "flagged", "reason"])
    for i, f in enumerate(files):
        vals = [quality[k][i] for k in ("confidence", "coverage", "overreach", "unexplained")]
        w.writerow([i, Path(f).name, int(tracked[i])] + ["" if not np.isfinite(v) else f"{v:.4f}" for v in vals]
                   + [int(quality["flagged"][i]), quality["reason"][i]])
    write_text_atomic(path, buf.getvalue())


def world_from_camera(floor) -> np.ndarray:
    """4x4 transform from depth-camera space to a Y-up world on the floor (for BVH output).

    The world's origin is the floor point below the camera, Y its normal, Z points from the scene
    back to the camera (a person facing the camera faces +Z, as a BVH rest pose does).  Without a
    floor, the camera's frame turned upright (Y = −y_cam).

    Example:
        >>> from hcap.body.depth import FloorPlane
        >>> M = world_from_camera(FloorPlane(np.array([0.0, -1.0, 0.0]), 1.2))
        >>> (M @ [0.0, 0.0, 3.0, 1.0]).round(3).tolist()       # 3 m in front, at camera height
        [0.0, 1.2, -3.0, 1.0]
    """
    if floor is not None:
        y = np.asarray(floor.normal, float)
        origin = -float(floor.offset) * y
    else:
        y = np.array([0.0, -1.0, 0.0])
        origin = np.zeros(3)
    back = np.array([0.0, 0.0, -1.0])
    z = back - (back @ y) * y
    z /= np.linalg.norm(z)
    x = np.cross(y, z)
    M = np.eye(4)
    M[:3, :3] = np.stack([x, y, z])
    M[:3, 3] = -M[:3, :3] @ origin
    return M


def _write_bvh(path, body, Q: np.ndarray, world_from_cam: np.ndarray, fps: float) -> None:
    """The motion in the Y-up floor frame as BVH, with the body model engineer's writer."""
    rest_root = body.rest_joints[0].double().numpy()
    q_world = pose_in_camera(Q, rest_root, world_from_cam)
    write_bvh(path, body_motion_to_bvh(body, q_world, fps))
