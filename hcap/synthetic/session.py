"""``hcap simulate``: a complete synthetic capture session whose truth is known.

A session rendered here has the layout of a real one (:mod:`hcap.session`)::

    SESSION/
      session.toml          what is where, frame rates, board, depth scale
      face.avi              the long-focus colour camera (MJPG), the default face model's head
      kinect_color.avi      the Kinect's colour stream (registered to depth, MJPG)
      depth/000000.png ...  the Kinect's depth (uint16 millimetres)
      calib/color/*.png     chessboard views of the colour camera ...
      calib/kinect/*.png    ... and of the Kinect (its colour/IR image, full 640x480), paired by name
      kinect_intrinsics.json  the Kinect's factory intrinsics at 640x480 (given to the calibration)
      truth.npz             everything known (see :func:`simulate`)

The world: the default body (:class:`hcap.body.SkinnedBody`) plays a BVH clip (retargeted by
:mod:`hcap.body.retarget`), turned to face the Kinect, in a room with a floor and a wall; the head's own
rotation is replaced by yaw and pitch sinusoids so that the head's rotation is something the depth
camera alone barely sees.  The face camera sees the same head as the default face model
(:class:`hcap.face.BilinearFaceModel`, the same MakeHuman head), rigidly attached to the body's head
joint, with ARKit expressions varying over time, shaded (Lambert, a key light from above the
camera) and textured (skin with a faint blotch and grain, darker eye sockets and lid creases,
brows, eyes with an 11.5 mm dark iris clipped by the lids and a lash line on the upper lid, which
closes with the lid in a blink, lips and the dark mouth cavity behind them, nostrils, hair on the
scalp and the back of the head above a skin neck) so that it reads as a face to the landmark detector.  Flashes of known world time light both colour streams (each frame
integrates the flash over its exposure, so partially lit frames carry the sub-frame timing).

Clocks: each stream's clock is its frame index over its rate.  The Kinect starts at world time 0;
the face camera starts ``offset_s`` seconds earlier, so ``t_kinect = t_face - offset_s``
(``truth["sync_rate"] = 1``, ``truth["sync_offset_s"] = -offset_s`` in ``t_b = rate t_a + offset``
with A the face camera and B the Kinect).
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from hcap.body.bvh import read_bvh
from hcap.body.lbs import axis_angle_to_matrix, forward_kinematics, joint_positions, split_pose
from hcap.body.model import SkinnedBody
from hcap.body.retarget import retarget_to_body
from hcap.camera import Camera, Rig, invert_rigid
from hcap.errors import InputError
from hcap.face.model import BilinearFaceModel
from hcap.io.atomic import atomic_path, save_npz_atomic, write_text_atomic
from hcap.io.video import AtomicVideoWriter
from hcap.merge import FACE_TO_HEAD
from hcap.synthetic.depth import Room, SensorModel, look_at, pose_in_camera, render_depth, rotate_motion, stand_on_floor

log = logging.getLogger(__name__)

DEFAULT_MOTION = Path(__file__).resolve().parent.parent / "assets" / "motion_demo.bvh"
FLASH_DURATION_S = 0.1  # a photographic flash or a switched lamp seen for ~0.1 s (issue 2)


@dataclass
class SimConfig:
    """What to render (defaults with their reasons)."""

    seconds: float = 3.0
    # The face camera starts this much earlier than the Kinect (clocks apart by an unknown offset).
    offset_s: float = 0.4
    fps_face: float = 30.0
    fps_kinect: float = 30.0
    # Long-focus face camera, as a face rig frames it: 640x480 at f = 5600 px (6.5 x 4.9 degrees)
    # puts the face (jaw to jaw ~15 cm) of a performer ~2.8 m away at ~300 px wide, inside the
    # 250-400 px a long-focus view exists for; the view is ~0.32 x 0.24 m there, so the head can
    # move ~±8 cm and still be in it (see motion_scale).
    color_size: tuple[int, int] = (640, 480)
    color_focal_px: float = 5600.0
    # The clip's motion about its mean pose, scaled by this (joint rotations along the geodesic,
    # the root's path linearly): a performer captured by a long-focus face camera stays on the
    # spot, while the demo clip crouches and jumps (0.53 m of head travel, twice the view's
    # height).  0.15 leaves ~8 cm of head travel and the body still bends and swings; 1: the clip.
    motion_scale: float = 0.15
    # Mounted beside the Kinect (metres, Kinect camera axes: right, down, forward) and aimed at the head.
    color_mount_m: tuple[float, float, float] = (0.10, -0.06, 0.02)
    # Kinect v1: depth 320x240 (the 640x480 sensor binned), f = 525 px at 640.
    depth_size: tuple[int, int] = (320, 240)
    depth_focal_640: float = 525.0
    kinect_height_m: float = 1.0
    kinect_distance_m: float = 3.0
    # Head motion added to the clip (local rotation of the head joint), degrees and seconds.
    head_yaw_deg: float = 20.0
    head_pitch_deg: float = 10.0
    head_yaw_period_s: float = 2.3
    head_pitch_period_s: float = 1.7
    # Flashes in world time; empty = automatic (0.25 s after the Kinect starts, 0.45 s before the end).
    flashes_s: tuple[float, ...] = ()
    # Flash light at the spot centre in units of the scene light: a fully lit frame saturates the
    # centre, a partially lit one does not (sub-frame timing needs unsaturated lit pixels).
    flash_strength: float = 1.5
    # Chessboard: 5x4 inner corners of 50 mm squares (corners over 0.20 m x 0.15 m): inside the
    # long-focus view at 2.2-3.4 m (0.25-0.39 m wide there), and big enough to be found by the Kinect's
    # 640x480 camera (9 px squares at 3 m).  A board the Kinect reads well (9x6 of 60 mm) does not fit
    # a face-framing view at any distance the Kinect still resolves it.
    board: tuple[int, int] = (5, 4)
    square_m: float = 0.05
    n_boards: int = 10
    # Give the calibration the Kinect's factory intrinsics (OpenNI's 525 px at 640x480), as Kinect
    # rigs do: from 10 px squares at 3 m its own Zhang fit is off by ~1 % in focal length, which
    # costs centimetres of baseline.  False: calibrate both cameras.
    known_depth_intrinsics: bool = True
    # Identity: the mean face moved this many standard deviations along a random direction.
    identity_sigma: float = 0.7
    noise_std: float = 2.0  # colour sensor noise (8-bit levels)
    jpeg_quality: int = 95  # MJPG quality of both videos
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.seconds > 0:
            raise ValueError(f"seconds must be positive, got {self.seconds}")
        if self.offset_s < 0:
            raise ValueError("offset_s must be >= 0 (the face camera starts first)")
        if min(self.fps_face, self.fps_kinect) <= 0:
            raise ValueError("frame rates must be positive")
        if not 0 <= self.motion_scale <= 1:
            raise ValueError(f"motion_scale must be in [0, 1], got {self.motion_scale}")


# -- the world --------------------------------------------------------------------------------
@dataclass
class World:
    """The simulated world: body motion, cameras, face attachment, expressions, flashes."""

    config: SimConfig
    body: object
    face: object
    q_model: np.ndarray           # (N, D) clip poses in the model frame (room), at clip_times
    clip_times: np.ndarray        # (N,) world seconds of the clip frames
    kinect_from_model: np.ndarray  # (4, 4)
    color_from_model: np.ndarray   # (4, 4)
    depth_camera: Camera          # at depth_size
    kinect_camera: Camera         # the Kinect at 640x480 (calibration views)
    color_camera: Camera
    w_id: np.ndarray              # (n_id,)
    face_in_head: np.ndarray      # (4, 4): face-model coordinates -> head joint's local frame
    flashes_s: tuple[float, ...]
    expression_names: list[str] = field(default_factory=list)

    @property
    def depth_from_color(self) -> np.ndarray:
        return self.kinect_from_model @ invert_rigid(self.color_from_model)

    @property
    def rig(self) -> Rig:
        return Rig(self.color_camera, self.depth_camera, self.depth_from_color)

    # -- motion at any world time ------------------------------------------------------------
    def pose(self, t: np.ndarray) -> np.ndarray:
        """Model-frame poses (T, D) at world times ``t`` (linear in the clip's unwrapped axis-angles),
        with the added head motion."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        tc = np.clip(t, self.clip_times[0], self.clip_times[-1])
        q = np.stack([np.interp(tc, self.clip_times, self.q_model[:, d]) for d in range(self.q_model.shape[1])], 1)
        c = self.config
        h = self.body.joint_index("Head")
        sl = slice(3 + 3 * h, 6 + 3 * h)
        yaw = math.radians(c.head_yaw_deg) * np.sin(2 * np.pi * t / c.head_yaw_period_s)
        pitch = math.radians(c.head_pitch_deg) * np.sin(2 * np.pi * t / c.head_pitch_period_s + 0.7)
        extra = Rotation.from_rotvec(np.stack([np.zeros_like(yaw), yaw, np.zeros_like(yaw)], 1)) * \
            Rotation.from_rotvec(np.stack([pitch, np.zeros_like(pitch), np.zeros_like(pitch)], 1))
        # The clip's own head rotation is replaced (CMU subjects look around by up to 90 degrees, which
        # no frontal landmark detector follows); the neck chain still moves the head with the body.
        q[:, sl] = extra.as_rotvec()
        return q

    def head_transform(self, q_model: np.ndarray) -> np.ndarray:
        """(T, 4, 4) global transform of the head joint (its local frame -> model frame)."""
        b = self.body
        qt = torch.from_numpy(np.asarray(q_model, dtype=np.float64))
        t, aa = split_pose(qt, b.num_joints)
        with torch.no_grad():
            G = forward_kinematics(axis_angle_to_matrix(aa), b.rest_joints.double(), b.parents, t)
        return G[:, b.joint_index("Head")].numpy()

    def face_pose_color(self, q_model: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The face's (R (T, 3, 3), T (T, 3)) in colour-camera space: face model -> colour camera."""
        M = self.color_from_model @ self.head_transform(q_model) @ self.face_in_head
        return M[:, :3, :3], M[:, :3, 3]

    def blendshapes(self, t: np.ndarray) -> np.ndarray:
        """Blendshape weights (T, 52) in [0, 1] at world times ``t``: what 68 landmarks can see, played
        at once at unrelated rates (a talking, emoting face): the jaw (jawOpen), the mouth corners
        (mouthSmile, left and right out of step), their stretch (mouthStretch), the lips (mouthPucker,
        alternating with the smile as real mouths do), the brows (browInnerUp alternating with
        browDown, left and right out of step) and blinks.  The other channels stay 0 (the truth of
        what a solver must not invent)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        names = self.expression_names
        w = np.zeros((len(t), len(names)))

        def put(name, value):
            if name in names:
                w[:, names.index(name)] = np.clip(value, 0, 1)

        s = lambda period, phase=0.0: 0.5 - 0.5 * np.cos(2 * np.pi * t / period + phase)  # noqa: E731
        sine = lambda period, phase=0.0: np.sin(2 * np.pi * t / period + phase)  # noqa: E731
        put("jawOpen", 0.55 * s(1.9) ** 2)
        mouth = sine(2.6, 1.0)   # > 0: smile, < 0: pucker
        put("mouthSmileLeft", 0.7 * np.maximum(0, mouth))
        put("mouthSmileRight", 0.7 * np.maximum(0, sine(2.6, 0.5)))
        put("mouthPucker", 0.6 * np.maximum(0, -mouth))
        put("mouthStretchLeft", 0.5 * s(1.4, 2.0) ** 2)
        put("mouthStretchRight", 0.5 * s(1.4, 2.9) ** 2)
        brow = sine(3.1, 2.0)    # > 0: raised, < 0: frown
        put("browInnerUp", 0.7 * np.maximum(0, brow))
        put("browDownLeft", 0.6 * np.maximum(0, -brow))
        put("browDownRight", 0.6 * np.maximum(0, -sine(3.1, 2.5)))
        blink = np.exp(-0.5 * ((np.mod(t, 1.6) - 0.8) / 0.06) ** 2)  # a blink every 1.6 s
        put("eyeBlinkLeft", blink)
        put("eyeBlinkRight", blink)
        return w

    def w_exp(self, blend: np.ndarray) -> np.ndarray:
        """Expression weights (T, n_exp) of blendshape weights (T, 52): the face neutral + Σ b_j Δ_j."""
        U = self.face.expression_factor.double().numpy()  # (1 + 52, n_exp), rows: neutral, each shape at 1
        c = np.concatenate([1.0 - blend.sum(1, keepdims=True), blend], 1)
        return c @ np.linalg.pinv(U).T


def scale_motion(q: np.ndarray, num_joints: int, scale: float) -> np.ndarray:
    """The motion ``q`` (F, 3 + 3J) shrunk towards its mean pose by ``scale``: each joint's rotation
    R(t) becomes R̄·exp(scale·log(R̄ᵀR(t))) (R̄ its chordal mean), the root's translation
    t̄ + scale·(t − t̄).  ``scale`` = 1 returns the motion, 0 its mean pose held.

    Example:
        >>> q = np.zeros((2, 6)); q[1, 3] = 0.4
        >>> scale_motion(q, 1, 0.5)[:, 3].round(6).tolist()
        [0.1, 0.3]
    """
    out = np.array(q, dtype=np.float64, copy=True)
    t = out[:, :3]
    out[:, :3] = t.mean(0) + scale * (t - t.mean(0))
    for j in range(num_joints):
        sl = slice(3 + 3 * j, 6 + 3 * j)
        R = Rotation.from_rotvec(out[:, sl])
        mean = R.mean()
        out[:, sl] = (mean * Rotation.from_rotvec(scale * (mean.inv() * R).as_rotvec())).as_rotvec()
    return out


def _heading_to_camera(body, q: np.ndarray) -> np.ndarray:
    """Rotation about Y turning the first frame to face +Z (towards a camera in front)."""
    P = joint_positions(torch.from_numpy(q[:1]), body.rest_joints.double(), body.parents)[0].numpy()
    left = P[body.joint_index("LeftUpLeg")] - P[body.joint_index("RightUpLeg")]
    fwd = np.cross(left, [0.0, 1.0, 0.0])
    ang = math.atan2(fwd[0], fwd[2])
    c, s = math.cos(-ang), math.sin(-ang)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def build_world(config: SimConfig, motion: str | os.PathLike | None = None, body=None, face=None) -> World:
    """Set up the world of a session: motion, cameras, the face on the head, flashes."""
    c = config
    body = SkinnedBody.load("default") if body is None else body
    face = BilinearFaceModel.load("default") if face is None else face
    if face.expression_names is None or face.expression_factor is None:
        raise InputError("face model", "the simulated face needs a model with named blendshapes (ARKit)")
    path = Path(motion) if motion else DEFAULT_MOTION
    bvh = read_bvh(path)
    if bvh.num_frames < 2:
        raise InputError(path, "the motion needs at least 2 frames")
    rt = retarget_to_body(bvh, body)
    rest_root = body.rest_joints[0].double().numpy()
    q = rotate_motion(rt.q, rest_root, _heading_to_camera(body, rt.q))
    if c.motion_scale != 1:
        q = scale_motion(q, body.num_joints, c.motion_scale)
    q = stand_on_floor(q, body)  # the retargeted root height left the demo clip's soles 7.7 cm above the floor
    # Centre the motion over the model origin (on the floor), where the cameras look.

    P = joint_positions(torch.from_numpy(q), body.rest_joints.double(), body.parents).numpy()
    # Keep the root over the origin horizontally (the clip's steps become steps in place): the
    # long-focus camera sees ~1 m across at 3 m, and a walking subject would leave it.
    q[:, 0] -= P[:, 0, 0]
    q[:, 2] -= P[:, 0, 2]
    clip_times = np.arange(len(q)) / bvh.fps
    if clip_times[-1] < c.seconds:
        log.warning("%s lasts %.2f s; holding its last pose up to %.2f s", path, clip_times[-1], c.seconds)
    kinect_from_model = look_at(np.array([0.0, c.kinect_height_m, c.kinect_distance_m]),
                                np.array([0.0, 0.9, 0.0]))
    depth_camera = Camera.from_focal(c.depth_focal_640, (640, 480)).scaled(c.depth_size)
    kinect_camera = Camera.from_focal(c.depth_focal_640, (640, 480))
    # The face on the head: face coordinates -> head local by FACE_TO_HEAD, placed so that the face
    # model's head centre sits at the centre of the body's head (both are the MakeHuman head).
    h = body.joint_index("Head")
    w = body.skin_weights[:, h].numpy()
    hv = body.rest_vertices.numpy()[w > 0.5].astype(np.float64)
    body_head_centre = (hv.min(0) + hv.max(0)) / 2
    fc = face.head_centre()
    face_in_head = np.eye(4)
    face_in_head[:3, :3] = FACE_TO_HEAD
    face_in_head[:3, 3] = body_head_centre - body.rest_joints[h].double().numpy() - FACE_TO_HEAD @ fc
    rng = np.random.default_rng(c.seed)
    L = np.linalg.cholesky(face.id_cov.double().numpy() + 1e-12 * np.eye(face.n_id))
    d = rng.standard_normal(face.n_id)
    w_id = face.id_mean.double().numpy() + c.identity_sigma * L @ (d / np.linalg.norm(d))
    world = World(c, body, face, q, clip_times, kinect_from_model, np.eye(4), depth_camera, kinect_camera,
                  Camera.from_focal(c.color_focal_px, c.color_size), w_id, face_in_head, (),
                  list(face.expression_names))
    # Aim the colour camera at the middle of the face's range of motion over the session (the
    # landmarks' centre, between the eyes and the mouth, not the skull's centre).
    times = np.arange(0.0, c.seconds, 1.0 / c.fps_kinect)
    with torch.no_grad():
        face_c = face.landmarks(torch.from_numpy(w_id.astype(np.float32))[None], face.exp_mean[None])[0]
    centre_in_head = face_in_head @ np.append(face_c.double().numpy().mean(0), 1.0)
    head_path = (world.head_transform(world.pose(times)) @ centre_in_head)[:, :3]
    head_c = (head_path.min(0) + head_path.max(0)) / 2  # the middle of the head's range of motion
    eye_c = invert_rigid(kinect_from_model) @ np.append(np.asarray(c.color_mount_m), 1.0)
    world.color_from_model = look_at(eye_c[:3], head_c)
    flashes = tuple(c.flashes_s) or (0.25, max(0.5, c.seconds - 0.45))
    world.flashes_s = tuple(float(f) for f in flashes)
    return world


# -- rendering --------------------------------------------------------------------------------
def flash_light(frame_start_s: float, exposure_s: float, flashes_s, duration_s: float = FLASH_DURATION_S) -> float:
    """Fraction of a full exposure's worth of flash light that a frame exposed over
    ``[frame_start_s, frame_start_s + exposure_s]`` integrates.

    Example:
        >>> round(flash_light(1.0, 0.1, [1.05]), 6), flash_light(1.0, 0.1, [2.0])
        (0.5, 0.0)
    """
    t0, t1 = frame_start_s, frame_start_s + exposure_s
    return float(sum(max(0.0, min(t1, f + duration_s) - max(t0, f)) for f in flashes_s) / exposure_s)


def _value_noise(shape: tuple[int, int], scale: float, rng: np.random.Generator) -> np.ndarray:
    """Smooth noise in [0, 1] of ``shape`` with features about ``scale`` pixels across."""
    h, w = shape
    small = rng.random((max(2, int(h / scale)) + 1, max(2, int(w / scale)) + 1)).astype(np.float32)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC).clip(0, 1)


# The brows' 6 mm band is painted this far below their landmarks: iBUG annotators put the brow points
# along the brow's upper part, and the shipped detector read the band centred on them ~2 % of the
# inter-ocular distance high (demo face video, true-landmark boxes: brows 4.7 -> 3.8 %, all 4.7 -> 4.5 %;
# 2.5 mm: 3.7 % and 4.6 %, the eyes worse).
BROW_DROP_MM = 1.5


class FaceTexture:
    """A procedural albedo for the face model, painted in its neutral frontal (x, y) coordinates.

    Texture coordinates of a vertex are its neutral-face (x, y) (face-model frame, metres), so the
    paint moves with expressions (a blink carries the upper lid's lashes down to the lower lid).
    Regions come from the model's 68 landmarks: brows (17-26), eyes (36-47: sclera, iris and pupil
    inside the lids' outline, lash lines, socket shading and lid crease), nose (27-35: nostrils,
    shaded sides), lips (48-59 outer, 60-67 inner; vertices behind and within them are the mouth
    cavity), hair above the forehead and on the back of the head down to the ears, faint skin noise.
    Each change was measured by the shipped landmark detector on the demo's face video (boxes from
    the true landmarks, inter-ocular NME): the earlier texture (camouflage-strength skin blotches,
    a small grey iris, hair on the neck, a skin-coloured mouth inside) 5.8 %, this one 4.5 %; eyes
    in blinks 20 % -> 5.2 %.
    """

    def __init__(self, face, w_id: np.ndarray, res_px_per_m: float = 2500.0, seed: int = 0):
        with torch.no_grad():
            wid = torch.from_numpy(np.asarray(w_id, np.float32))
            neutral = face(wid[None], face.exp_mean[None])[0].double().numpy()
            lm = face.landmarks(wid[None], face.exp_mean[None])[0].double().numpy()
        self.neutral = neutral
        lo, hi = neutral[:, :2].min(0) - 0.01, neutral[:, :2].max(0) + 0.01
        self.lo, self.res = lo, res_px_per_m
        W, H = (np.ceil((hi - lo) * res_px_per_m)).astype(int)
        rng = np.random.default_rng(seed)
        to_px = lambda p: ((np.asarray(p)[..., :2] - lo) * res_px_per_m).astype(np.int32)  # noqa: E731
        s = res_px_per_m / 1000.0  # px per mm
        skin = np.array([105, 140, 200], np.float32)  # BGR, a light skin tone
        img = np.empty((H, W, 3), np.float32)
        img[:] = skin
        # Skin: a few percent of blotchiness over centimetres and a fine grain (pores), not camouflage.
        img *= (0.94 + 0.12 * _value_noise((H, W), 10 * s, rng) + 0.05 * (_value_noise((H, W), 0.6 * s, rng) - 0.5))[..., None]
        px = to_px(lm)
        # Eye sockets and the sides of the nose are darker (ambient occlusion of the brow ridge and
        # the orbit), the lid crease above each eye darker still.
        occl = np.zeros((H, W), np.float32)
        for a in (36, 42):
            eye = px[a:a + 6].astype(np.float64)
            c, half = eye.mean(0), np.ptp(eye[:, 0]) / 2
            cv2.ellipse(occl, (int(c[0]), int(c[1] - 1.5 * s)), (int(1.35 * half), int(0.9 * half)), 0, 0, 360, 1.0, -1)
            crease = eye[[0, 1, 2, 3]] + [0, -3.5 * s]
            cv2.polylines(occl, [np.round(crease).astype(np.int32)], False, 1.6, thickness=max(1, int(1.2 * s)))
        cv2.polylines(occl, [px[27:31]], False, 0.5, thickness=max(1, int(5 * s)))
        occl = cv2.GaussianBlur(occl, (0, 0), 2.5 * s)
        img *= (1.0 - 0.22 * np.clip(occl, 0, 1.6))[..., None]
        # Hair: above the forehead (brows' top minus 4.5 cm; y points down) ...
        brow_y = lm[17:27, 1].min()
        ys = lo[1] + (np.arange(H) + 0.5) / res_px_per_m
        hair_rows = ys < brow_y - 0.045
        hair = np.array([30, 45, 70], np.float32)
        img[hair_rows] = hair * (0.8 + 0.4 * _value_noise((int(hair_rows.sum()) or 1, W), 6, rng))[..., None][: hair_rows.sum()]
        brow = (40, 50, 70)
        for a, b in ((17, 22), (22, 27)):
            cv2.polylines(img, [px[a:b] + [0, int(round(BROW_DROP_MM * s))]], False, brow, thickness=max(1, int(6 * s)),
                          lineType=cv2.LINE_AA)
        for a in (36, 42):
            eye = px[a:a + 6]
            mask = np.zeros((H, W), np.uint8)
            cv2.fillPoly(mask, [eye], 255, lineType=cv2.LINE_AA)
            ball = np.empty_like(img)
            ball[:] = (190, 200, 210)   # sclera
            centre = tuple(int(v) for v in (eye[0] + eye[3]) // 2)
            # An 11.5 mm iris (lids cover its top and bottom) with a 4 mm pupil, dark brown.
            cv2.circle(ball, centre, int(5.75 * s), (35, 50, 75), -1, lineType=cv2.LINE_AA)
            cv2.circle(ball, centre, int(2.0 * s), (12, 12, 16), -1, lineType=cv2.LINE_AA)
            m = (mask.astype(np.float32) / 255.0)[..., None]
            img = ball * m + img * (1 - m)
            # Lashes: a dark upper lid margin, a thin lower one.
            cv2.polylines(img, [eye[[0, 1, 2, 3]]], False, (22, 24, 32), thickness=max(1, int(1.4 * s)), lineType=cv2.LINE_AA)
            cv2.polylines(img, [eye[[3, 4, 5, 0]]], False, (60, 70, 100), thickness=max(1, int(0.6 * s)), lineType=cv2.LINE_AA)
        cv2.fillPoly(img, [px[48:60]], (80, 80, 170), lineType=cv2.LINE_AA)
        cv2.fillPoly(img, [px[60:68]], (40, 40, 90), lineType=cv2.LINE_AA)
        for k in (32, 34):
            cv2.ellipse(img, tuple(int(v) for v in px[k]), (max(1, int(3 * s)), max(1, int(2 * s))), 0, 0, 360,
                        (50, 60, 100), -1, lineType=cv2.LINE_AA)
        self.image = cv2.GaussianBlur(img, (0, 0), max(0.5, 0.4 * s)).clip(0, 255)
        # Back of the head (behind the ears' plane) is hair whatever its (x, y), down to the ears'
        # lower end (the neck below is skin); the mouth's inside (behind the lips, within them)
        # is the dark cavity.
        self.back_z = float(lm[[0, 16], 2].mean())
        self.nape_y = float(lm[[3, 13], 1].mean())
        self.lip_z = float(lm[48:68, 2].max())
        self.lip_mask = np.zeros((H, W), np.uint8)
        cv2.fillPoly(self.lip_mask, [px[48:60]], 1)
        self.hair = hair
        self.cavity = np.array([28, 30, 52], np.float32)

    def albedo(self, neutral_points: np.ndarray) -> np.ndarray:
        """BGR albedo (N, 3) in [0, 255] at neutral-face points (N, 3)."""
        uv = ((neutral_points[:, :2] - self.lo) * self.res).astype(np.float32)
        # remap's maps hold fewer than 2^15 rows: the points as rows of 256 (a large face covers ~10^5 px).
        n = len(uv)
        pad = np.zeros((-n % 256, 2), np.float32)
        maps = np.concatenate([uv, pad]).reshape(-1, 256, 2)
        col = cv2.remap(self.image, np.ascontiguousarray(maps[..., 0]), np.ascontiguousarray(maps[..., 1]),
                        cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).reshape(-1, 3)[:n]
        back = (neutral_points[:, 2] > self.back_z + 0.01) & (neutral_points[:, 1] < self.nape_y)
        col[back] = self.hair
        # The mouth's inside: behind the lips, within their outline.
        deep = np.flatnonzero(neutral_points[:, 2] > self.lip_z + 0.004)
        if len(deep):
            u = np.clip(np.round(uv[deep]).astype(np.int64), 0, np.array(self.lip_mask.shape[::-1]) - 1)
            col[deep[self.lip_mask[u[:, 1], u[:, 0]] > 0]] = self.cavity
        return col


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _triangle_ids(uv: np.ndarray, z: np.ndarray, tri: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W) int32 index of the triangle seen at each pixel (-1: none): the painter's algorithm,
    triangles drawn far to near by their mean depth with OpenCV's filled polygons (1/16 px vertex
    precision).  A long-focus face covers ~10^5 pixels, where the z-buffer rasteriser of
    :func:`hcap.synthetic.depth.rasterize_depth` (per-pixel candidates in numpy) takes seconds a
    frame; for one closed head whose triangles are small against its depth relief the draw order
    by mean depth is what a z-buffer gives.  Triangles behind the camera are dropped."""
    W, H = size
    ids = np.full((H, W), -1, np.int32)
    ok = (z[tri] > 0.05).all(1)
    pts = np.round(uv[tri] * 16).astype(np.int32)           # (F, 3, 2), 4 fractional bits
    lo, hi = pts.min(1), pts.max(1)
    ok &= (hi[:, 0] >= 0) & (hi[:, 1] >= 0) & (lo[:, 0] < W * 16) & (lo[:, 1] < H * 16)
    order = np.flatnonzero(ok)[np.argsort(-z[tri[ok]].mean(1))]
    for t in order.tolist():
        cv2.fillConvexPoly(ids, pts[t], t, lineType=cv2.LINE_8, shift=4)
    return ids


def render_face(world: World, texture: FaceTexture, R: np.ndarray, T: np.ndarray, w_exp: np.ndarray,
                background: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Render the face (pose R, T in colour-camera space, expression w_exp) over ``background``.

    Returns the BGR float32 image (H, W, 3) in [0, 255] (before flash and noise) and the
    camera-space vertices (V, 3).
    """
    face, cam = world.face, world.color_camera
    with torch.no_grad():
        v = face(torch.from_numpy(world.w_id.astype(np.float32))[None],
                 torch.from_numpy(np.asarray(w_exp, np.float32))[None])[0].double().numpy()
    vc = v @ R.T + T
    tri = face.triangles.numpy()
    uv = np.empty((len(vc), 2))
    uv[:, 0] = cam.fx * vc[:, 0] / vc[:, 2] + cam.cx
    uv[:, 1] = cam.fy * vc[:, 1] / vc[:, 2] + cam.cy
    face_id = _triangle_ids(uv, vc[:, 2], tri, cam.size)
    img = background.copy()
    ys, xs = np.nonzero(face_id >= 0)
    if len(ys) == 0:
        return img, vc
    fid = face_id[ys, xs]
    a, b, c = (uv[tri[fid, k]] for k in range(3))
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    area = np.where(np.abs(area) > 1e-12, area, 1e-12)
    w0 = ((b[:, 0] - xs) * (c[:, 1] - ys) - (b[:, 1] - ys) * (c[:, 0] - xs)) / area
    w1 = ((c[:, 0] - xs) * (a[:, 1] - ys) - (c[:, 1] - ys) * (a[:, 0] - xs)) / area
    bary = np.clip(np.stack([w0, w1, 1 - w0 - w1], 1), 0, 1)
    bary /= bary.sum(1, keepdims=True)
    nrm = _vertex_normals(vc, tri)
    neutral = texture.neutral
    n_px = sum(bary[:, k:k + 1] * nrm[tri[fid, k]] for k in range(3))
    n_px /= np.maximum(np.linalg.norm(n_px, axis=1, keepdims=True), 1e-12)
    p_neutral = sum(bary[:, k:k + 1] * neutral[tri[fid, k]] for k in range(3))
    albedo = texture.albedo(p_neutral)
    # Key light from above and slightly left of the camera, plus fill: faces read by their shading.
    light = np.array([-0.3, -0.5, -1.0])
    light /= np.linalg.norm(light)
    lambert = np.clip(n_px @ light, 0, 1)  # outward normals (the model's triangles wind outwards)
    # At most 0.95 of the albedo: the brightest unlit skin (red 200 x 1.15 texture) stays under the
    # sync's bright level (0.9 of white), so only flashes make bright pixels however much face the
    # long-focus frame holds.
    shade = 0.3 + 0.65 * lambert
    img[ys, xs] = albedo * shade[:, None]
    return img, vc


def render_kinect_color(clean_depth_m: np.ndarray, camera: Camera) -> np.ndarray:
    """The Kinect's colour image (registered to depth): the scene shaded from its depth, BGR float32."""
    z = clean_depth_m.astype(np.float64)
    valid = z > 0
    W, H = camera.size
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    P = np.stack([(u - camera.cx) / camera.fx * z, (v - camera.cy) / camera.fy * z, z], -1)
    dx = np.gradient(P, axis=1)
    dy = np.gradient(P, axis=0)
    n = np.cross(dx, dy)
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    light = np.array([0.2, -0.4, -1.0])
    light /= np.linalg.norm(light)
    lam = np.abs(n @ light)
    grey = np.where(valid, 0.25 + 0.55 * lam, 0.1)
    return (grey[..., None] * np.array([180.0, 190.0, 200.0])).astype(np.float32)


def _finish(img: np.ndarray, light: float, flash_map: np.ndarray, strength: float, noise: "_NoiseBank") -> np.ndarray:
    """Add the flash (multiplying the scene's light), sensor noise, quantise to uint8."""
    out = img * (1.0 + strength * light * flash_map)[..., None] if light > 0 else img.copy()
    out += noise.take(out.shape)
    out += 0.5
    return np.clip(out, 0, 255).astype(np.uint8)


class _NoiseBank:
    """Gaussian sensor noise from windows at random offsets into one long buffer (drawing fresh
    normals per frame would cost more than rendering it)."""

    def __init__(self, std: float, size: int, rng: np.random.Generator):
        self.rng = rng
        self.bank = rng.standard_normal(4 * size + 4096, dtype=np.float32) * np.float32(std)

    def take(self, shape: tuple[int, ...]) -> np.ndarray:
        n = int(np.prod(shape))
        start = int(self.rng.integers(0, self.bank.size - n))
        return self.bank[start:start + n].reshape(shape)


def _flash_map(size: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    W, H = size
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    cx, cy = W * rng.uniform(0.4, 0.6), H * rng.uniform(0.4, 0.6)
    g = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * (0.35 * W) ** 2))
    return (np.clip(g - 0.1, 0, None) / 0.9).astype(np.float32)


# -- chessboards -------------------------------------------------------------------------------
def board_image(camera: Camera, cols: int, rows: int, square_m: float, board_to_camera: np.ndarray,
                supersample: int = 2) -> np.ndarray:
    """A chessboard (``cols`` x ``rows`` inner corners; corner (i, j) at (i, j)·square on z = 0, the
    square [0, s]² dark) seen by ``camera``: the printed texture warped by its homography
    (``cv2.warpPerspective`` at ``supersample`` x the resolution, then area-averaged), grey uint8."""
    px = 40  # texture pixels per square
    margin = 1  # white squares around the pattern (the detector needs a quiet zone)
    nx, ny = cols + 1 + 2 * margin, rows + 1 + 2 * margin
    tex = np.full((ny * px, nx * px), 235, np.uint8)
    for j in range(rows + 1):
        for i in range(cols + 1):
            if (i + j) % 2 == 0:
                y0, x0 = (j + margin) * px, (i + margin) * px
                tex[y0:y0 + px, x0:x0 + px] = 25
    # Texture pixel (x, y) -> board metres: corner (0, 0) is the top-left of square (margin+1, margin+1),
    # i.e. texture coordinate (margin+1)·px − 0.5 (pixel centres are integers, pixel edges at ±0.5).
    o = -(margin + 1) * square_m + 0.5 * square_m / px
    S = np.array([[square_m / px, 0, o], [0, square_m / px, o], [0, 0, 1]])
    K = camera.K.copy()
    K[:2] *= supersample
    K[0, 2] = (camera.cx + 0.5) * supersample - 0.5
    K[1, 2] = (camera.cy + 0.5) * supersample - 0.5
    Rt = board_to_camera[:3][:, [0, 1, 3]]
    H = K @ Rt @ S
    W, Hh = camera.size
    big = cv2.warpPerspective(tex, H, (W * supersample, Hh * supersample), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=110)
    return cv2.resize(big, (W, Hh), interpolation=cv2.INTER_AREA)


def board_poses(world: World, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """``n`` board-to-colour-camera poses with the whole board inside both cameras' views."""
    c = world.config
    cols, rows = c.board
    sq = c.square_m
    corners = np.array([[0, 0, 0], [cols - 1, 0, 0], [0, rows - 1, 0], [cols - 1, rows - 1, 0]], float) * sq
    centre = np.array([(cols - 1) / 2 * sq, (rows - 1) / 2 * sq, 0.0])
    M_dc = world.depth_from_color
    out = []
    for _ in range(2000):
        if len(out) == n:
            break
        R = Rotation.from_euler("xyz", [rng.uniform(-25, 25), rng.uniform(-25, 25), rng.uniform(-10, 10)],
                                degrees=True).as_matrix()
        z = rng.uniform(2.2, 3.4)
        t = np.array([rng.uniform(-0.08, 0.08) * z, rng.uniform(-0.06, 0.06) * z, z]) - R @ centre
        B = np.eye(4)
        B[:3, :3], B[:3, 3] = R, t
        ok = True
        for cam, M in ((world.color_camera, np.eye(4)), (world.kinect_camera, M_dc)):
            P = (M @ B @ np.c_[corners, np.ones(4)].T).T[:, :3]
            uv = cam.project(P)
            m = 0.06 * min(cam.size)
            ok &= bool(np.all(P[:, 2] > 0) and np.all(uv > m) and np.all(uv < np.array(cam.size) - m))
        if ok:
            out.append(B)
    if len(out) < n:
        raise RuntimeError(f"found only {len(out)} board poses visible in both cameras")
    return out


# -- the whole session -------------------------------------------------------------------------
def simulate(out: str | os.PathLike, config: SimConfig | None = None, motion: str | os.PathLike | None = None,
             body=None, face=None, progress: bool = True) -> dict:
    """Render a complete synthetic session into ``out`` (see the module doc).

    ``truth.npz`` holds: ``q_depth`` (F, D) body poses in depth-camera space and ``joints_depth``
    (F, J, 3) per Kinect frame; ``head_global_depth`` (F, 3, 3); per face frame ``face_R``
    (Ff, 3, 3), ``face_T`` (Ff, 3), ``w_exp`` (Ff, n_exp), ``blendshapes`` (Ff, 52), ``landmarks_2d``
    (Ff, 68, 2), ``face_visible`` (Ff,); the same face quantities at the Kinect frames' times
    (``*_at_kinect``); ``w_id``; ``depth_from_color``, ``K_color``, ``K_depth``, ``K_kinect640``;
    ``sync_rate``, ``sync_offset_s`` (t_kinect = rate · t_face + offset), ``flashes_world_s``,
    ``flashes_face_s``, ``flashes_kinect_s``; ``board_to_color`` (N, 4, 4); ``fps_face``,
    ``fps_kinect``; ``face_in_head`` (4, 4).

    Returns a summary dict (frame counts, paths).
    """
    cfg = config or SimConfig()
    world = build_world(cfg, motion, body, face)
    out = Path(out)
    for old in [*out.glob("depth/*.png"), *out.glob("calib/*/*.png")]:
        old.unlink()    # a session written here before (another length) must not leave frames behind
    (out / "depth").mkdir(parents=True, exist_ok=True)
    (out / "calib" / "color").mkdir(parents=True, exist_ok=True)
    (out / "calib" / "kinect").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(cfg.seed + 1)
    b = world.body
    rest_root = b.rest_joints[0].double().numpy()

    # Kinect: depth + registered colour, starting at world time 0.
    n_k = int(round(cfg.seconds * cfg.fps_kinect))
    t_k = np.arange(n_k) / cfg.fps_kinect
    q_k = world.pose(t_k)
    room = Room(floor_y=0.0, wall_z=-1.5)
    flash_k = _flash_map(world.depth_camera.size, rng)
    noise_k = _NoiseBank(cfg.noise_std, 3 * int(np.prod(world.depth_camera.size)), rng)
    vid_k = AtomicVideoWriter(out / "kinect_color.avi", cfg.fps_kinect, world.depth_camera.size, cfg.jpeg_quality)
    for k in tqdm(range(n_k), desc="simulate kinect", unit="frame", disable=not progress):
        r = render_depth(b, q_k[k], world.depth_camera, world.kinect_from_model, room, SensorModel(), rng)
        mm = np.round(r.depth_m * 1000.0).clip(0, 65535).astype(np.uint16)
        with atomic_path(out / "depth" / f"{k:06d}.png", suffix=".png") as tmp:
            cv2.imwrite(str(tmp), mm)
        col = render_kinect_color(r.clean_m, world.depth_camera)
        light = flash_light(t_k[k], 1.0 / cfg.fps_kinect, world.flashes_s)
        vid_k.write(_finish(col, light, flash_k, cfg.flash_strength, noise_k))
    vid_k.close()

    # Face camera: starts offset_s before the Kinect and runs to its end.
    n_f = int(math.ceil((cfg.seconds + cfg.offset_s) * cfg.fps_face))
    t_f = np.arange(n_f) / cfg.fps_face - cfg.offset_s
    q_f = world.pose(t_f)
    R_f, T_f = world.face_pose_color(q_f)
    blend_f = world.blendshapes(t_f)
    wexp_f = world.w_exp(blend_f)
    texture = FaceTexture(world.face, world.w_id, seed=cfg.seed)
    W, H = cfg.color_size
    bg = np.empty((H, W, 3), np.float32)
    bg[:] = np.array([105, 112, 118], np.float32)
    bg *= (0.6 + 0.6 * _value_noise((H, W), 40, rng))[..., None]
    flash_c = _flash_map(cfg.color_size, rng)
    noise_c = _NoiseBank(cfg.noise_std, 3 * W * H, rng)
    lm_f = np.zeros((n_f, 68, 2))
    visible = np.zeros(n_f, bool)
    vid_f = AtomicVideoWriter(out / "face.avi", cfg.fps_face, cfg.color_size, cfg.jpeg_quality)
    wid_t = torch.from_numpy(world.w_id.astype(np.float32))[None]
    for f in tqdm(range(n_f), desc="simulate face", unit="frame", disable=not progress):
        img, _ = render_face(world, texture, R_f[f], T_f[f], wexp_f[f], bg)
        with torch.no_grad():
            L3 = world.face.landmarks(wid_t, torch.from_numpy(wexp_f[f].astype(np.float32))[None])[0].double().numpy()
        lm_f[f] = world.color_camera.project(L3 @ R_f[f].T + T_f[f])
        visible[f] = bool(np.all((lm_f[f] >= 0) & (lm_f[f] <= np.array(cfg.color_size) - 1)))
        light = flash_light(t_f[f] + cfg.offset_s, 1.0 / cfg.fps_face, [x + cfg.offset_s for x in world.flashes_s])
        vid_f.write(_finish(img, light, flash_c, cfg.flash_strength, noise_c))
    vid_f.close()

    # Chessboard pairs: the colour camera and the Kinect's 640x480 camera see the same board.
    poses = board_poses(world, cfg.n_boards, rng)
    cols, rows = cfg.board
    for i, B in enumerate(poses):
        for sub, cam, M in (("color", world.color_camera, np.eye(4)), ("kinect", world.kinect_camera, world.depth_from_color)):
            img = board_image(cam, cols, rows, cfg.square_m, M @ B)
            img = np.clip(img.astype(np.float32) + rng.normal(0, 1.5, img.shape), 0, 255).astype(np.uint8)
            with atomic_path(out / "calib" / sub / f"view_{i:02d}.png", suffix=".png") as tmp:
                cv2.imwrite(str(tmp), img)

    # The truth.
    q_depth = pose_in_camera(q_k, rest_root, world.kinect_from_model)
    with torch.no_grad():
        J_depth = b(torch.from_numpy(q_depth).float()).joints.double().numpy()
    G_head = world.head_transform(q_depth)[:, :3, :3]
    t_face_at_k = t_k  # world time of each Kinect frame, at which the face is evaluated
    R_k, T_k = world.face_pose_color(q_k)
    blend_k = world.blendshapes(t_face_at_k)
    truth = dict(
        q_depth=q_depth, q_model=q_k, joints_depth=J_depth, head_global_depth=G_head, joint_names=np.array(b.joint_names),
        face_R=R_f, face_T=T_f, w_exp=wexp_f, blendshapes=blend_f, landmarks_2d=lm_f, face_visible=visible,
        face_R_at_kinect=R_k, face_T_at_kinect=T_k, blendshapes_at_kinect=blend_k, w_exp_at_kinect=world.w_exp(blend_k),
        w_id=world.w_id, expression_names=np.array(world.expression_names),
        depth_from_color=world.depth_from_color, K_color=world.color_camera.K, K_depth=world.depth_camera.K,
        K_kinect640=world.kinect_camera.K, color_size=np.array(cfg.color_size), depth_size=np.array(cfg.depth_size),
        sync_rate=np.array(1.0), sync_offset_s=np.array(-cfg.offset_s),
        flashes_world_s=np.array(world.flashes_s), flashes_face_s=np.array(world.flashes_s) + cfg.offset_s,
        flashes_kinect_s=np.array(world.flashes_s), board_to_color=np.stack(poses),
        fps_face=np.array(cfg.fps_face), fps_kinect=np.array(cfg.fps_kinect), face_in_head=world.face_in_head,
        kinect_from_model=world.kinect_from_model, color_from_model=world.color_from_model,
    )
    save_npz_atomic(out / "truth.npz", **truth)
    if cfg.known_depth_intrinsics:
        world.kinect_camera.save(out / "kinect_intrinsics.json")
    write_text_atomic(out / "session.toml", session_toml(cfg))
    summary = {"out": str(out), "kinect_frames": n_k, "face_frames": n_f, "boards": len(poses),
               "face_visible_frames": int(visible.sum()), "flashes_world_s": list(world.flashes_s),
               "offset_s": cfg.offset_s, "motion": str(motion or DEFAULT_MOTION)}
    log.info("simulate: %s", summary)
    return summary


def session_toml(cfg: SimConfig) -> str:
    """The ``session.toml`` of a simulated session (see :mod:`hcap.session`)."""
    return f"""# A synthetic hcap session written by `hcap simulate` (truth in truth.npz).
[session]
format = "hcap.session"
version = 1

[face]
video = "face.avi"
fps = {cfg.fps_face}

[kinect]
color = "kinect_color.avi"
depth = "depth"
fps = {cfg.fps_kinect}
depth_scale_m = 0.001

[calibration]
color = "calib/color"
depth = "calib/kinect"
board = "{cfg.board[0]}x{cfg.board[1]}"
square_m = {cfg.square_m}
{'depth_intrinsics = "kinect_intrinsics.json"' if cfg.known_depth_intrinsics else ''}
"""
