"""``track_folder``'s checkpoint: where the passes over a take stand (:class:`TakeProgress`), saved
atomically as npz and resumed only when the input and the settings are the same: the frames' names,
the content of every frame the checkpoint covers, the camera, the settings, the body's and the
prior's files and the code's version (:mod:`hcap.io.fingerprint`), and its arrays in range."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
from pathlib import Path

import numpy as np

from hcap.body.depth import FloorPlane, PersonSegment, saved_silhouette_problem
from hcap.body.track.config import TrackConfig
from hcap.body.track.offline import CANDIDATE_KEYS, RECORD_KEYS, TakeProgress
from hcap.body.track.sequence import BodySequence
from hcap.camera import Camera
from hcap.errors import InputError
from hcap.io.arrays import read_npz
from hcap.io.atomic import save_npz_atomic
from hcap.io.fingerprint import FrameHashes, Field, check_arrays, code_version, hash_file

log = logging.getLogger("hcap.body.track")

CAND_KEYS = (*CANDIDATE_KEYS, "score")   # the candidates' arrays (cand_*)


def take_fingerprint(files, camera: Camera, config: TrackConfig, body_name: str, prior_name: str,
                     facing=None) -> str:
    """What a checkpoint must have been made from to be resumed: the frames' names (not their times:
    a run stopped by a broken frame resumes once it is replaced), the camera, the settings, the body
    and the prior; the frames' facing hints (``facing``, see :func:`~hcap.body.track.folder.track_files`)
    when any is given."""
    h = hashlib.sha256()
    for f in files:
        h.update(f"{f.name};".encode())
    h.update(json.dumps(camera.to_dict(), sort_keys=True).encode())
    h.update(json.dumps(dataclasses.asdict(config), sort_keys=True, default=str).encode())
    h.update(f"{body_name}|{prior_name}|{code_version()}".encode())
    for name in (body_name, prior_name):   # the files' contents ("default": the shipped asset's)
        path = _asset_path(name)
        if path is not None:
            h.update(hash_file(path).encode())
    if facing is not None and any(facing):
        h.update(("facing:" + ",".join(map(str, facing))).encode())
    return h.hexdigest()[:16]


def _asset_path(name: str):
    """The file behind a body or prior argument (None: none, or it cannot be read: loading it says so)."""
    if name == "none":
        return None
    if name == "default":   # (the shipped assets are in the code's version)
        return None
    p = Path(name)
    return p if p.is_file() else None


def _values_problem(z, pose_dim: int, n_passes: int, n_files: int) -> str | None:
    """Why a checkpoint's values cannot be resumed from (field by field: kinds, ranges, NaN)."""
    refine_stage = n_passes if n_files > 1 else 1
    why = check_arrays(z, {"q": Field(finite=False), "q_track": Field(finite=False),
                           "tracked": Field(kind="fib", low=0, high=1, finite=True),
                           "pass": Field(kind="fi", low=0, high=max(n_passes - 1, 0), finite=True),
                           "pass_index": Field(shape=(), kind="i", low=1, high=refine_stage, optional=True),
                           "pass_done": Field(shape=(), kind="i", low=0, optional=True),
                           "floor": Field(finite=True, low=-1e6, high=1e6)})
    if why is None:
        tracked = np.asarray(z["tracked"]) > 0.5
        for k in ("q", "q_track"):
            if not np.all(np.isfinite(np.asarray(z[k])[tracked])):
                why = f"{k} holds NaN or infinity for a tracked frame"
                break
    return why


def read_checkpoint(path, fingerprint: str, pose_dim: int, n_files: int, meta_keys: tuple, n_passes: int,
                     cand_keys: tuple, image_hw: tuple, files=None) -> dict | None:
    """The arrays of ``track_folder``'s checkpoint when it can be resumed from, else None with a warning
    saying why (another input or other settings, a truncated or incomplete file, one from an earlier
    version): the run then starts from frame 0 and overwrites it, as an interrupted run must never
    stop a new one."""
    sequence_keys = tuple("sequence_" + k for k in BodySequence.STATE_KEYS)
    try:
        z = read_npz(path, "a body-tracking checkpoint",
                     required=("fingerprint", "q", "q_track", "previous_mask", *meta_keys, *sequence_keys, "cand_q",
                               *("cand_" + k for k in cand_keys)))
    except InputError as exc:
        log.warning("%s; starting from frame 0", exc)
        return None
    if str(z["fingerprint"]) != fingerprint:
        log.warning("%s is from another input or other settings; starting from frame 0", path)
        return None
    n = len(z["q"])
    shapes_ok = (z["q"].shape == (n, pose_dim) and n <= n_files and all(len(z[k]) == n for k in meta_keys)
                 and z["q_track"].shape == (n, pose_dim)
                 and z["cand_q"].shape == (n_passes, n, pose_dim) and all(z["cand_" + k].shape == (n_passes, n)
                                                                          for k in cand_keys))
    if "pass_index" in z:   # a later stage under way: all frames were tracked once
        shapes_ok = shapes_ok and n == n_files and "pass_done" in z and 0 <= int(z["pass_done"]) <= n
    if not shapes_ok:
        log.warning("%s: its arrays disagree in length (an incomplete write?); starting from frame 0", path)
        return None
    why = _values_problem(z, pose_dim, n_passes, n_files)
    if why is None and files is not None:
        if "frame_blake2b" not in z:
            why = "it has no hashes of its frames (an earlier version's)"
        else:
            k = FrameHashes.first_changed(z["frame_blake2b"], list(files[:len(z["frame_blake2b"])]))
            if k is not None or len(z["frame_blake2b"]) < n:
                why = (f"frame {k} ({files[k].name}) has changed since" if k is not None and k < len(files)
                       else "its frames' hashes are incomplete")
    if why is not None:
        log.warning("%s: %s; starting from frame 0", path, why)
        return None

    def state(prefix):
        return {k: z[prefix + k] for k in BodySequence.STATE_KEYS if prefix + k in z}

    # the first pass's sequence, and a later pass's (before the refinement: TrackConfig.passes)
    why = BodySequence.check_state(state("sequence_"), pose_dim)
    refine_stage = n_passes if n_files > 1 else 1
    if why is None and "pass_index" in z and int(z["pass_index"]) < refine_stage:
        why = BodySequence.check_state(state("pass_"), pose_dim)
    if why is None:
        why = saved_silhouette_problem(z["previous_mask"], image_hw)
    if why is not None:
        log.warning("%s: %s; starting from frame 0", path, why)
        return None
    return z


