"""``hcap capture SESSION --out OUT``: a recorded session -> an animated avatar.

The pipeline (each stage a plain function or a call into its part of hcap, composed by :func:`capture`):

1. **sync** (:func:`hcap.sync.synchronize`): the face video and the Kinect's colour stream by their
   flashes, giving ``t_kinect = rate · t_face + offset`` (or a known map from ``session.toml``);
2. **calibration** (:func:`hcap.calib.calibrate_rig` on the chessboard pairs, or a ready ``rig.json``);
   the rig's cameras are rescaled to the recordings' image sizes when the views were taken at another;
3. per depth frame (**pass 1**, checkpointed frame by frame): the person and the head centre
   P_depth (:func:`hcap.body.depth.segment_person`; the floor found once), the body fit
   (:class:`hcap.body.tracking.BodyTracker`, warm-started), and the face frame closest in time: its
   68 landmarks (:class:`hcap.face.landmarks.LandmarkDetector`) tracked from the previous frame's
   shape, re-detected on loss in the region where the depth head centre projects into the colour
   camera (the mean face placed at T_g = M⁻¹ · P_depth, turned as the body's head);
4. **face fit** (pass 2, :class:`hcap.face.fitting.FaceTracker`): the identity from keyframes, then each
   frame warm-started with the depth translation prior T_g;
5. lost frames (no person, no face, a failed fit) are **flagged and interpolated**
   (:mod:`hcap.merge`), never dropped;
6. **merge**: the head joint's rotation becomes R_c→d · R_color (:func:`hcap.merge.merge_head_rotation`);
7. **exports** (:mod:`hcap.outputs`): ``capture.bvh``, ``expressions.csv``, ``params.npz``,
   ``capture.glb``, ``report.html`` with overlay videos, ``frames.csv`` (the per-frame flags).

A stopped run resumes from its last finished frame: pass 1 writes one small npz per frame into
``OUT/.state`` (atomically), and ``sync.json``/``rig.json`` are reused.  The face fit and the exports
are cheap and are redone.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from hcap.camera import Camera, Rig
from hcap.errors import InputError

log = logging.getLogger(__name__)

STATE_VERSION = 4   # 2: a frame's state holds the tracked body pose q_track beside the reported q;
#                     3: and the body sequence's history (BodySequence.history) after the frame;
#                     4: the sequence's whole state instead (BodySequence.state: its recent fits and the
#                        tracker's point sampling too) and the person's silhouette, so that a resumed
#                        run gives the uninterrupted run's result
#: The per-frame stages of pass 1, timed frame by frame (params.npz ``frame_seconds``).
FRAME_STAGES = ("depth: person + head", "body fit", "decode face", "landmarks")


@dataclass
class CaptureConfig:
    """Settings of ``hcap capture`` (``configs/capture.toml`` mirrors these defaults)."""

    face_model: str = "default"
    body_model: str = "default"
    landmark_model: str = "default"
    # The shipped CMU pose prior for E_prior; "" for none.
    pose_prior: str = "default"
    # A tracked landmark shape is kept while its similarity-aligned residual to the mean shape
    # stays below this.  The detector's own tracker uses 0.15 (~3x the residual of correct fits on
    # 300-W); a correct shape of a head turned 30 degrees scores up to ~0.25 (measured on simulated
    # sessions), and the ROI and fit-RMSE checks catch what this lets through.
    landmark_max_residual: float = 0.25
    # ... and while its centre stays within this many face sizes of where the mean face placed at
    # the depth head centre projects, at a size within this factor of that face's: a shape that
    # drifted off the head (or collapsed) is lost even when it looks like a face.  The depth head
    # centre is good to a few cm (a fifth of a face) and the body's head rotation to ~25 degrees.
    landmark_max_offset: float = 0.35
    landmark_max_scale: float = 1.4
    # Grey-level standard deviation a face's landmark region must show (8-bit levels): a blank wall
    # has ~2 (sensor noise), a face well over 15.
    min_face_contrast: float = 8.0
    # Also re-detect every this many frames (0: only when the tracked shape is lost).
    redetect_every: int = 0
    # Re-detection runs the landmark model's own face detector in the ROI grown this many times
    # (the head's projection is known to a few centimetres; 0 disables it).
    roi_search: float = 3.0
    # ... on a copy scaled so the expected face is this many pixels wide (0: full resolution): above
    # the HOG detector's 80 px window (at 64 px it missed 7 of 80 real 300-W faces, which fell back to
    # Haar boxes: 5.46 % NME against 5.04 % at 96 px), while a long-focus face is 100-200 px wide
    # (on those 80 faces: 9.3 ms a search at full size, 3.8 ms at 96 px, 2.1 ms at 64 px).
    roi_face_px: float = 96.0
    # A face fit whose reprojection RMSE exceeds this (pixels) is treated as lost.
    face_max_rmse_px: float = 6.0
    # Refits of a frame with the translation prior re-placed by its fitted rotation (needed when
    # the face model's origin lies far from its head centre, as the default model's does).
    prior_refits: int = 3
    # Also fit every face without the depth prior (colour only), for the comparison of the method.
    compare_color_only: bool = False
    # Segment the depth frames in a worker process (hcap.body.depth.SegmentWorker), ahead of the
    # body fit, on the second core (the same segments: tested).  Until session 11 a second thread
    # did this: it gained 10-15 % of pass 1 at load 3, but beside the fit's many small torch ops
    # (which hold the GIL between them) the forward tracker's frames took longer than segmenting in
    # turn (benchmarks/bench_body_track.py, session 11); the process gains ~10 %.
    prefetch_depth: bool = True
    # Limb re-seeding in the body fit (hcap.body.tracking.BodyTracker.reseed_limbs): brings back lost
    # arms and legs (the demo session's body MPJPE 57.3 -> 46.0 mm) at ~100 ms a try; on the demo
    # session it tries on ~10 of 89 frames, and benchmarks/bench_capture.py fell from 20-23 to
    # 14-16 frames/s per frame, around the capture's 15 frames/s target: off by default for that
    # reason (hcap body track has it on). A lost body is found again either way, and the first
    # frame is always re-seeded.
    body_reseed: bool = False
    # The body poses of the take smoothed over time before the merge (hcap.body.tracking.smooth_poses,
    # a Gaussian of this many frames; 0: off), as hcap body track does: the capture has the whole
    # recording.  On the body tracker's 23 dev windows 1 frame gave 49.4 -> 48.4 mm.
    body_smoothing_frames: float = 1.0
    # Write the overlay videos (face landmarks + model on the face video, model on depth).
    overlays: bool = True
    # onnxruntime threads of the landmark detector.
    threads: int = 1


# -- small stages --------------------------------------------------------------------------------
def world_from_camera(up: np.ndarray, height_hint_m: float | None = None, floor=None) -> np.ndarray:
    """(4, 4) rigid map from depth-camera space to a Y-up world: y along the floor's normal, z
    towards the camera (horizontal), the origin on the floor below the camera (or at the camera when
    there is no floor).  BVH and glTF consumers expect Y up.

    Example:
        >>> M = world_from_camera(np.array([0.0, -1.0, 0.0]))
        >>> (M[:3, :3] @ [0.0, -1.0, 0.0]).round(6).tolist(), (M[:3, :3] @ [0.0, 0.0, 1.0]).round(6).tolist()
        ([0.0, 1.0, 0.0], [0.0, 0.0, -1.0])
    """
    y = np.asarray(up, dtype=np.float64)
    y = y / np.linalg.norm(y)
    fwd = np.array([0.0, 0.0, 1.0])
    z = -(fwd - (fwd @ y) * y)
    if np.linalg.norm(z) < 1e-6:
        z = np.array([0.0, 1.0, 0.0]) - y[1] * y
    z /= np.linalg.norm(z)
    x = np.cross(y, z)
    M = np.eye(4)
    M[:3, :3] = np.stack([x, y, z])
    if floor is not None:
        # The camera centre (origin) is floor.offset above the plane n·x + d = 0.
        M[:3, 3] = [0.0, float(floor.offset), 0.0]
    elif height_hint_m is not None:
        M[:3, 3] = [0.0, float(height_hint_m), 0.0]
    return M


def world_poses(body, q_camera: np.ndarray, world_from_cam: np.ndarray) -> np.ndarray:
    """Poses (F, D) re-expressed from depth-camera space in the world frame (only the root changes)."""
    from hcap.body.lbs import pose_in_camera

    return pose_in_camera(q_camera, body.rest_joints[0].double().numpy(), world_from_cam)


def fit_rig_to_images(rig: Rig, color_size: tuple[int, int], depth_size: tuple[int, int], source: str) -> Rig:
    """The rig with its cameras rescaled to the recordings' sizes (views taken at another resolution
    of the same sensor, e.g. a Kinect's 640x480 colour/IR against its 320x240 depth)."""

    def fit(cam: Camera, size, what):
        if tuple(cam.size) == tuple(size):
            return cam
        ar_cam, ar_img = cam.size[0] / cam.size[1], size[0] / size[1]
        if abs(ar_cam - ar_img) > 0.01:
            raise InputError(source, f"the {what} camera was calibrated at {cam.size[0]}x{cam.size[1]} but the "
                                     f"recording is {size[0]}x{size[1]} (another aspect ratio)")
        log.info("%s camera: calibrated at %dx%d, recording %dx%d: intrinsics rescaled", what, *cam.size, *size)
        return cam.scaled(tuple(size))

    return Rig(fit(rig.color, color_size, "colour"), fit(rig.depth, depth_size, "depth"), rig.depth_from_color,
               rig.stereo_rms_px, rig.extra)


