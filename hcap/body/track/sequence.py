"""What tracking one take carries from frame to frame (:class:`BodySequence`): the poses the next
fit starts from and the recent fits, with a state that resumes it exactly."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from hcap.body.depth import PersonSegment
from hcap.body.track.config import FrameFit
from hcap.body.track.energy import _set_generator_state


class RecentFit(NamedTuple):
    """What a :class:`BodySequence` keeps of each recent fit: limb re-seeding's retry schedule
    (:func:`reseed_due`) reads these; ``icp_rms_m`` is kept in the saved state as a record."""

    tracked: bool
    icp_rms_m: float
    reseed_tried: bool
    reseeded: int

    @classmethod
    def of(cls, fit: FrameFit) -> "RecentFit":
        return cls(bool(fit.tracked), float(fit.icp_rms_m), bool(fit.reseed_tried), int(fit.reseeded))


class BodySequence:
    """What tracking one take carries from frame to frame: the two tracked poses (``FrameFit.q``) the
    next fit starts from, the recent fits (limb re-seeding's retry schedule, :func:`reseed_due`) and
    the last frame's :func:`depth_signature` (a frame whose depth did not move starts from the last
    pose, not the constant-velocity guess: :func:`depth_is_still`).  The one loop ``hcap body track``,
    ``hcap capture``, :meth:`BodyTracker.fit` and the benchmark share.  :meth:`state` and :meth:`from_state` carry all
    of it, with the tracker's point sampling, across an interrupted run.

    Args:
        tracker: the :class:`BodyTracker`.
        q_start: (K, D) the poses to go on from (to resume a run): a sequence's :attr:`history`, or
            the tracked poses of the frames just before; None to start a take.
        reseed: limb re-seeding on later frames when due; the first frame is always re-seeded (the
            rest pose it starts from leaves a dancer's raised arm by the body).
        last_estimate: (D,) the last reported pose (``FrameFit.estimate``) of a resumed run, which a
            frame without a person holds; ``q_start[-1]`` when None.

    ``last_estimate`` is the reported pose of the last frame stepped.
    """

    window = 30   # recent fits kept (and saved in the state; re-seeding looks at the last few)

    def __init__(self, tracker, q_start: np.ndarray | None = None, reseed: bool = True,
                 last_estimate: np.ndarray | None = None):
        self.tracker = tracker
        self.reseed = reseed
        self.q_prev = self.q_prev2 = None
        self.last_estimate = None if last_estimate is None else np.asarray(last_estimate, dtype=np.float64)
        self.recent: list[RecentFit] = []
        self.signature: np.ndarray | None = None   # the last frame's depth_signature (None: no person)
        if q_start is not None and len(q_start):
            q_start = np.asarray(q_start, dtype=np.float64)
            self.q_prev = q_start[-1]
            self.q_prev2 = q_start[-2] if len(q_start) > 1 else None
            if self.last_estimate is None:
                self.last_estimate = self.q_prev

    @property
    def history(self) -> np.ndarray:
        """(K, D), K <= 2: the poses the next frame starts from, oldest first (``q_start`` resumes them):
        the last two tracked poses, the older one with the angles of a limb the last frame re-seeded
        (all of it after a relocation) set to the newer one's (see :meth:`step`)."""
        D = self.tracker.body.pose_dim
        return np.asarray([q for q in (self.q_prev2, self.q_prev) if q is not None], dtype=np.float64).reshape(-1, D)

    STATE_KEYS = ("history", "last_estimate", "recent", "sampling", "depth_signature")

    def state(self) -> dict[str, np.ndarray]:
        """What the next frames' fits depend on, as arrays (a checkpoint saves them;
        :meth:`from_state` goes on exactly as this sequence would): ``history`` (K, D) (see
        :attr:`history`), ``last_estimate`` (1 or 0, D), ``recent`` (R, 4) the recent fits'
        :class:`RecentFit` fields, ``sampling`` the tracker's :attr:`BodyTracker.sampling_state`
        (a 0-d string array) and ``depth_signature`` the last frame's :func:`depth_signature`
        (2, h, w), (0, 0, 0) when it had no person."""
        D = self.tracker.body.pose_dim
        last = np.zeros((0, D)) if self.last_estimate is None else self.last_estimate.reshape(1, D)
        recent = np.array([tuple(r) for r in self.recent], dtype=np.float64).reshape(-1, 4)
        sig = np.zeros((0, 0, 0), np.float32) if self.signature is None else self.signature
        return {"history": self.history, "last_estimate": last, "recent": recent,
                "sampling": np.array(self.tracker.sampling_state), "depth_signature": sig}

    @classmethod
    def check_state(cls, state, pose_dim: int) -> str | None:
        """Why ``state`` (the arrays of :meth:`state`) cannot be resumed from for a body of ``pose_dim``
        pose entries, or None when it can."""
        missing = [k for k in cls.STATE_KEYS if k not in state]
        if missing:
            return f"it lacks {', '.join(missing)}"
        history, last, recent = (np.asarray(state[k]) for k in ("history", "last_estimate", "recent"))
        if history.ndim != 2 or history.shape[1] != pose_dim or len(history) > 2:
            return f"history has shape {list(history.shape)}, expected (K <= 2, {pose_dim})"
        if last.ndim != 2 or last.shape[1] != pose_dim or len(last) > 1:
            return f"last_estimate has shape {list(last.shape)}, expected (0 or 1, {pose_dim})"
        if recent.ndim != 2 or recent.shape[1] != 4 or len(recent) > cls.window:
            return f"recent has shape {list(recent.shape)}, expected (R <= {cls.window}, 4)"
        sig = np.asarray(state["depth_signature"])
        if sig.ndim != 3 or (sig.size and sig.shape[0] != 2):
            return f"depth_signature has shape {list(sig.shape)}, expected (2, h, w) or (0, 0, 0)"
        try:
            _set_generator_state(np.random.default_rng(), state["sampling"])
        except ValueError as exc:
            return f"sampling: {exc}"
        return None

    @classmethod
    def from_state(cls, tracker, state, reseed: bool = True) -> "BodySequence":
        """The sequence :meth:`state` saved, on ``tracker`` (its point sampling set back too).  Raises
        ValueError saying what does not fit (:meth:`check_state`)."""
        why = cls.check_state(state, tracker.body.pose_dim)
        if why is not None:
            raise ValueError(f"not a body sequence's state: {why}")
        last = np.asarray(state["last_estimate"], dtype=np.float64)
        seq = cls(tracker, np.asarray(state["history"], dtype=np.float64), reseed=reseed,
                  last_estimate=last[0] if len(last) else None)
        seq.recent = [RecentFit(bool(t), float(r), bool(tried), int(limb)) for t, r, tried, limb in state["recent"]]
        sig = np.asarray(state["depth_signature"], dtype=np.float32)
        seq.signature = sig if sig.size else None
        tracker.sampling_state = str(state["sampling"])
        return seq

    def step(self, seg: PersonSegment | None) -> FrameFit:
        """Fit the next frame's person ``seg``; None (no person) holds the last pose (``tracked``
        False), which then counts as a still frame.  Raises ValueError when the first frame has none."""
        if seg is None:
            if self.q_prev is None:
                raise ValueError("no pose to hold: the first frame has no person")
            fit = FrameFit(q=self.q_prev.copy(), energy=float("nan"), iterations=0, icp_rms_m=float("nan"),
                           tracked=False, q_polished=None if self.last_estimate is None else self.last_estimate.copy())
            self.signature = None
        else:
            cfg = self.tracker.config
            first = self.q_prev is None
            reseed = first or (self.reseed and reseed_due(self.recent, cfg.reseed_retry_every))
            signature = depth_signature(seg, cfg.still_block_px) if cfg.still_changed_share > 0 else None
            # The depth did not move: the last two poses differ by the fit's progress, not by motion.
            still = (self.signature is not None and signature is not None
                     and depth_is_still(self.signature, signature, cfg.still_changed_share, cfg.still_coverage,
                                        cfg.still_depth_m))
            fit = self.tracker.track_frame(seg, self.q_prev, self.q_prev if still else self.q_prev2, reseed=reseed)
            self.signature = signature
        self.recent = self.recent[-(self.window - 1):] + [RecentFit.of(fit)]
        self.q_prev2, self.q_prev = self.q_prev, fit.q
        if self.q_prev2 is not None and (fit.relocated or fit.reseeded):
            # A limb re-seeding brought back (or the whole body, found again) jumped to its pose: the
            # next frame's constant-velocity start and smoothness term would throw it on by as much
            # again.  No velocity across the jump.
            q2 = np.array(self.q_prev2, dtype=np.float64)
            cols = slice(None) if fit.relocated else self.tracker._limbs[fit.reseeded - 1].columns.numpy()
            q2[cols] = fit.q[cols]
            self.q_prev2 = q2
        self.last_estimate = fit.estimate
        return fit


def depth_signature(seg: PersonSegment, block_px: int = 16) -> np.ndarray:
    """(2, h, w) float32: the share of each ``block_px`` square of the image the person covers, and
    the mean depth (metres) of the person's readings in it (0 where none): what
    :func:`depth_is_still` compares (block means, so that a sensor's per-pixel noise averages out)."""
    b = int(block_px)
    if b < 1:
        raise ValueError(f"block_px must be at least 1, got {block_px}")
    H, W = seg.mask.shape
    h, w = -(-H // b), -(-W // b)
    mask = np.zeros((h * b, w * b), np.float32)
    mask[:H, :W] = seg.mask
    depth = np.zeros_like(mask)
    depth[:H, :W] = np.where(seg.mask, seg.depth_m, 0.0)
    read = (depth > 0).astype(np.float32)
    blocks = lambda a: a.reshape(h, b, w, b).sum(axis=(1, 3))   # noqa: E731
    n_read = blocks(read)
    mean_depth = np.divide(blocks(depth), n_read, out=np.zeros((h, w), np.float32), where=n_read > 0)
    return np.stack([blocks(mask) / (b * b), mean_depth]).astype(np.float32)


def depth_is_still(before: np.ndarray, after: np.ndarray, changed_share: float, coverage: float,
                   depth_m: float) -> bool:
    """Whether the person's depth did not move between two frames' :func:`depth_signature`: at most
    ``changed_share`` of the blocks either covers (by more than ``coverage``) changed, by more than
    ``coverage`` of their area or, where both are at least half covered (the mean of fewer readings
    is the sensor's noise), by more than ``depth_m`` of their mean depth at 2.5 m, growing with the
    square of the depth beyond (a Kinect's quantisation step does).

    Example:
        >>> a = np.zeros((2, 4, 4), np.float32); a[0, 1:3, 1:3] = 1; a[1, 1:3, 1:3] = 2.0
        >>> b = a.copy(); b[1, 1, 1] = 2.005
        >>> depth_is_still(a, b, 0.02, 0.1, 0.01), depth_is_still(a, np.roll(a, 1, axis=2), 0.02, 0.1, 0.01)
        (True, False)
    """
    if before.shape != after.shape:
        return False
    (cov_a, z_a), (cov_b, z_b) = before, after
    occupied = (cov_a > coverage) | (cov_b > coverage)
    if not occupied.any():
        return False
    tolerance = depth_m * np.maximum(1.0, (np.maximum(z_a, z_b) / 2.5) ** 2)
    full = (cov_a >= 0.5) & (cov_b >= 0.5)
    changed = (np.abs(cov_a - cov_b) > coverage) | (full & (np.abs(z_a - z_b) > tolerance))
    return bool((changed & occupied).sum() <= changed_share * occupied.sum())


def reseed_due(recent_fits, retry_every: int) -> bool:
    """Whether the next frame may try limb re-seeding: not while one of the last ``retry_every - 1``
    frames tried it in vain (the limb is then usually hidden and the data cannot place it; trying
    every frame would cost ~50 ms each)."""
    k = max(0, int(retry_every) - 1)
    return not any(f.reseed_tried and not f.reseeded for f in (list(recent_fits)[-k:] if k else []))


def _first_with_person(tracked) -> int:
    """The index of the first frame a person was tracked in (``tracked``: a flag per frame), or the
    number of frames when none was: the frames before it hold the pose it reports."""
    return next((i for i, t in enumerate(tracked) if t), len(tracked))


def _no_pose(pose_dim: int) -> FrameFit:
    """The fit of a take's frame without a person before any pose (NaN, not tracked)."""
    nan = float("nan")
    return FrameFit(q=np.full(pose_dim, np.nan), energy=nan, iterations=0, icp_rms_m=nan, tracked=False)
