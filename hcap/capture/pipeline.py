"""``hcap capture``: the stages composed (:func:`capture`)."""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from hcap.body.depth import FloorPlane, SegmentWorker
from hcap.body.energies import PosePriorEnergy
from hcap.body.model import SkinnedBody
from hcap.body.prior import PosePrior
from hcap.body.track import BodySequence, BodyTracker, smooth_poses
from hcap.body.track.parallel import PassWorkers, default_workers
from hcap.capture.body_pass import offline_body
from hcap.capture.config import CaptureConfig
from hcap.capture.face_pass import fit_faces
from hcap.capture.frame_pass import FRAME_STAGES, HeadInColor, depth_frames_of, frame_pass
from hcap.capture.landmark_file import FileLandmarks
from hcap.capture.landmarks import head_guided_tracker
from hcap.capture.state import STATE_VERSION, start_states
from hcap.capture.streams import fit_rig_to_images, face_frame_index, open_streams, source_size
from hcap.capture.timing import StageTimer
from hcap.capture.upstream import rig_stage, sync_stage
from hcap.errors import InputError
from hcap.face.landmarks import LandmarkDetector
from hcap.face.model import BilinearFaceModel
from hcap.face.sources import load_face_model
from hcap.io.atomic import write_text_atomic
from hcap.io.fingerprint import run_fingerprint
from hcap.io.frames import FaceFrames
from hcap.io.run_dir import holds_run_lock
from hcap.merge import (face_in_head, fill_rotations, fill_vectors, merge_head_rotation, world_from_camera,
                        world_poses)
from hcap.outputs.capture_files import write_capture_files, write_overlays, write_take_report
from hcap.outputs.placement import centre_on_origin, keep_feet_above_floor
from hcap.session import Session, load_session
from hcap.sync.plot import plot_sync

log = logging.getLogger(__name__)


@dataclass
class CaptureResult:
    """What :func:`capture` produced: the output folder, the summary (``summary.json``) and the
    arrays of ``params.npz``."""

    out: Path
    summary: dict
    params: dict = field(repr=False)


@dataclass
class Models:
    """The parts a capture runs: the body, its pose prior (or None), the face model, the landmarks."""

    body: SkinnedBody
    prior: PosePriorEnergy | None
    face: BilinearFaceModel
    detector: object

    @classmethod
    def load(cls, cfg: CaptureConfig, detector=None) -> "Models":
        body = SkinnedBody.load(cfg.body_model)
        prior = None
        if cfg.pose_prior:
            p = PosePrior.load(cfg.pose_prior)
            p.check_body(body)
            prior = PosePriorEnergy.from_pose_prior(p)
        face = load_face_model(cfg.face_model)
        if detector is None:
            detector = LandmarkDetector(cfg.landmark_model, threads=cfg.threads)
        return cls(body, prior, face, detector)


@holds_run_lock("out")
def capture(session, out: str | os.PathLike, config: CaptureConfig | None = None, resume: bool = True,
            progress: bool = True, max_frames: int | None = None, detector=None) -> CaptureResult:
    """Run the whole pipeline on a session (a :class:`hcap.session.Session` or its folder) into ``out``.

    ``detector``: a landmark detector with :class:`hcap.face.landmarks.LandmarkDetector`'s ``fit``,
    ``box_from_points`` and ``shape_residual`` (default: ``LandmarkDetector(config.landmark_model)``).

    Returns:
        :class:`CaptureResult` with the summary (also in ``OUT/summary.json``) and the arrays of
        ``params.npz``.

    Raises:
        InputError: bad or missing inputs.
        RunLockedError: another run is writing into ``out`` (:class:`hcap.io.run_dir.RunLock`).
    """
    cfg = config or CaptureConfig()
    if not cfg.prefetch_depth:
        return _capture(session, out, cfg, resume, progress, max_frames, detector, None)
    # The depth worker's process starts now, its interpreter and imports (~0.5 s) beside the sync
    # and calibration; it gets its take when pass 1 begins.
    with SegmentWorker() as depth_worker:
        return _capture(session, out, cfg, resume, progress, max_frames, detector, depth_worker)


def run_signature(sess, n: int, cfg: CaptureConfig, rig, f_idx: np.ndarray) -> str:
    """What a run's frame states belong to: the inputs' paths, the frames, the settings that change
    pass 1 and the rig (a resumed run must have the same)."""
    d = dataclasses.asdict(cfg)
    for later_only in ("overlays", "compare_color_only"):   # (settings of what comes after pass 1)
        d.pop(later_only)
    return json.dumps({"v": STATE_VERSION, "session": str(sess.root), "depth": str(sess.depth), "n": n,
                       "face": str(sess.face_video), "cfg": d, "rig": np.round(rig.depth_from_color, 9).tolist(),
                       "f_idx": f_idx.tolist()}, sort_keys=True)