class FaceFrames:
    """Random-ish access to a face recording for non-decreasing frame indices (decodes forward)."""

    def __init__(self, source):
        self.source = source
        self._it = iter(source)
        self._frame = None

    def __len__(self) -> int:
        return len(self.source)

    def get(self, index: int):
        if index < 0 or index >= len(self.source):
            return None
        if self._frame is not None and self._frame.index > index:
            self._it = iter(self.source)  # went back (resume): start again
            self._frame = None
        while self._frame is None or self._frame.index < index:
            try:
                self._frame = next(self._it)
            except StopIteration:
                return None
        return self._frame.image


def face_frame_index(t_kinect: np.ndarray, clock, face_source) -> np.ndarray:
    """Index (F,) of the face frame nearest in time to each Kinect time (−1 outside the recording)."""
    t_face = np.asarray(clock.b_to_a(np.asarray(t_kinect, dtype=np.float64)))
    n = len(face_source)
    if face_source.timestamps is not None:
        ts = np.asarray(face_source.timestamps[:n])
        j = np.clip(np.searchsorted(ts, t_face), 1, n - 1)
        idx = np.where(np.abs(ts[j - 1] - t_face) <= np.abs(ts[j] - t_face), j - 1, j)
        period = np.median(np.diff(ts)) if n > 1 else 1.0
        inside = (t_face >= ts[0] - period / 2) & (t_face <= ts[-1] + period / 2)
    else:
        fps = face_source.fps
        idx = np.round(t_face * fps).astype(np.int64)
        inside = (idx >= 0) & (idx < n)
    return np.where(inside, idx, -1).astype(np.int64)


@dataclass
class KnownClock:
    """A clock map given in ``session.toml`` (``t_kinect = rate · t_face + offset_s``)."""

    offset_s: float
    rate: float = 1.0

    def b_to_a(self, t_b):
        return (np.asarray(t_b, dtype=np.float64) - self.offset_s) / self.rate


def project_face_landmarks(lm3: np.ndarray, R: np.ndarray, T: np.ndarray, camera: Camera) -> np.ndarray:
    """Pixels (68, 2) of model landmarks (68, 3) at pose (R, T) in ``camera``."""
    return camera.project(np.asarray(lm3) @ np.asarray(R).T + np.asarray(T))


# -- the capture -------------------------------------------------------------------------------
@dataclass
class CaptureResult:
    """What :func:`capture` produced."""

    out: Path
    summary: dict
    params: dict = field(repr=False)


