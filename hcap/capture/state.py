"""The per-frame state of capture's first pass in ``OUT/.state``: what a stopped run resumes from.

Each finished frame writes one npz (atomically); ``run.json`` holds the signature of the inputs and
settings the frames belong to.  A resumed run reads the consecutive finished frames of a run with the
same signature and goes on after the last one.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from hcap.body.depth import saved_silhouette_problem
from hcap.body.track import BodySequence
from hcap.errors import InputError
from hcap.io.arrays import read_npz
from hcap.io.atomic import write_text_atomic

log = logging.getLogger(__name__)

# 2: a frame's state holds the tracked body pose q_track beside the reported q; 3: and the body
# sequence's history; 4: the sequence's whole state and the person's silhouette (an exact resume).
STATE_VERSION = 4
# The arrays pass 1 writes into each frame's state (and a resumed run reads back); beside them the
# body's BodySequence.state, its keys prefixed "body_".
STATE_KEYS = ("q", "q_track", "previous_mask", "body_ok", "icp_rms_m", "landmarks", "lm_ok", "track_conv", "redetected",
              "P_depth", "T_g", "R_guess", "floor", "seconds")


def state_path(out: Path, k: int) -> Path:
    """Where frame ``k``'s state is kept."""
    return Path(out) / ".state" / f"frame_{k:06d}.npz"


def read_states(out: Path, n: int, signature: str, pose_dim: int, depth_hw: tuple) -> list[dict]:
    """The consecutive finished frames of an earlier run with the same inputs and settings (up to the
    first missing or unusable one, which is warned about: the run restarts there).  ``pose_dim``: the
    body's; ``depth_hw``: the depth frames' (height, width)."""
    sig = Path(out) / ".state" / "run.json"
    if not sig.is_file() or json.loads(sig.read_text()).get("signature") != signature:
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
        states.append(st)
    return states


def start_states(out: Path, n: int, signature: str, pose_dim: int, depth_hw: tuple, resume: bool) -> list[dict]:
    """The frames a run goes on from (``[]``: a fresh start, whose stale frame states are removed),
    with ``run.json`` written for this run's signature."""
    (Path(out) / ".state").mkdir(parents=True, exist_ok=True)
    states = read_states(out, n, signature, pose_dim, depth_hw) if resume else []
    if states:
        log.info("resuming at frame %d of %d", len(states), n)
    else:
        for p in (Path(out) / ".state").glob("frame_*.npz"):
            p.unlink()
    write_text_atomic(Path(out) / ".state" / "run.json", json.dumps({"signature": signature}) + "\n")
    return states
