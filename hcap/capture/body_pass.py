"""The body tracked offline over the whole take, after capture's first pass (the accurate mode)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hcap.body.track import BodyTracker, track_files
from hcap.body.track.checkpoint import take_fingerprint
from hcap.body.track.offline import NoPersonInTake
from hcap.body.track.parallel import PassWorkers
from hcap.camera import Camera
from hcap.capture.config import CaptureConfig
from hcap.errors import InputError


def offline_body(out: Path, files: list, camera: Camera, body, prior, cfg: CaptureConfig,
                 depth_source: str, facing=None, workers: "PassWorkers | int | None" = None,
                 restart: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The take's body poses (F, D) in depth-camera space as ``hcap body track`` reports them (its
    passes over the take, the refinement, the choice of pass and the smoothing), and the same before
    the smoothing.  Checkpointed in ``OUT/.state/body_passes.npz``: a stopped run resumes there
    (``restart``: the checkpoint is not read, as ``capture(resume=False)`` reads no state).
    ``facing``: a hint per frame (``track_files``: "toward" where the face camera tracked the face);
    None or all "": bit for bit ``hcap body track``.  ``workers``: the processes the passes run on
    (:func:`~hcap.body.track.folder.track_files`'s).

    Raises:
        InputError: no frame of the take has a person (naming ``depth_source``).
    """
    tracker = BodyTracker(body, camera, prior=prior, config=cfg.body)
    fingerprint = take_fingerprint(files, camera, cfg.body, cfg.body_model, cfg.pose_prior, facing)
    try:
        Q, progress = track_files(tracker, files, Path(out) / ".state" / "body_passes.npz", fingerprint,
                                  restart=restart, facing=facing, workers=workers)
    except NoPersonInTake:
        raise InputError(depth_source, "no person found in any depth frame") from None
    return Q, np.asarray(progress.poses)