def save_checkpoint(path, fp: str, progress: TakeProgress, last_segment: PersonSegment | None,
                    sequence: BodySequence | None = None, files=None) -> None:
    """Save ``progress`` (``fp``: its :func:`take_fingerprint`); ``last_segment`` is the last frame the stage
    under way read (its silhouette cuts the next frame on resuming; None: that frame had no person or
    the stage ended), ``sequence`` a later pass's :class:`BodySequence`; ``files``: the take's depth
    images, the content hashes of those read so far saved beside them (a resume checks them)."""
    extra = {"sequence_" + k: v for k, v in progress.sequence.state().items()}
    if progress.stage:   # a later stage's progress (what it changed is already in the poses and records)
        extra.update(pass_index=np.array(progress.stage), pass_done=np.array(progress.stage_done))
        if sequence is not None:
            extra.update({"pass_" + k: v for k, v in sequence.state().items()})
    D = progress.sequence.tracker.body.pose_dim
    n = len(progress.poses)
    floor = progress.floor
    if files is not None:
        extra["frame_blake2b"] = FrameHashes([_cached_hash(f) for f in files[:n]]).as_array()
    save_npz_atomic(path, fingerprint=np.array(fp), q=np.asarray(progress.poses).reshape(-1, D),
                    q_track=np.asarray(progress.tracked_poses).reshape(-1, D),
                    floor=np.array([] if floor is None else [*floor.normal, floor.offset]),
                    previous_mask=np.zeros((0, 0), bool) if last_segment is None else last_segment.mask,
                    **{k: np.asarray(v, dtype=np.float64) for k, v in progress.records.items()}, **extra,
                    cand_q=progress.cand_q[:, :n], **{"cand_" + k: v[:, :n] for k, v in progress.cand.items()})


_HASHES: dict = {}


def _cached_hash(path) -> str:
    """A frame's content hash, computed once while its size and modification time stay the same (a
    checkpoint every few frames hashes only the new ones)."""
    st = os.stat(path)
    key = (os.fspath(path), st.st_size, st.st_mtime_ns, st.st_ino)
    if key not in _HASHES:
        if len(_HASHES) > 100_000:
            _HASHES.clear()
        _HASHES[key] = hash_file(path)
    return _HASHES[key]


def resume(path, fp: str, tracker, n_files: int, image_hw: tuple, files=None) -> tuple[TakeProgress, np.ndarray] | None:
    """The progress ``path`` saved and the silhouette of the last frame its stage read (an empty
    array: none), when it can be resumed from (:func:`read_checkpoint`), else None."""
    D = tracker.body.pose_dim
    progress = TakeProgress.start(tracker, n_files)
    z = read_checkpoint(path, fp, D, n_files, RECORD_KEYS, progress.n_passes, CAND_KEYS, image_hw, files)
    if z is None:
        return None
    progress.poses, progress.tracked_poses = list(z["q"]), list(z["q_track"])
    sequence_state = {k: z["sequence_" + k] for k in BodySequence.STATE_KEYS}
    # (its sampling and re-seeding schedule too: a resumed run gives the uninterrupted one's poses)
    progress.sequence = BodySequence.from_state(tracker, sequence_state)
    for k in RECORD_KEYS:
        progress.records[k] = list(z[k])
    if "floor" in z and z["floor"].size == 4:
        progress.floor = FloorPlane(z["floor"][:3].astype(float), float(z["floor"][3]))
    if "pass_index" in z:
        progress.stage, progress.stage_done = int(z["pass_index"]), int(z["pass_done"])
        if "pass_history" in z:
            progress.stage_state = {k: z["pass_" + k] for k in BodySequence.STATE_KEYS}
    n = len(progress.poses)
    progress.cand_q[:, :n] = z["cand_q"]
    for k in progress.cand:
        progress.cand[k][:, :n] = z["cand_" + k]
    cfg = tracker.config
    if progress.stage:
        stage = (f"pass {progress.stage + 1} of {cfg.passes}" if progress.stage < max(1, cfg.passes)
                 else "the refinement")
        log.info("resuming %s after %d of its frames (%s)", stage, progress.stage_done, path)
    else:
        log.info("resuming from frame %d of %d (%s)", n, n_files, path)
    return progress, z["previous_mask"]