class _Timer:
    def __init__(self):
        self.seconds: dict[str, float] = {}
        self.last: dict[str, float] = {}

    def add(self, stage: str, dt: float) -> None:
        self.seconds[stage] = self.seconds.get(stage, 0.0) + dt
        self.last[stage] = dt

    def __call__(self, stage: str):
        timer = self

        class _Ctx:
            def __enter__(self):
                self.t = time.perf_counter()

            def __exit__(self, *exc):
                timer.add(stage, time.perf_counter() - self.t)
                return False

        return _Ctx()


def _load_stage(what: str, loader):
    """Load an upstream part; a missing part is reported as that stage being unavailable."""
    try:
        return loader()
    except (ImportError, AttributeError) as exc:
        raise InputError(what, f"stage unavailable: {exc}") from None


def _sync(session, face_src, kinect_color_src, out: Path, timer: _Timer, resume: bool):
    from hcap.sync import synchronize
    from hcap.sync.api import SyncResult

    if session.sync_offset_s is not None:
        log.info("sync: known clock map from session.toml (offset %.4f s, rate %.6f)", session.sync_offset_s, session.sync_rate)
        return KnownClock(session.sync_offset_s, session.sync_rate), None
    with timer("sync"):
        res: SyncResult = synchronize(face_src, kinect_color_src)
    res.save(out / "sync.json")
    try:
        from hcap.sync.plot import plot_sync

        plot_sync(res, out / "sync.png")
    except ImportError:  # matplotlib is optional
        log.warning("matplotlib not installed: no sync plot")
    log.info("sync: t_kinect = %.6f t_face %+.4f s (%d flashes matched)", res.rate, res.offset_s, len(res.matched))
    return res, res


def _rig(session, out: Path, timer: _Timer) -> tuple[Rig, dict]:
    if session.rig is not None:
        return Rig.load(session.rig), {"source": str(session.rig)}
    calib = _load_stage("calibration (hcap.calib)", lambda: __import__("hcap.calib", fromlist=["calibrate_rig"]).calibrate_rig)
    depth_cam = Camera.load(session.depth_intrinsics) if session.depth_intrinsics else None
    with timer("calibration"):
        res = calib(session.calib_color, session.calib_depth, session.board, session.square_m, depth_camera=depth_cam,
                    color_source=str(session.calib_color[0].parent), depth_source=str(session.calib_depth[0].parent))
    res.rig.save(out / "rig.json")
    return res.rig, {"baseline_mm": res.stereo.baseline_m * 1000.0, "stereo_rms_px": res.rig.stereo_rms_px,
                     "views": len(res.views), "dropped": list(res.dropped)}


def _state_path(out: Path, k: int) -> Path:
    return out / ".state" / f"frame_{k:06d}.npz"


# The arrays pass 1 writes into each frame's state (and a resumed run reads back).
# Beside them the body's BodySequence.state, its keys prefixed "body_".
STATE_KEYS = ("q", "q_track", "previous_mask", "body_ok", "icp_rms_m", "landmarks", "lm_ok", "track_conv", "redetected",
              "P_depth", "T_g", "R_guess", "floor", "seconds")


def _read_states(out: Path, n: int, signature: str, pose_dim: int, depth_hw: tuple) -> list[dict]:
    """The consecutive finished frames of an earlier run with the same inputs and settings (up to the
    first missing or unusable one, which is warned about: the run restarts there).  ``pose_dim``: the
    body's; ``depth_hw``: the depth frames' (height, width)."""
    from hcap.body.depth import saved_silhouette_problem
    from hcap.body.track import BodySequence
    from hcap.io.arrays import read_npz

    sig = out / ".state" / "run.json"
    if not sig.is_file() or json.loads(sig.read_text()).get("signature") != signature:
        return []
    states = []
    for k in range(n):
        p = _state_path(out, k)
        if not p.is_file():
            break
        try:
            st = read_npz(p, "a capture frame's state",
                          required=(*STATE_KEYS, *("body_" + k for k in BodySequence.STATE_KEYS)))
        except InputError as exc:   # truncated, corrupt or incomplete: that frame is done again
            log.warning("%s; resuming before it", exc)
            break
        why = (BodySequence.check_state({k: st["body_" + k] for k in BodySequence.STATE_KEYS}, pose_dim)
               or saved_silhouette_problem(st["previous_mask"], depth_hw))
        if why is not None:
            log.warning("%s: the body's state: %s; resuming before it", p, why)
            break
        states.append(st)
    return states


def capture(session, out: str | os.PathLike, config: CaptureConfig | None = None, resume: bool = True,
            progress: bool = True, max_frames: int | None = None, detector=None) -> CaptureResult:
    """Run the whole pipeline on a session (a :class:`hcap.session.Session` or its folder) into ``out``.

    ``detector``: a landmark detector with :class:`hcap.face.landmarks.LandmarkDetector`'s ``fit``,
    ``box_from_points`` and ``shape_residual`` (default: ``LandmarkDetector(config.landmark_model)``).

    Returns:
        :class:`CaptureResult` with the summary (also in ``OUT/summary.json``) and the arrays of
        ``params.npz``.

    Raises:
        InputError: bad or missing inputs, or an upstream stage that is unavailable.
    """
    cfg = config or CaptureConfig()
    if not cfg.prefetch_depth:
        return _capture(session, out, cfg, resume, progress, max_frames, detector, None)
    from hcap.body.depth import SegmentWorker

    # The depth worker's process starts now, its interpreter and imports (~0.5 s) beside the sync
    # and calibration; it gets its take when pass 1 begins.
    with SegmentWorker() as depth_worker:
        return _capture(session, out, cfg, resume, progress, max_frames, detector, depth_worker)


