"""Capture's first pass, per depth frame: the person and head centre in depth, the body fit, and the
landmarks of the face frame closest in time (checkpointed frame by frame in ``OUT/.state``)."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from hcap.body.depth import FloorPlane, face_translation_prior, previous_person, segment_take
from hcap.camera import Camera, Rig
from hcap.capture.state import state_path
from hcap.io.frames import FaceFrames
from hcap.capture.timing import StageTimer
from hcap.face.landmarks import to_gray_u8
from hcap.face.tracking import LandmarkTracker
from hcap.io import save_npz_atomic
from hcap.io.fingerprint import hash_file
from hcap.merge import FACE_TO_HEAD, global_rotations

log = logging.getLogger(__name__)

#: The per-frame stages of pass 1, timed frame by frame (params.npz ``frame_seconds``).
FRAME_STAGES = ("depth: person + head", "body fit", "decode face", "landmarks")


@dataclass
class HeadInColor:
    """What places the mean face at the depth head in the colour camera: the face model's head
    centre ``c_face`` (3,) and mean landmarks ``landmarks3`` (68, 3), the rig, the body's head joint."""

    c_face: np.ndarray
    landmarks3: np.ndarray
    rig: Rig
    head_joint: int

    def guess(self, body, q: np.ndarray, P_depth: np.ndarray, have_person: bool):
        """(T_g, R_guess, expected landmarks or None) of a frame from its body pose and head centre."""
        T_g = face_translation_prior(P_depth, self.rig) if have_person else np.full(3, np.nan)
        # The body's head orientation as the colour camera would see it: the ROI's guess of R.
        if np.all(np.isfinite(q)):
            G = global_rotations(body, q[None])[0, self.head_joint]
            R_guess = self.rig.depth_from_color[:3, :3].T @ G @ FACE_TO_HEAD
        else:
            R_guess = np.eye(3)
        expected = None
        if np.all(np.isfinite(T_g)) and T_g[2] > 0:
            T_face_g = T_g - R_guess @ self.c_face
            expected = self.rig.color.project(np.asarray(self.landmarks3) @ R_guess.T + T_face_g)
        return T_g, R_guess, expected


def _body_step(body, body_seq, seg) -> dict:
    """The body's arrays of a frame's state: its fit, or the last pose held when there is no person."""
    if seg is not None:
        fit = body_seq.step(seg)
        st = dict(q=fit.estimate, q_track=fit.q, body_ok=np.array(True), icp_rms_m=np.array(fit.icp_rms_m))
    else:
        # no person: the last pose held (NaN before the first), not counted as a frame
        nan = np.full(body.pose_dim, np.nan)
        st = dict(q=nan if body_seq.last_estimate is None else body_seq.last_estimate,
                  q_track=nan if body_seq.q_prev is None else body_seq.q_prev, body_ok=np.array(False),
                  icp_rms_m=np.array(np.nan))
    # (what a resumed run goes on from)
    st.update({"body_" + k: v for k, v in body_seq.state().items()})
    st["previous_mask"] = seg.mask if seg is not None else np.zeros((0, 0), bool)
    return st


def depth_frames_of(depth_src, cam_d: Camera, depth_config, states: list[dict], n: int, worker):
    """The take's depth frames from the first unfinished one, each cut with the previous frame's
    segment and the floor held once known (in ``worker``'s process when given; the same segments
    either way).  A resumed run cuts its first frame with the silhouette its last frame saved.
    Returns the frames' iterator and the floor known so far."""
    floor, previous = None, None
    if states and "floor" in states[-1] and np.all(np.isfinite(states[-1]["floor"])):
        fl = states[-1]["floor"]
        floor = FloorPlane(fl[:3], float(fl[3]))
    if states:
        k = len(states) - 1
        previous = previous_person(depth_src.files[k], cam_d, depth_config, states[-1]["previous_mask"], k)
    take = (depth_src.files, cam_d, depth_config, floor, previous, range(len(states), n))
    return (segment_take(*take) if worker is None else worker.submit(*take)), floor


def face_landmarks(gray, marks: LandmarkTracker, k: int, expected):
    """Depth frame ``k``'s landmarks in its face frame ``gray`` (None: none), tracked with the
    expected landmarks ``expected`` as the hint: (points or None, found, re-detected)."""
    if gray is None:
        marks.set_state({**marks.state(), "points": np.full((68, 2), np.nan)})
        return None, False, False
    r = marks.update(gray, hint=expected, frame=k)
    return r.points, not r.lost, r.redetected


def decode_face(faces: FaceFrames, face_index: int, timer: StageTimer):
    """Face frame ``face_index`` (-1: none) as grey uint8, or None."""
    with timer("decode face"):
        img = faces.get(face_index) if face_index >= 0 else None
        return to_gray_u8(img) if img is not None else None


