"""Build ``hcap/assets/pose_prior_cmu.npz``: the default pose prior, fitted on CMU clips in shared data.

Every clip is retargeted onto the default body (``hcap.body.retarget``) and subsampled to 30 fps; the
prior is a Gaussian of the local joint rotations of joints 1..30 (axis-angle, 90 dimensions) with
shrinkage 0.03 chosen by leave-one-clip-out log-likelihood (``--cv``; ``hcap.body.prior``).

Held out (never used for the prior, so tracking accuracy can be measured on unseen motion):
``cmu_mb/fairmotion_01_01.bvh`` (the only MotionBuilder clip, on the default body's own skeleton),
``cmu_3dsmax/bvh11_131_03.bvh``, ``cmu_daz/indian_14.bvh``, ``cmu_daz/martial_08.bvh`` and
``cmu_daz/salsa_27.bvh``.  ``cmu_daz/standard.bvh`` (the DAZ rest skeleton, 3 frames) is skipped.

Run: ``python scripts/build_pose_prior.py [--out hcap/assets/pose_prior_cmu.npz]``
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np

from hcap._shared import shared_data_dir

log = logging.getLogger("build_pose_prior")

HELD_OUT = [
    "cmu_mb/fairmotion_01_01.bvh",
    "cmu_3dsmax/bvh11_131_03.bvh",
    "cmu_daz/indian_14.bvh",
    "cmu_daz/martial_08.bvh",
    "cmu_daz/salsa_27.bvh",
]
SKIPPED = ["cmu_daz/standard.bvh"]


def clip_lists(mocap: Path) -> tuple[list[Path], list[Path]]:
    """Training and held-out clips under ``mocap``."""
    all_clips = sorted(p for p in mocap.glob("*/*.bvh"))
    rel = {p: p.relative_to(mocap).as_posix() for p in all_clips}
    train = [p for p in all_clips if rel[p] not in HELD_OUT + SKIPPED]
    held = [mocap / h for h in HELD_OUT]
    return train, held


def leave_one_clip_out(train: list[Path], body, fps: float,
                       candidates=("ledoit-wolf", 0.01, 0.03, 0.1, 0.2, 0.4)) -> dict:
    """Mean log-likelihood of each left-out training clip under the prior fitted on the others, per
    shrinkage: how well the prior generalises to motion it has not seen (the held-out test clips
    stay unused)."""
    from hcap.body.prior import GaussianPosePrior, training_angles

    data = training_angles(train, body, fps)
    out = {}
    for s in candidates:
        lls = []
        for i in range(len(data)):
            rest = [d for j, d in enumerate(data) if j != i]
            est = GaussianPosePrior(shrinkage=s).fit(np.concatenate([d[0] for d in rest]), np.concatenate([d[1] for d in rest]))
            lls.append(float(np.mean(est.score_samples(data[i][0]))))
        out[s] = float(np.mean(lls))
    return out


def _shrinkage(text: str):
    """--shrinkage: 'ledoit-wolf' or a number in [0, 1] (argparse reports anything else)."""
    if text == "ledoit-wolf":
        return text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'ledoit-wolf' or a number in [0, 1], got {text!r}") from None
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {value}")
    return value


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "hcap" / "assets" / "pose_prior_cmu.npz")
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--shrinkage", default=0.03, type=_shrinkage,
                    help="'ledoit-wolf' or a value in [0, 1]; the default was chosen by leave-one-clip-out "
                         "log-likelihood on the training clips (--cv prints it)")
    ap.add_argument("--cv", action="store_true", help="print the leave-one-clip-out log-likelihood of candidate shrinkages")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    import torch

    torch.set_num_threads(1)
    from hcap.body.model import SkinnedBody
    from hcap.body.prior import GaussianPosePrior, clip_angles, fit_prior_from_bvh

    mocap = shared_data_dir() / "mocap"
    train, held = clip_lists(mocap)
    body = SkinnedBody.load("default")
    if args.cv:
        for s, ll in leave_one_clip_out(train, body, args.fps).items():
            log.info("shrinkage %s: leave-one-clip-out mean log-likelihood %.2f", s, ll)
    fit = fit_prior_from_bvh(train, body, fps=args.fps, estimator=GaussianPosePrior(shrinkage=args.shrinkage))
    est = fit.estimator
    D = est.mean_.shape[0]
    train_d2 = np.concatenate([est.mahalanobis_sq(clip_angles(p, body, args.fps)[0]) for p in train[:: max(1, len(train) // 8)]])
    held_d2 = {p.relative_to(mocap).as_posix(): est.mahalanobis_sq(clip_angles(p, body, args.fps)[0]) for p in held}
    rest_d2 = float(est.mahalanobis_sq(np.zeros((1, D)))[0])
    figures = {
        "frames": est.num_samples_,
        "clips": len(train),
        "dims": D,
        "shrinkage": est.shrinkage_,
        "median_d2_over_D_train_sample": float(np.median(train_d2) / D),
        "median_d2_over_D_held_out": {k: float(np.median(v) / D) for k, v in held_d2.items()},
        "rest_pose_d2_over_D": rest_d2 / D,
        "fully_observed_dims": int(est.fully_observed_.sum()),
    }
    log.info("figures: %s", json.dumps(figures, indent=1))
    fit.save(args.out, held_out=np.array(HELD_OUT), fps=np.array(args.fps),
             train_clips=np.array([p.relative_to(mocap).as_posix() for p in train]))
    log.info("wrote %s (%.0f kB)", args.out, args.out.stat().st_size / 1024)
    print(json.dumps(figures, indent=1))


if __name__ == "__main__":
    main()