def _capture(session, out, cfg: CaptureConfig, resume: bool, progress: bool, max_frames: int | None, detector,
             depth_worker) -> CaptureResult:
    """:func:`capture` with its depth worker (None: the depth segmented in turn)."""
    from tqdm import tqdm

    from hcap.io import open_depth, open_frames, save_npz_atomic
    from hcap.io.atomic import write_text_atomic
    from hcap.session import Session, load_session

    t_start = time.perf_counter()
    sess = session if isinstance(session, Session) else load_session(session)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / ".state").mkdir(exist_ok=True)
    timer = _Timer()
    # The per-frame problems are small (a few hundred unknowns): one thread is fastest, and with
    # more, idle-spinning threads fight over the cores of a loaded machine.
    torch.set_num_threads(1)

    # Models of the parts (loaded first: a missing part fails before any work).
    from hcap.body.depth import face_translation_prior
    from hcap.body.model import SkinnedBody

    body = SkinnedBody.load(cfg.body_model)
    face_mod = _load_stage("face model (hcap.face.model)", lambda: __import__("hcap.face.model", fromlist=["x"]))
    face_model = face_mod.BilinearFaceModel.load(cfg.face_model)
    fitting = _load_stage("face fit (hcap.face.fitting)", lambda: __import__("hcap.face.fitting", fromlist=["x"]))
    lmk = _load_stage("landmarks (hcap.face.landmarks)", lambda: __import__("hcap.face.landmarks", fromlist=["x"]))
    if detector is None:
        detector = lmk.LandmarkDetector(cfg.landmark_model, threads=cfg.threads)
    tracking = _load_stage("body tracking (hcap.body.track)", lambda: __import__("hcap.body.track", fromlist=["x"]))
    prior = None
    if cfg.pose_prior:
        from hcap.body.energies import PosePriorEnergy
        from hcap.body.prior import PosePrior

        p = PosePrior.load(cfg.pose_prior)
        p.check_body(body)
        prior = PosePriorEnergy.from_pose_prior(p)

    # Streams.
    face_src = open_frames(sess.face_video, fps=sess.face_fps, timestamps=sess.face_timestamps)
    depth_src = open_depth(sess.depth, scale_m=sess.depth_scale_m, fps=sess.kinect_fps, timestamps=sess.kinect_timestamps)
    if face_src.fps is None and face_src.timestamps is None:
        raise InputError(sess.face_video, "frame rate unknown: give [face] fps or timestamps in session.toml")
    kinect_color = None
    if sess.kinect_color is not None and sess.sync_offset_s is None:
        kinect_color = open_frames(sess.kinect_color, fps=sess.kinect_fps, timestamps=sess.kinect_timestamps)
    if depth_src.fps is None and depth_src.timestamps is None:
        if kinect_color is not None and kinect_color.fps:
            depth_src.fps = kinect_color.fps
        else:
            raise InputError(sess.depth, "frame rate unknown: give [kinect] fps or timestamps in session.toml")
    n = len(depth_src) if max_frames is None else min(len(depth_src), int(max_frames))

    clock, sync_result = _sync(sess, face_src, kinect_color, out, timer, resume)
    rig, calib_info = _rig(sess, out, timer)
    first_depth = depth_src.read(0)
    color_size = _source_size(face_src)
    rig = fit_rig_to_images(rig, color_size, (first_depth.shape[1], first_depth.shape[0]), str(sess.root))
    cam_d, cam_c = rig.depth, rig.color
    t_k = np.array([depth_src.time_of(k) for k in range(n)], dtype=np.float64)
    f_idx = face_frame_index(t_k, clock, face_src)

    from hcap.merge import FACE_TO_HEAD

    c_face = face_model.head_centre()  # the head centre in face-model coordinates (T_g's point)
    with torch.no_grad():
        lm_mean3 = face_model.landmarks(face_model.id_mean[None], face_model.exp_mean[None])[0].double().numpy()
    R_cd = rig.depth_from_color[:3, :3]
    head_j = body.joint_index("Head")

    signature = json.dumps({"v": STATE_VERSION, "session": str(sess.root), "depth": str(sess.depth), "n": n,
                            "face": str(sess.face_video), "cfg": _cfg_dict(cfg),
                            "rig": np.round(rig.depth_from_color, 9).tolist(), "f_idx": f_idx.tolist()}, sort_keys=True)
    states = _read_states(out, n, signature, body.pose_dim, cam_d.size[::-1]) if resume else []
    resumed_from = len(states)
    if states:
        log.info("resuming at frame %d of %d", len(states), n)
    else:
        for p in (out / ".state").glob("frame_*.npz"):
            p.unlink()
    write_text_atomic(out / ".state" / "run.json", json.dumps({"signature": signature}) + "\n")

    # -- pass 1: per depth frame: person, head centre, body fit, landmarks --------------------
    tracker = tracking.BodyTracker(body, cam_d, prior=prior)
    faces = FaceFrames(face_src)
    floor = None
    pts_prev = None
    track_conv = np.full(3, np.nan)  # (offset x, offset y, scale) of the detector's box on this face
    for s in states:
        track_conv = s["track_conv"]
        pts_prev = s["landmarks"] if bool(s["lm_ok"]) else None
    # The first body fit is re-seeded either way (once a take; from the rest pose a raised arm
    # stays by the body); later frames when body_reseed is on.  A resumed run goes on from the
    # sequence's state as the last finished frame left it (the poses, the re-seeding schedule and
    # the tracker's point sampling: the uninterrupted run's fits).
    if states:
        body_seq = tracking.BodySequence.from_state(
            tracker, {k: states[-1]["body_" + k] for k in tracking.BodySequence.STATE_KEYS}, reseed=cfg.body_reseed)
    else:
        body_seq = tracking.BodySequence(tracker, reseed=cfg.body_reseed)
    if states and "floor" in states[-1] and np.all(np.isfinite(states[-1]["floor"])):
        from hcap.body.depth import FloorPlane

        fl = states[-1]["floor"]
        floor = FloorPlane(fl[:3], float(fl[3]))
    # The depth frames in order, each cut with the previous frame's segment (a person cut in two by a
    # depth jump is re-joined) and the floor held once known, with the tracker's own preprocessing
    # settings (it reads no depth normals, so none are computed): with prefetch_depth in a worker
    # process, ahead of the body fit on this one; the same segments either way (tested).  A resumed
    # run cuts its first frame with the silhouette its last finished frame saved.
    from hcap.body.depth import previous_person, segment_take

    previous = None
    if states:
        k = len(states) - 1
        previous = previous_person(depth_src.files[k], cam_d, tracker.config.depth, states[-1]["previous_mask"], k)
    take = (depth_src.files, cam_d, tracker.config.depth, floor, previous, range(len(states), n))
    depth_frames = segment_take(*take) if depth_worker is None else depth_worker.submit(*take)
    t_pass1 = time.perf_counter()
    bar = tqdm(range(len(states), n), desc="capture", unit="frame", disable=not progress, initial=len(states), total=n)
    try:
        for k in bar:
            st: dict[str, np.ndarray] = {}
            frame = next(depth_frames)
            seg = frame.segment
            if seg is None:
                log.info("frame %d: %s", k, frame.no_person)
            floor = seg.floor if seg is not None and seg.floor is not None else floor
            timer.add("depth: person + head", frame.seconds)
            with timer("body fit"):
                if seg is not None:
                    fit = body_seq.step(seg)
                    st.update(q=fit.estimate, q_track=fit.q, body_ok=np.array(True), icp_rms_m=np.array(fit.icp_rms_m))
                else:
                    # no person: the last pose held (NaN before the first), not counted as a frame
                    nan = np.full(body.pose_dim, np.nan)
                    st.update(q=nan if body_seq.last_estimate is None else body_seq.last_estimate,
                              q_track=nan if body_seq.q_prev is None else body_seq.q_prev, body_ok=np.array(False),
                              icp_rms_m=np.array(np.nan))
                # (what a resumed run goes on from)
                st.update({"body_" + k: v for k, v in body_seq.state().items()})
                st["previous_mask"] = seg.mask if seg is not None else np.zeros((0, 0), bool)
            P_depth = seg.head_center if seg is not None else np.full(3, np.nan)
            T_g = face_translation_prior(P_depth, rig) if seg is not None else np.full(3, np.nan)
            # The body's head orientation as the colour camera would see it: the ROI's guess of R.
            if np.all(np.isfinite(st["q"])):
                from hcap.merge import global_rotations

                G = global_rotations(body, st["q"][None])[0, head_j]
                R_guess = R_cd.T @ G @ FACE_TO_HEAD
            else:
                R_guess = np.eye(3)
            T_face_g = T_g - R_guess @ c_face
            with timer("decode face"):
                img = faces.get(int(f_idx[k])) if f_idx[k] >= 0 else None
            pts, lm_ok, redetected = None, False, False
            with timer("landmarks"):
                if img is not None:
                    gray = lmk.to_gray_u8(img)
                    expected = None
                    if np.all(np.isfinite(T_g)) and T_g[2] > 0:
                        expected = project_face_landmarks(lm_mean3, R_guess, T_face_g, cam_c)
                    periodic = cfg.redetect_every > 0 and k % cfg.redetect_every == 0
                    if pts_prev is not None and not periodic:
                        box = _tracking_box(detector, pts_prev, track_conv)
                        cand = _fit_landmarks(detector, gray, box, pts_prev)
                        lm_ok = _landmarks_ok(detector, cand, gray, expected, cfg)
                        pts = cand if lm_ok else None
                    if not lm_ok and expected is not None:
                        roi = detector.box_from_points(expected).astype(np.float32)
                        # The model's own face detector inside the ROI gives boxes of its training
                        # convention; the ROI box itself (the convention applied to the projected mean
                        # face) is the fallback when it finds nothing there.
                        found = _boxes_in_roi(detector, gray, roi, cfg)
                        for box in found + [roi]:
                            cand = _fit_landmarks(detector, gray, box, None)
                            lm_ok = _landmarks_ok(detector, cand, gray, expected, cfg)
                            if lm_ok:
                                break
                        pts = cand if lm_ok else None
                        redetected = True
                        # Track with boxes placed as the detector placed this one (the convention
                        # measured on this face), or the model's stored convention after a fallback.
                        track_conv = np.full(3, np.nan)
                        if lm_ok and found and box is found[0]:
                            from hcap.face.face_detect import box_relative_to_landmarks

                            off, sc = box_relative_to_landmarks(box, pts)
                            track_conv = np.array([off[0], off[1], sc])
            pts_prev = pts
            st.update(landmarks=pts if pts is not None else np.full((68, 2), np.nan), lm_ok=np.array(lm_ok),
                      track_conv=track_conv,
                      redetected=np.array(redetected), P_depth=P_depth, T_g=T_g, R_guess=R_guess,
                      floor=np.r_[floor.normal, floor.offset] if floor is not None else np.full(4, np.nan))
            st["seconds"] = np.array([timer.last.get(name, 0.0) for name in FRAME_STAGES])
            save_npz_atomic(_state_path(out, k), compressed=False, **st)
            states.append(st)
    finally:
        bar.close()
        if depth_worker is not None:
            depth_worker.close()   # (also when a frame fails: the worker may be waiting to hand over more)
    timer.add("pass 1 (wall)", time.perf_counter() - t_pass1)
    if not states:
        raise InputError(sess.depth, "no depth frames")

    # -- pass 2: the face fit with the depth prior ----------------------------------------------
    lm_ok = np.array([bool(s["lm_ok"]) for s in states])
    body_ok = np.array([bool(s["body_ok"]) for s in states])
    if not body_ok.any():
        raise InputError(sess.depth, "no person found in any depth frame")
    landmarks = np.stack([s["landmarks"] for s in states])
    T_g = np.stack([s["T_g"] for s in states])
    R_guess = np.stack([s["R_guess"] for s in states])
    if lm_ok.sum() == 0:
        raise InputError(sess.face_video, "no face found in any frame (landmarks failed everywhere)")
    face_fits, face_ok = _fit_faces(fitting, face_model, cam_c, landmarks, lm_ok, T_g, R_guess, c_face, cfg, timer,
                                    use_prior=True)
    color_only = None
    if cfg.compare_color_only:
        color_only, _ = _fit_faces(fitting, face_model, cam_c, landmarks, lm_ok, T_g, R_guess, c_face, cfg, timer,
                                   use_prior=False, stage="face fit (colour only)")

    # -- fill lost frames, merge ----------------------------------------------------------------
    from hcap.merge import fill_rotations, fill_vectors, merge_head_rotation

    with timer("merge"):
        F = len(states)
        q_body = np.stack([s["q"] for s in states])
        q_body, body_filled = fill_vectors(q_body, body_ok)
        q_body_frames = q_body
        q_body = tracking.smooth_poses(q_body, cfg.body_smoothing_frames)
        if not face_ok.any():
            raise InputError(sess.face_video, "no frame with a usable face fit")
        R_face = np.stack([f["R"] for f in face_fits])
        T_face = np.stack([f["T"] for f in face_fits])
        W_exp = np.stack([f["w_exp"] for f in face_fits])
        R_face, face_filled = fill_rotations(R_face, face_ok)
        T_face, _ = fill_vectors(T_face, face_ok)
        W_exp, _ = fill_vectors(W_exp, face_ok)
        with torch.no_grad():
            bs = face_model.blendshape_weights(torch.from_numpy(W_exp).float())
        blend = bs.double().numpy() if bs is not None else np.zeros((F, 0))
        merged = merge_head_rotation(body, q_body, R_face, rig.depth_from_color)
        floor_np = next((s["floor"] for s in reversed(states) if np.all(np.isfinite(s["floor"]))), None)
        if floor_np is not None:
            from hcap.body.depth import FloorPlane

            W2C = world_from_camera(floor_np[:3], floor=FloorPlane(floor_np[:3], float(floor_np[3])))
        else:
            W2C = world_from_camera(np.array([0.0, -1.0, 0.0]), height_hint_m=1.0)
        q_world = world_poses(body, merged.q, W2C)
        from scipy.spatial.transform import Rotation

        w_id = face_fits[int(np.flatnonzero(face_ok)[0])]["w_id"]
        # The face on the head (for the glb): the median placement of the face in the head's frame.
        from hcap.body.lbs import axis_angle_to_matrix, forward_kinematics, split_pose

        with torch.no_grad():
            tq, aa = split_pose(torch.from_numpy(merged.q), body.num_joints)
            Gh = forward_kinematics(axis_angle_to_matrix(aa), body.rest_joints.double(), body.parents, tq)[:, head_j].numpy()
        Mcol = np.tile(np.eye(4), (F, 1, 1))
        Mcol[:, :3, :3] = Rotation.from_rotvec(R_face).as_matrix()
        Mcol[:, :3, 3] = T_face
        fih = np.linalg.inv(Gh) @ rig.depth_from_color @ Mcol
        face_in_head = np.eye(4)
        face_in_head[:3, :3] = FACE_TO_HEAD
        face_in_head[:3, 3] = np.median(fih[face_ok, :3, 3], axis=0)

    fps_k = float(depth_src.measured_fps() or 30.0)
    times = t_k[:F] - t_k[0]
    face_rmse = np.array([f["rmse_px"] for f in face_fits])
    params = dict(
        times_s=t_k[:F], face_frame=f_idx[:F], q_depth=merged.q, q_depth_body=q_body, q_depth_body_per_frame=q_body_frames, q_world=q_world,
        world_from_camera=W2C, head_global_depth=merged.head_global, head_global_depth_body=merged.head_global_body,
        face_R=R_face, face_T=T_face, w_id=np.asarray(w_id), w_exp=W_exp, blendshapes=blend,
        expression_names=np.array(face_model.expression_names or []), landmarks=landmarks, T_g=T_g,
        P_depth=np.stack([s["P_depth"] for s in states]), face_lost=face_filled, body_lost=body_filled,
        landmarks_lost=~lm_ok, face_rmse_px=face_rmse, body_icp_rms_m=np.array([float(s["icp_rms_m"]) for s in states]),
        depth_from_color=rig.depth_from_color, K_color=cam_c.K, K_depth=cam_d.K, joint_names=np.array(body.joint_names),
        face_in_head=face_in_head, frame_seconds=np.stack([s["seconds"] for s in states]),
        frame_stages=np.array(FRAME_STAGES),
    )
    if color_only is not None:
        params["face_R_color_only"] = np.stack([f["R"] for f in color_only])
        params["face_T_color_only"] = np.stack([f["T"] for f in color_only])
        params["face_ok_color_only"] = np.array([f["ok"] for f in color_only])
        params["w_exp_color_only"] = np.stack([f["w_exp"] for f in color_only])
        params["w_id_color_only"] = color_only[int(np.flatnonzero(params["face_ok_color_only"])[0])]["w_id"] \
            if params["face_ok_color_only"].any() else np.asarray(w_id)

    # -- exports ----------------------------------------------------------------------------------
    from hcap.outputs import ReportData, face_morphs, write_capture_bvh, write_expressions_csv, write_glb, write_report

    with timer("exports"):
        save_npz_atomic(out / "params.npz", **params)
        write_capture_bvh(out / "capture.bvh", body, q_world, fps_k)
        write_expressions_csv(out / "expressions.csv", times, blend, face_model.expression_names or [],
                              Rotation.from_rotvec(R_face).as_matrix(), fps_k)
        _write_frames_csv(out / "frames.csv", times, f_idx[:F], face_filled, body_filled, ~lm_ok)
        morphs = face_morphs(face_model, w_id, blend, face_in_head) if face_model.expression_names else None
        write_glb(out / "capture.glb", body, q_world, fps_k, morphs)
    videos, stills = {}, {}
    if cfg.overlays:
        with timer("overlays"):
            videos, stills = _write_overlays(out, body, face_model, params, faces, face_src, depth_src, cam_c, cam_d, fps_k)
    total = time.perf_counter() - t_start
    # The per-frame work: pass 1's wall time (its stages overlap) plus the face fit and the merge.
    per_frame = sum(v for k2, v in timer.seconds.items() if k2 in ("pass 1 (wall)", "face fit", "merge"))
    summary = {
        "frames": F, "resumed_from": resumed_from, "face_lost_frames": int(face_filled.sum()), "body_lost_frames": int(body_filled.sum()),
        "landmark_lost_frames": int((~lm_ok).sum()), "fps_kinect": fps_k,
        "sync_offset_s": float(getattr(clock, "offset_s", np.nan)), "sync_rate": float(getattr(clock, "rate", 1.0)),
        "calibration": calib_info, "face_rmse_px_median": float(np.nanmedian(np.where(face_ok, face_rmse, np.nan))),
        "seconds_total": total, "fps_total": F / total if total > 0 else float("nan"),
        "fps_per_frame_stages": F / per_frame if per_frame > 0 else float("nan"),
        "stage_seconds": {k2: round(v, 4) for k2, v in timer.seconds.items()},
    }
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=2, default=float) + "\n")
    report = ReportData(
        title=f"hcap capture: {sess.root.name}", summary={k2: v for k2, v in summary.items() if not isinstance(v, dict)},
        times_s=times, face_rmse_px=np.where(face_ok, face_rmse, np.nan),
        body_icp_mm=np.where(body_ok, params["body_icp_rms_m"] * 1000, np.nan), face_lost=face_filled,
        body_lost=body_filled, stage_seconds=timer.seconds,
        sync_png=(out / "sync.png") if (out / "sync.png").is_file() else None, videos=videos, stills=stills)
    write_report(out / "report.html", report)
    log.info("capture: %d frames in %.1f s (%.1f fps); %d face and %d body frames lost (interpolated)", F, total,
             summary["fps_total"], summary["face_lost_frames"], summary["body_lost_frames"])
    return CaptureResult(out, summary, params)