def input_fingerprint(sess, depth_files) -> dict:
    """The contents of a session's inputs other than its depth frames (each frame's state holds its
    depth image's hash): a resumed run must read the same bytes (hcap.io.fingerprint)."""
    inputs = {"face_video": sess.face_video, "kinect_color": sess.kinect_color, "rig": sess.rig,
              "face_timestamps": sess.face_timestamps, "kinect_timestamps": sess.kinect_timestamps,
              "depth_intrinsics": sess.depth_intrinsics}
    inputs.update({f"calib_color/{i}": p for i, p in enumerate(sess.calib_color)})
    inputs.update({f"calib_depth/{i}": p for i, p in enumerate(sess.calib_depth)})
    return run_fingerprint(inputs, {"state_version": STATE_VERSION}, lazy={"depth": depth_files})


def _capture(session, out, cfg: CaptureConfig, resume: bool, progress: bool, max_frames: int | None, detector,
             depth_worker) -> CaptureResult:
    """:func:`capture` with its depth worker (None: the depth segmented in turn)."""
    t_start = time.perf_counter()
    sess = session if isinstance(session, Session) else load_session(session)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / ".state").mkdir(exist_ok=True)
    timer = StageTimer()
    # The per-frame problems are small (a few hundred unknowns): one thread is fastest, and with
    # more, idle-spinning threads fight over the cores of a loaded machine.
    torch.set_num_threads(1)
    models = Models.load(cfg, detector)     # first: a missing part fails before any work
    body, face_model = models.body, models.face
    streams = open_streams(sess, max_frames)
    n = streams.n
    # The offline body passes' worker starts now, its interpreter and imports beside pass 1.
    workers = cfg.body_pass_workers or default_workers(n, cfg.body.passes)
    pass_workers = PassWorkers(None, 1 if cfg.realtime else workers).start()
    clock, sync_res = sync_stage(sess, streams.face, streams.kinect_color, out, timer)
    rig, calib_info = rig_stage(sess, out, timer)
    first_depth = streams.depth.read(0)
    rig = fit_rig_to_images(rig, source_size(streams.face), (first_depth.shape[1], first_depth.shape[0]), str(sess.root))
    t_k = np.array([streams.depth.time_of(k) for k in range(n)], dtype=np.float64)
    f_idx = face_frame_index(t_k, clock, streams.face)
    with torch.no_grad():
        lm_mean3 = face_model.landmarks(face_model.id_mean[None], face_model.exp_mean[None])[0].double().numpy()
    head = HeadInColor(face_model.head_centre(), lm_mean3, rig, body.joint_index("Head"))

    states = start_states(out, n, run_signature(sess, n, cfg, rig, f_idx), body.pose_dim, rig.depth.size[::-1], resume,
                          fingerprint=input_fingerprint(sess, streams.depth.files[:n]), depth_files=streams.depth.files)
    resumed_from = len(states)
    tracker = BodyTracker(body, rig.depth, prior=models.prior, config=cfg.body)
    if cfg.landmarks_file:
        marks = FileLandmarks.read(cfg.landmarks_file, len(streams.face), f_idx)
    else:
        marks = head_guided_tracker(models.detector, cfg.landmarks)
    # The first body fit is re-seeded either way (once a take; from the rest pose a raised arm
    # stays by the body); later frames when body_reseed is on.  A resumed run goes on from the
    # sequence's state as the last finished frame left it (the uninterrupted run's fits).
    if states:
        last = states[-1]
        marks.set_state({"points": last["landmarks"] if bool(last["lm_ok"]) else np.full((68, 2), np.nan),
                         "track_conv": last["track_conv"]})
        body_seq = BodySequence.from_state(tracker, {k: states[-1]["body_" + k] for k in BodySequence.STATE_KEYS},
                                           reseed=cfg.body_reseed)
    else:
        body_seq = BodySequence(tracker, reseed=cfg.body_reseed)
    try:
        depth_frames, floor = depth_frames_of(streams.depth, rig.depth, tracker.config.depth, states, n, depth_worker)
        frame_pass(out, body, body_seq, depth_frames, floor, FaceFrames(streams.face), f_idx, head, marks, states, n,
                   timer, progress, depth_files=streams.depth.files, look_every_frame=not cfg.realtime)
    finally:
        if depth_worker is not None:
            depth_worker.close()   # (also when a frame fails: the worker may be waiting to hand over more)
    if not states:
        raise InputError(sess.depth, "no depth frames")
    offline = None
    if not cfg.realtime and any(bool(s["body_ok"]) for s in states):
        with timer("body passes"):
            # Where the face camera saw the face the person faces the rig: the body's fresh fits there
            # face it (unless cfg.body.facing is set).
            facing = ["toward" if bool(s["face_seen"]) else "" for s in states]
            offline = offline_body(out, streams.depth.files[:n], rig.depth, body, models.prior, cfg, str(sess.depth),
                                   facing, pass_workers, restart=not resume)
    pass_workers.close()
    params, face_ok, body_ok = _fit_and_merge(sess, states, models, rig, cfg, head.c_face, timer, t_k, f_idx, offline)
    fps_k = float(streams.depth.measured_fps() or 30.0)
    with timer("exports"):
        write_capture_files(out, body, face_model, params, fps_k)
        if sync_res is not None:
            plot_sync(sync_res, out / "sync.png")
    videos, stills = {}, {}
    if cfg.overlays:
        with timer("overlays"):
            videos, stills = write_overlays(out, body, face_model, params, streams.face, streams.depth, rig.color,
                                            rig.depth, fps_k)
    summary = _summary(params, face_ok, resumed_from, fps_k, clock, calib_info, timer, time.perf_counter() - t_start)
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=2, default=float) + "\n")
    write_take_report(out, f"hcap capture: {sess.root.name}", summary, params, face_ok, body_ok, timer, videos, stills)
    log.info("capture: %d frames in %.1f s (%.1f fps); %d face and %d body frames lost (interpolated)",
             summary["frames"], summary["seconds_total"], summary["fps_total"], summary["face_lost_frames"],
             summary["body_lost_frames"])
    return CaptureResult(out, summary, params)


