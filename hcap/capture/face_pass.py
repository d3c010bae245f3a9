"""Capture's second pass: the face fit over the take, with the depth translation prior T_g."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from hcap.camera import Camera
from hcap.capture.config import CaptureConfig
from hcap.capture.timing import StageTimer
from hcap.face.tracker import FaceTracker


def fit_faces(model, cam: Camera, landmarks: np.ndarray, lm_ok: np.ndarray, T_g: np.ndarray, R_guess: np.ndarray,
              c_face: np.ndarray, cfg: CaptureConfig, timer: StageTimer, use_prior: bool,
              stage: str = "face fit") -> tuple[list[dict], np.ndarray]:
    """Face fits per frame (dicts of R axis-angle, T, w_id, w_exp, rmse_px, ok) and their ``ok`` (F,).

    The identity is learnt from keyframes, then each frame with landmarks is tracked warm-started from
    the previous one; ``use_prior``: with the depth head centre's translation prior (else colour only).
    Then, unless ``cfg.realtime``, the offline stage (:meth:`FaceTracker.smooth`) refines the tracked
    frames together, their expressions tied to the frames before and after.
    """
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
        tracker = FaceTracker(model, cam, cfg.face_fit)
        tracker.fit([landmarks[k] for k in ok_idx], [prior_of(k, R_guess[k]) for k in ok_idx])
        R_prev = None
        tracked: list[tuple] = []        # (frame, fit, prior) of the frames with a usable fit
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
                # (0.25 degrees moves a point 0.7 m from the origin by 3 mm).
                for _ in range(cfg.prior_refits):
                    R1 = Rotation.from_rotvec(fit.rotation).as_matrix()
                    moved = np.degrees(np.arccos(np.clip((np.trace(R0.T @ R1) - 1) / 2, -1, 1)))
                    if moved <= 0.25:
                        break
                    fit = tracker.track_frame(landmarks[k], prior_of(k, R1), f"frame {k}", refit=True)
                    R0 = R1
            iod = float(np.linalg.norm(landmarks[k][36] - landmarks[k][45]))
            ok = bool(np.isfinite(fit.rmse_px) and fit.rmse_px <= cfg.face_max_rmse_iod * iod)
            if not ok:
                tracker.reset()
            R_prev = Rotation.from_rotvec(fit.rotation).as_matrix() if ok else None
            if ok:
                tracked.append((k, fit, prior_of(k, R0)))
            out.append(dict(R=fit.rotation, T=fit.translation, w_id=fit.w_id, w_exp=fit.w_exp, rmse_px=fit.rmse_px, ok=ok))
    if not cfg.realtime and len(tracked) > 1:
        with timer(stage + " (offline)"):
            ks = np.array([k for k, _, _ in tracked])
            smoothed = tracker.smooth([landmarks[k] for k in ks], [tg for _, _, tg in tracked],
                                      [f for _, f, _ in tracked], np.diff(ks) == 1)
            for k, fit in zip(ks, smoothed):
                out[k].update(R=fit.rotation, T=fit.translation, w_id=fit.w_id, w_exp=fit.w_exp, rmse_px=fit.rmse_px)
    return out, np.array([o["ok"] for o in out])