# -- helpers of the passes -----------------------------------------------------------------------
def _cfg_dict(cfg: CaptureConfig) -> dict:
    import dataclasses

    d = dataclasses.asdict(cfg)
    d.pop("overlays", None)
    d.pop("compare_color_only", None)
    return d


def _source_size(src) -> tuple[int, int]:
    if hasattr(src, "size"):
        return tuple(src.size)
    img = src.read(0)
    return (img.shape[1], img.shape[0])




def _fit_landmarks(detector, gray: np.ndarray, box: np.ndarray, init) -> np.ndarray | None:
    from hcap.errors import InputError as _IE

    try:
        return detector.fit(gray, box[None], init=None if init is None else np.asarray(init)[None])[0]
    except _IE:
        return None  # the box left the image or became too small: the face is lost


def _tracking_box(detector, pts: np.ndarray, conv: np.ndarray) -> np.ndarray:
    """The box (4,) to track ``pts`` with: by the convention measured at the last detection, else
    the model's own."""
    if np.all(np.isfinite(conv)):
        from hcap.face.face_detect import BoxConvention, box_from_landmarks

        return box_from_landmarks(pts, BoxConvention(offset=(float(conv[0]), float(conv[1])), scale=float(conv[2]))).astype(np.float32)
    return detector.box_from_points(pts).astype(np.float32)


