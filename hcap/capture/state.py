"""The per-frame state of capture's first pass in ``OUT/.state``: what a stopped run resumes from.

Each finished frame writes one npz (atomically, compressed) with the content hash of its depth image;
``run.json`` holds the signature of the inputs and settings the frames belong to and the fingerprint
of the inputs' contents (:func:`hcap.io.fingerprint.run_fingerprint`).  A resumed run reads the
consecutive finished frames of a run with the same signature and fingerprint whose depth images are
unchanged, and goes on after the last one; anything else (another take under the same names, a
damaged ``run.json`` or frame state) is warned about and the run starts afresh there.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from hcap.body.depth import saved_silhouette_problem
from hcap.body.track import BodySequence
from hcap.errors import InputError
from hcap.io.arrays import read_npz
from hcap.io.atomic import write_text_atomic
from hcap.io.fingerprint import Field, check_arrays, fingerprint_mismatch, hash_file

log = logging.getLogger(__name__)

# 2: a frame's state holds the tracked body pose q_track beside the reported q; 3: and the body
# sequence's history; 4: the sequence's whole state and the person's silhouette (an exact resume);
# 5: whether the face camera saw the face (face_seen, the body's facing hint).
STATE_VERSION = 5
# The arrays pass 1 writes into each frame's state (and a resumed run reads back); beside them the
# body's BodySequence.state, its keys prefixed "body_".
STATE_KEYS = ("q", "q_track", "previous_mask", "body_ok", "icp_rms_m", "landmarks", "lm_ok", "track_conv", "redetected",
              "face_seen", "P_depth", "T_g", "R_guess", "floor", "seconds")


def state_path(out: Path, k: int) -> Path:
    """Where frame ``k``'s state is kept."""
    return Path(out) / ".state" / f"frame_{k:06d}.npz"


def _manifest_problem(path: Path, signature: str, fingerprint: dict | None) -> str | None:
    """Why the run that wrote ``run.json`` is not this one (None: it is)."""
    try:
        saved = json.loads(path.read_text())
        if not isinstance(saved, dict):
            raise ValueError("not an object")
    except (OSError, UnicodeDecodeError, ValueError):
        return "its run.json cannot be read"
    if saved.get("signature") != signature:
        return "it is of other inputs, frames or settings"
    if fingerprint is not None:
        return fingerprint_mismatch(saved.get("fingerprint") or {}, fingerprint)
    return None


def _state_problem(st, pose_dim: int, depth_file) -> str | None:
    """Why a frame state read back cannot be resumed from (its values, its depth image's content)."""
    why = check_arrays(st, {"q": Field(shape=(pose_dim,), finite=False), "q_track": Field(shape=(pose_dim,), finite=False),
                            "seconds": Field(low=0.0)})
    if why is None and np.asarray(st["body_ok"]).all() and not np.all(np.isfinite(st["q"])):
        why = "a fitted pose holds NaN or infinity"
    if why is None and depth_file is not None and "depth_blake2b" in st:
        try:
            changed = hash_file(depth_file) != str(st["depth_blake2b"])
        except OSError:
            changed = True
        if changed:
            why = f"its depth image {Path(depth_file).name} has changed since"
    return why


def read_states(out: Path, n: int, signature: str, pose_dim: int, depth_hw: tuple, fingerprint: dict | None = None,
                depth_files=None) -> list[dict]:
    """The consecutive finished frames of an earlier run with the same inputs and settings (up to the
    first missing or unusable one, which is warned about: the run restarts there).  ``pose_dim``: the
    body's; ``depth_hw``: the depth frames' (height, width); ``fingerprint``: the inputs' contents
    (None: not compared); ``depth_files``: the take's depth images, whose contents each frame's state
    must match."""
    sig = Path(out) / ".state" / "run.json"
    if not sig.is_file():
        return []
    why = _manifest_problem(sig, signature, fingerprint)
    if why is not None:
        log.warning("%s: not resuming (%s); starting afresh", sig.parent, why)
        return []
    states = []
    for k in range(n):
        p = state_path(out, k)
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
        why = _state_problem(st, pose_dim, None if depth_files is None else depth_files[k])
        if why is not None:
            log.warning("%s: %s; resuming before it", p, why)
            break
        states.append(st)
    return states


def start_states(out: Path, n: int, signature: str, pose_dim: int, depth_hw: tuple, resume: bool,
                 fingerprint: dict | None = None, depth_files=None) -> list[dict]:
    """The frames a run goes on from (``[]``: a fresh start, whose stale frame states are removed),
    with ``run.json`` written for this run's signature and fingerprint."""
    (Path(out) / ".state").mkdir(parents=True, exist_ok=True)
    states = read_states(out, n, signature, pose_dim, depth_hw, fingerprint, depth_files) if resume else []
    if states:
        log.info("resuming at frame %d of %d", len(states), n)
    else:
        for p in (Path(out) / ".state").glob("frame_*.npz"):
            p.unlink()
    write_text_atomic(Path(out) / ".state" / "run.json",
                      json.dumps({"signature": signature, "fingerprint": fingerprint}, default=str) + "\n")
    return states
