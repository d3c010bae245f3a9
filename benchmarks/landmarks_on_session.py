"""The landmark cascade on a simulated session's face video, against its true landmarks: does it follow the expressions?

    python benchmarks/landmarks_on_session.py SESSION_DIR [--models default OTHER.onnx ...]
        [--out benchmarks/results/landmarks_on_session.json]

``SESSION_DIR`` is a session written by ``hcap simulate`` or ``hcap demo`` (``DIR/session``: its
``face.avi`` and ``truth.npz``).  Each model runs in capture's landmark tracker
(:func:`hcap.capture.landmarks.head_guided_tracker`, capture's default settings) with the true
landmarks as the tracker's hint (capture's hint is the depth head; it matters only where the
tracker re-detects).  Per model, over the face frames: NME (inter-ocular, mean), the constant part
of the error (each landmark's mean error vector over the take, its length averaged over the
landmarks) and the eye, mouth and jaw-line errors; and whether the shape follows the expression:
the correlation over the take of each eye's aperture (mean lid distance / eye width) and of the
mouth's width (corners / outer eye corners) with the same measures of the true landmarks, and the
aperture's range (the truth's blinks close to ~0.05).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

from hcap._shared import REPO_ROOT
from hcap.io.frames import VideoFile
from training.augment import eye_apertures


def read_face_video(session: Path) -> list[np.ndarray]:
    """The session's face video as capture reads it: grey uint8 frames."""
    from hcap.face.landmarks import to_gray_u8

    return [to_gray_u8(f.image) for f in VideoFile(session / "face.avi")]


def track(model: str, frames: list[np.ndarray], truth: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """(F, 68, 2) points of capture's tracker with ``model`` (NaN where lost or not visible)."""
    from hcap.capture.config import LandmarkTrackConfig
    from hcap.capture.landmarks import head_guided_tracker
    from hcap.face.landmarks import LandmarkDetector

    tracker = head_guided_tracker(LandmarkDetector(model), LandmarkTrackConfig())
    out = np.full((len(frames), 68, 2), np.nan)
    for k, gray in enumerate(frames):
        if not visible[k]:
            tracker.reset()
            continue
        r = tracker.update(gray, hint=truth[k], frame=k)
        if r.points is not None:
            out[k] = r.points
    return out


def figures(pred: np.ndarray, gt: np.ndarray) -> dict:
    """Accuracy and expression-following figures of tracked points (N, 68, 2) against the truth (N, 68, 2)."""
    io = np.linalg.norm(gt[:, 45] - gt[:, 36], axis=-1)
    err = np.linalg.norm(pred - gt, axis=-1) / io[:, None]
    bias = np.linalg.norm(((pred - gt) / io[:, None, None]).mean(0), axis=-1)
    ap_p, ap_g = eye_apertures(pred), eye_apertures(gt)
    width = lambda p: np.linalg.norm(p[:, 54] - p[:, 48], axis=-1) / np.linalg.norm(p[:, 45] - p[:, 36], axis=-1)  # noqa: E731
    r = lambda a, b: float(np.corrcoef(a, b)[0, 1])  # noqa: E731
    return {"frames": len(gt), "nme_interocular": float(100 * err.mean()), "constant_part": float(100 * bias.mean()),
            "eyes_nme": float(100 * err[:, 36:48].mean()), "mouth_nme": float(100 * err[:, 48:68].mean()),
            "jaw_nme": float(100 * err[:, :17].mean()),
            "eye_aperture_r": [r(ap_p[:, 0], ap_g[:, 0]), r(ap_p[:, 1], ap_g[:, 1])],
            "eye_aperture_min": [float(ap_p.min()), float(ap_g.min())],
            "mouth_width_r": r(width(pred), width(gt)),
            "largest_constant_errors": {int(i): round(float(100 * bias[i]), 1) for i in np.argsort(bias)[::-1][:6]}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("session", help="a simulated session folder (face.avi, truth.npz)")
    ap.add_argument("--models", nargs="+", default=["default"], help="landmark models (ONNX; 'default' = the shipped one)")
    ap.add_argument("--out", default=str(REPO_ROOT / "benchmarks" / "results" / "landmarks_on_session.json"))
    args = ap.parse_args()
    session = Path(args.session)
    truth = np.load(session / "truth.npz", allow_pickle=False)
    frames = read_face_video(session)
    n = min(len(frames), len(truth["landmarks_2d"]))
    gt, visible = truth["landmarks_2d"][:n], truth["face_visible"][:n]
    result = {"session": str(session.resolve()), "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
              "host": platform.node(), "models": {}}
    for model in args.models:
        pred = track(model, frames[:n], gt, visible)
        ok = visible & np.isfinite(pred).all(axis=(1, 2))
        result["models"][model] = f = figures(pred[ok], gt[ok])
        print(f"{model}: NME {f['nme_interocular']:.2f} % (constant part {f['constant_part']:.2f} %), "
              f"eye aperture r {f['eye_aperture_r'][0]:.2f} / {f['eye_aperture_r'][1]:.2f} "
              f"(min {f['eye_aperture_min'][0]:.2f}, truth {f['eye_aperture_min'][1]:.2f}), mouth width r {f['mouth_width_r']:.2f}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