def _boxes_in_roi(detector, gray: np.ndarray, roi: np.ndarray, cfg: CaptureConfig) -> list[np.ndarray]:
    """Face boxes (at most one) the detector's own face detector finds in the ROI grown by
    ``cfg.roi_search``, nearest the ROI's centre first; [] when it has none or finds none."""
    find = getattr(detector, "detect_faces", None)
    if find is None or cfg.roi_search <= 0:
        return []
    h, w = gray.shape
    c = roi[:2] + roi[2:] / 2
    half = roi[2:] * cfg.roi_search / 2
    x0, y0 = np.maximum(0, np.floor(c - half)).astype(int)
    x1, y1 = np.minimum([w, h], np.ceil(c + half)).astype(int)
    if x1 - x0 < 24 or y1 - y0 < 24:
        return []
    crop = gray[y0:y1, x0:x1]
    # The face's size is known from the ROI: search a copy scaled so the face is ~cfg.roi_face_px
    # wide (a face detector's cost grows with the pixels it scans).
    scale = min(1.0, cfg.roi_face_px / max(float(roi[2]), 1.0)) if cfg.roi_face_px > 0 else 1.0
    if scale < 1.0:
        import cv2

        crop = cv2.resize(crop, (max(24, round(crop.shape[1] * scale)), max(24, round(crop.shape[0] * scale))),
                          interpolation=cv2.INTER_AREA)
        scale = crop.shape[1] / (x1 - x0)
    boxes = np.asarray(find(np.ascontiguousarray(crop)), dtype=np.float32).reshape(-1, 4)
    if len(boxes) == 0:
        return []
    boxes /= scale
    boxes[:, :2] += [x0, y0]
    d = np.linalg.norm(boxes[:, :2] + boxes[:, 2:] / 2 - c, axis=1)
    return [boxes[int(np.argmin(d))]]