def _fit_and_merge(sess, states: list[dict], models: Models, rig, cfg: CaptureConfig, c_face: np.ndarray,
                   timer: StageTimer, t_k: np.ndarray, f_idx: np.ndarray,
                   offline: tuple[np.ndarray, np.ndarray] | None) -> tuple[dict, np.ndarray, np.ndarray]:
    """Pass 2 (the face fit over the take) and the merge: lost frames filled, the body smoothed, the
    head rotation from the face, the world frame on the floor.  ``offline``: the body tracked offline
    (its poses and the same before the smoothing; None: the first pass's live poses).  Returns
    ``params.npz``'s arrays and the frames with a face fit and with a person."""
    body, face_model, cam_c = models.body, models.face, rig.color
    lm_ok = np.array([bool(s["lm_ok"]) for s in states])
    body_ok = np.array([bool(s["body_ok"]) for s in states])
    if not body_ok.any():
        raise InputError(sess.depth, "no person found in any depth frame")
    landmarks = np.stack([s["landmarks"] for s in states])
    T_g = np.stack([s["T_g"] for s in states])
    R_guess = np.stack([s["R_guess"] for s in states])
    if lm_ok.sum() == 0:
        raise InputError(sess.face_video, "no face found in any frame (landmarks failed everywhere)")
    face_fits, face_ok = fit_faces(face_model, cam_c, landmarks, lm_ok, T_g, R_guess, c_face, cfg, timer, use_prior=True)
    color_only = None
    if cfg.compare_color_only:
        color_only, _ = fit_faces(face_model, cam_c, landmarks, lm_ok, T_g, R_guess, c_face, cfg, timer,
                                  use_prior=False, stage="face fit (colour only)")
    with timer("merge"):
        F = len(states)
        q_live_frames, body_filled = fill_vectors(np.stack([s["q"] for s in states]), body_ok)
        q_live = smooth_poses(q_live_frames, cfg.body_smoothing_frames)
        q_body, q_body_frames = (q_live, q_live_frames) if offline is None else offline
        if not face_ok.any():
            raise InputError(sess.face_video, "no frame with a usable face fit")
        R_face, face_filled = fill_rotations(np.stack([f["R"] for f in face_fits]), face_ok)
        T_face, _ = fill_vectors(np.stack([f["T"] for f in face_fits]), face_ok)
        W_exp, _ = fill_vectors(np.stack([f["w_exp"] for f in face_fits]), face_ok)
        with torch.no_grad():
            bs = face_model.blendshape_weights(torch.from_numpy(W_exp).float())
        blend = bs.double().numpy() if bs is not None else np.zeros((F, 0))
        merged = merge_head_rotation(body, q_body, R_face, rig.depth_from_color)
        floor_np = next((s["floor"] for s in reversed(states) if np.all(np.isfinite(s["floor"]))), None)
        if floor_np is not None:
            W2C = world_from_camera(floor_np[:3], floor=FloorPlane(floor_np[:3], float(floor_np[3])))
        else:
            W2C = world_from_camera(np.array([0.0, -1.0, 0.0]), height_hint_m=1.0)
        q_world = world_poses(body, merged.q, W2C)
        # The character at the world origin, its feet on or above the floor (hcap.outputs.placement).
        W2C, q_world = centre_on_origin(W2C, body, q_world)
        # (no floor seen in the depth: the height is a guess, and no floor is enforced)
        q_world, contact = keep_feet_above_floor(body, q_world, floor_y=0.0 if floor_np is not None else -np.inf)
        w_id = face_fits[int(np.flatnonzero(face_ok)[0])]["w_id"]
        # The face on the head (for the glb): the median placement of the face in the head's frame.
        fih = face_in_head(body, merged.q, R_face, T_face, face_ok, rig.depth_from_color)
    params = dict(
        times_s=t_k[:F], face_frame=f_idx[:F], q_depth=merged.q, q_depth_body=q_body, q_depth_body_per_frame=q_body_frames,
        q_depth_body_live=q_live, q_world=q_world, world_from_camera=W2C, head_global_depth=merged.head_global,
        head_global_depth_body=merged.head_global_body, face_R=R_face, face_T=T_face, w_id=np.asarray(w_id), w_exp=W_exp,
        blendshapes=blend, expression_names=np.array(face_model.expression_names or []), landmarks=landmarks, T_g=T_g,
        P_depth=np.stack([s["P_depth"] for s in states]), face_lost=face_filled, body_lost=body_filled,
        landmarks_lost=~lm_ok, face_rmse_px=np.array([f["rmse_px"] for f in face_fits]),
        body_icp_rms_m=np.array([float(s["icp_rms_m"]) for s in states]), depth_from_color=rig.depth_from_color,
        K_color=cam_c.K, K_depth=rig.depth.K, joint_names=np.array(body.joint_names), face_in_head=fih,
        frame_seconds=np.stack([s["seconds"] for s in states]), frame_stages=np.array(FRAME_STAGES),
        floor_lowest_before_m=contact.lowest_before_m, floor_foot_turn_deg=contact.foot_turn_deg,
        floor_lift_m=contact.lift_m,
    )
    if color_only is not None:
        params["face_R_color_only"] = np.stack([f["R"] for f in color_only])
        params["face_T_color_only"] = np.stack([f["T"] for f in color_only])
        params["face_ok_color_only"] = np.array([f["ok"] for f in color_only])
        params["w_exp_color_only"] = np.stack([f["w_exp"] for f in color_only])
        params["w_id_color_only"] = color_only[int(np.flatnonzero(params["face_ok_color_only"])[0])]["w_id"] \
            if params["face_ok_color_only"].any() else np.asarray(w_id)
    return params, face_ok, body_ok