class FaceLook:
    """Whether the face camera sees the face of depth frame ``k``: the face detector finds a face
    where the mean face, at the depth head and facing the camera, projects (with a landmark file:
    the file has the frame's landmarks).  The landmark tracker's shape alone is no proof: fitted in
    the expected box it passes its checks on the back of a head (the real turntable's, every frame).

    Called, it is the segment's ``facing`` (:meth:`~hcap.body.track.BodyTracker.facings` calls it only
    where a fit starts afresh, so live capture looks at the face before the body fit on those
    frames only): "toward" when seen, else "" (the depth decides); ``result`` then holds the frame's
    landmarks ((points, found, re-detected), tracked with that hint) and ``seconds`` the time taken."""

    def __init__(self, faces: FaceFrames, face_index: int, marks, k: int, head: HeadInColor, tracker, seg,
                 timer: StageTimer):
        self._faces, self._face_index, self._marks, self._k = faces, face_index, marks, k
        self._head, self._tracker, self._seg, self._timer = head, tracker, seg, timer
        self.result, self.seconds, self.facing, self._expected = None, 0.0, "", None

    def expected(self):
        """The landmarks (68, 2) of the mean face at the depth head, facing the camera (or None)."""
        if self._expected is None:
            q = self._tracker.initial_pose(self._seg, "toward")
            self._expected = self._head.guess(self._tracker.body, q, self._seg.head_center, True)[2]
        return self._expected

    def sees_face(self, gray, found: bool) -> bool:
        """Whether the face detector finds a face in the frame's face image ``gray`` (None: none)
        where the mean face facing the camera lies; ``found`` (the frame's landmarks were found)
        with a landmark file, which has no detector."""
        find = getattr(self._marks, "boxes_in_roi", None)
        if find is None:
            return bool(found)
        expected = self.expected()
        return gray is not None and expected is not None and bool(find(gray, self._marks.detector.box_from_points(expected)))

    def __call__(self) -> str:
        if self.result is None:
            t0 = time.perf_counter()
            gray = decode_face(self._faces, self._face_index, self._timer)
            with self._timer("landmarks"):
                self.result = face_landmarks(gray, self._marks, self._k, self.expected())
                self.facing = "toward" if self.sees_face(gray, self.result[1]) else ""
            self.seconds = time.perf_counter() - t0
        return self.facing


def frame_pass(out: Path, body, body_seq, depth_frames, floor, faces: FaceFrames, f_idx: np.ndarray,
               head: HeadInColor, marks: LandmarkTracker, states: list[dict], n: int, timer: StageTimer,
               progress: bool, depth_files=None, look_every_frame: bool = False) -> list[dict]:
    """Pass 1 from frame ``len(states)`` to ``n``: each frame's state appended to ``states`` and
    written to ``OUT/.state`` as it finishes (with the content hash of its depth image, from
    ``depth_files``, that a resumed run checks).  Each state's ``face_seen``: the face camera saw
    the face (:class:`FaceLook`), where a fit started afresh and, with ``look_every_frame`` (for the
    offline body's hints), on every frame with a person.  Returns ``states``."""
    t0 = time.perf_counter()
    bar = tqdm(range(len(states), n), desc="capture", unit="frame", disable=not progress, initial=len(states), total=n)
    try:
        for k in bar:
            frame = next(depth_frames)
            seg = frame.segment
            if seg is None:
                log.info("frame %d: %s", k, frame.no_person)
            floor = seg.floor if seg is not None and seg.floor is not None else floor
            look = None
            if seg is not None:
                # Where the body fit starts afresh (the take's first frame, a body found again) the
                # face camera's view of this frame decides the facing: asked then, before the fit.
                look = FaceLook(faces, int(f_idx[k]), marks, k, head, body_seq.tracker, seg, timer)
                seg = replace(seg, facing=look)
            t_fit = time.perf_counter()
            st = _body_step(body, body_seq, seg)
            timer.add("body fit", time.perf_counter() - t_fit - (look.seconds if look is not None else 0.0))
            P_depth = seg.head_center if seg is not None else np.full(3, np.nan)
            T_g, R_guess, expected = head.guess(body, st["q"], P_depth, seg is not None)
            if look is not None and look.result is not None:
                pts, lm_ok, redetected = look.result      # (this frame's face, looked at for the fit)
                face_seen = look.facing == "toward"
            else:
                gray = decode_face(faces, int(f_idx[k]), timer)
                with timer("landmarks"):
                    pts, lm_ok, redetected = face_landmarks(gray, marks, k, expected)
                    # (the offline body's hint of this frame)
                    face_seen = look is not None and look_every_frame and look.sees_face(gray, lm_ok)
            st.update(landmarks=pts if pts is not None else np.full((68, 2), np.nan), lm_ok=np.array(lm_ok),
                      track_conv=marks.state()["track_conv"], redetected=np.array(redetected), face_seen=np.array(face_seen),
                      P_depth=P_depth, T_g=T_g,
                      R_guess=R_guess, floor=np.r_[floor.normal, floor.offset] if floor is not None else np.full(4, np.nan))
            st["seconds"] = np.array([timer.last.get(name, 0.0) for name in FRAME_STAGES])
            if depth_files is not None:
                st["depth_blake2b"] = np.array(hash_file(depth_files[k]))
            save_npz_atomic(state_path(out, k), **st)
            states.append(st)
    finally:
        bar.close()
    timer.add("pass 1 (wall)", time.perf_counter() - t0)
    return states