def _landmarks_ok(detector, pts, gray: np.ndarray, expected, cfg: CaptureConfig) -> bool:
    from hcap.face.landmarks import MIN_BOX_PX

    shape = gray.shape
    if pts is None or not np.all(np.isfinite(pts)):
        return False
    res = float(detector.shape_residual(np.asarray(pts)[None])[0])
    box = detector.box_from_points(pts)
    h, w = shape
    inside = bool(np.all(pts >= 0) and np.all(pts[:, 0] < w) and np.all(pts[:, 1] < h))
    ok = res <= cfg.landmark_max_residual and inside and box[2] >= MIN_BOX_PX
    if ok:
        # A cascade started from the previous shape keeps a plausible shape even on an empty
        # image (it barely moves): the face's region must show some contrast.
        x0, y0 = np.floor(pts.min(0)).astype(int)
        x1, y1 = np.ceil(pts.max(0)).astype(int) + 1
        ok = float(gray[y0:y1, x0:x1].std()) >= cfg.min_face_contrast
    if ok and expected is not None:
        # Where and how big the face should be: the mean face placed by the depth head centre.
        size = max(float(np.ptp(pts[:, 0])), float(np.ptp(pts[:, 1])), 1.0)
        want = max(float(np.ptp(expected[:, 0])), float(np.ptp(expected[:, 1])), 1.0)
        ok = (float(np.linalg.norm(pts.mean(0) - expected.mean(0))) <= cfg.landmark_max_offset * want
              and 1.0 / cfg.landmark_max_scale <= size / want <= cfg.landmark_max_scale)
    return ok