def _summary(params: dict, face_ok: np.ndarray, resumed_from: int, fps_k: float, clock, calib_info: dict,
             timer: StageTimer, total: float) -> dict:
    """``summary.json``: the take's counts, clock, calibration, fit quality and speed."""
    F = len(params["times_s"])
    # The per-frame work: pass 1's wall time (its stages overlap) plus the face fit and the merge.
    per_frame = sum(v for k, v in timer.seconds.items() if k in ("pass 1 (wall)", "body passes", "face fit", "merge"))
    return {
        "frames": F, "resumed_from": resumed_from, "face_lost_frames": int(params["face_lost"].sum()),
        "body_lost_frames": int(params["body_lost"].sum()), "landmark_lost_frames": int(params["landmarks_lost"].sum()),
        "fps_kinect": fps_k, "sync_offset_s": float(getattr(clock, "offset_s", np.nan)),
        "sync_rate": float(getattr(clock, "rate", 1.0)), "calibration": calib_info,
        "face_rmse_px_median": float(np.nanmedian(np.where(face_ok, params["face_rmse_px"], np.nan))),
        "seconds_total": total, "fps_total": F / total if total > 0 else float("nan"),
        "fps_per_frame_stages": F / per_frame if per_frame > 0 else float("nan"),
        "stage_seconds": {k: round(v, 4) for k, v in timer.seconds.items()},
    }