def _fit_faces(fitting, model, cam, landmarks, lm_ok, T_g, R_guess, c_face, cfg, timer, use_prior: bool,
               stage: str = "face fit") -> tuple[list[dict], np.ndarray]:
    """Face fits per frame (dicts of R axis-angle, T, w_id, w_exp, rmse_px, ok)."""
    from scipy.spatial.transform import Rotation

    F = len(landmarks)
    ok_idx = np.flatnonzero(lm_ok)
    recentre = float(np.linalg.norm(c_face)) > 0.01

    def prior_of(k, R):
        if not use_prior or not np.all(np.isfinite(T_g[k])):
            return None
        t = T_g[k] - R @ c_face
        return t if t[2] > 0 else None

    out: list[dict] = []
    with timer(stage):
        tracker = fitting.FaceTracker(model, cam)
        tracker.fit([landmarks[k] for k in ok_idx], [prior_of(k, R_guess[k]) for k in ok_idx])
        R_prev = None
        for k in range(F):
            blank = dict(R=np.zeros(3), T=np.full(3, np.nan), w_id=tracker.w_id_.double().numpy(),
                         w_exp=model.exp_mean.double().numpy(), rmse_px=float("nan"), ok=False)
            if not lm_ok[k]:
                tracker.reset()
                R_prev = None
                out.append(blank)
                continue
            R0 = R_prev if R_prev is not None else R_guess[k]
            fit = tracker.track_frame(landmarks[k], prior_of(k, R0), f"frame {k}")
            if recentre and use_prior:
                # The prior's point depends on R (the model's origin is not its head centre): refit
                # with the prior placed by this frame's own rotation while that rotation still moves
                # (0.25 degrees moves a point 0.7 m from the origin by 3 mm).  Measured on simulated
                # sessions: 0 / 1 / 3 refits leave 11 / 7.5 / 4.5 degrees of head rotation error.
                for _ in range(cfg.prior_refits):
                    R1 = Rotation.from_rotvec(fit.rotation).as_matrix()
                    moved = np.degrees(np.arccos(np.clip((np.trace(R0.T @ R1) - 1) / 2, -1, 1)))
                    if moved <= 0.25:
                        break
                    fit = tracker.track_frame(landmarks[k], prior_of(k, R1), f"frame {k}")
                    R0 = R1
            ok = bool(np.isfinite(fit.rmse_px) and fit.rmse_px <= cfg.face_max_rmse_px)
            if not ok:
                tracker.reset()
            R_prev = Rotation.from_rotvec(fit.rotation).as_matrix() if ok else None
            out.append(dict(R=fit.rotation, T=fit.translation, w_id=fit.w_id, w_exp=fit.w_exp, rmse_px=fit.rmse_px, ok=ok))
    return out, np.array([o["ok"] for o in out])


def _write_frames_csv(path: Path, times, face_frame, face_lost, body_lost, lm_lost) -> None:
    from hcap.io.atomic import write_text_atomic

    rows = ["frame,time_s,face_frame,face_lost,body_lost,landmarks_lost,interpolated"]
    for k in range(len(times)):
        rows.append(f"{k},{times[k]:.6f},{int(face_frame[k])},{int(face_lost[k])},{int(body_lost[k])},{int(lm_lost[k])},"
                    f"{int(face_lost[k] or body_lost[k])}")
    write_text_atomic(path, "\n".join(rows) + "\n")


def _write_overlays(out: Path, body, face_model, params: dict, faces: FaceFrames, face_src, depth_src, cam_c: Camera,
                    cam_d: Camera, fps: float):
    """face_overlay.avi (landmarks green, fitted model red) and depth_overlay.avi (body model on depth)."""
    import cv2

    from hcap.io.video import AtomicVideoWriter

    F = len(params["times_s"])
    stills = {}
    faces = FaceFrames(face_src)  # a fresh reader from the start
    size_c = cam_c.size
    vid_f = AtomicVideoWriter(out / "face_overlay.avi", fps, size_c, 90)
    wid = torch.from_numpy(np.asarray(params["w_id"], np.float32))[None]
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec(params["face_R"]).as_matrix()
    with torch.no_grad():
        V = face_model(wid.expand(F, -1), torch.from_numpy(params["w_exp"]).float()).double().numpy()
    sub = np.arange(0, V.shape[1], max(1, V.shape[1] // 600))
    for k in range(F):
        img = faces.get(int(params["face_frame"][k])) if params["face_frame"][k] >= 0 else None
        img = np.zeros((size_c[1], size_c[0], 3), np.uint8) if img is None else np.ascontiguousarray(img)
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        P = V[k, sub] @ R[k].T + params["face_T"][k]
        uv = cam_c.project(P[P[:, 2] > 0])
        colour = (0, 0, 255) if not params["face_lost"][k] else (0, 165, 255)
        for x, y in uv.astype(int):
            if 0 <= x < size_c[0] and 0 <= y < size_c[1]:
                img[y, x] = colour
        if not params["landmarks_lost"][k]:
            for x, y in params["landmarks"][k].astype(int):
                cv2.circle(img, (int(x), int(y)), 2, (0, 255, 0), -1)
        if params["face_lost"][k]:
            cv2.putText(img, "face lost (interpolated)", (10, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 165, 255), 1)
        vid_f.write(img)
        if k == F // 2:
            stills["face overlay (middle frame)"] = img.copy()
    vid_f.close()
    size_d = cam_d.size
    vid_d = AtomicVideoWriter(out / "depth_overlay.avi", fps, size_d, 90)
    with torch.no_grad():
        Vb = body(torch.from_numpy(params["q_depth"]).float()).vertices.double().numpy()
    for k in range(F):
        raw = depth_src.read(k)
        g = np.where(raw > 0, 255 * (1 - np.clip(raw / max(float(raw.max()), 1e-6), 0, 1)), 0).astype(np.uint8)
        img = cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)
        uv = cam_d.project(Vb[k][Vb[k][:, 2] > 0])
        colour = (255, 160, 0) if not params["body_lost"][k] else (0, 165, 255)
        for x, y in uv.astype(int)[::2]:
            if 0 <= x < size_d[0] and 0 <= y < size_d[1]:
                img[y, x] = colour
        if np.all(np.isfinite(params["P_depth"][k])):
            x, y = cam_d.project(params["P_depth"][k][None])[0].astype(int)
            cv2.circle(img, (int(x), int(y)), 3, (0, 0, 255), -1)
        vid_d.write(img)
        if k == F // 2:
            stills["body model on depth (middle frame)"] = img.copy()
    vid_d.close()
    return {"face: landmarks (green) and fitted model (red)": "face_overlay.avi",
            "depth: body model (blue) and head centre (red)": "depth_overlay.avi"}, stills
