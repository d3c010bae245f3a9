"""Offline tracking of a whole take: more passes over it (backward, forward, ... with other seeds),
the refinement of every pass's pose, the choice of the pass each frame reports over the whole take
(Viterbi) and the smoothing over time; :func:`run_passes` drives them for both entry points
(:meth:`BodyTracker.fit <hcap.body.track.frame_fit.BodyTracker.fit>` and
:func:`~hcap.body.track.folder.track_folder`)."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from typing import Callable, Iterable

import numpy as np
from scipy.ndimage import gaussian_filter1d
from tqdm import tqdm

from hcap.body.depth import FloorPlane, PersonSegment, TakeFrame
from hcap.body.track.config import FrameFit
from hcap.body.track.sequence import BodySequence, _first_with_person, _no_pose
from hcap.so3 import axis_angle_to_quaternion, quaternion_to_axis_angle

log = logging.getLogger("hcap.body.track")


class TrackingPass:
    """Another pass over a take for offline tracking (``TrackConfig.passes``): its frames in either
    order through a :class:`BodySequence` of its own, each frame's fit kept where it explains the
    depth better than the pose reported so far (:meth:`BodyTracker.choose_pose`).

    ``state``: this pass's sequence's :meth:`BodySequence.state` when resuming it.
    """

    def __init__(self, tracker, state: dict | None = None):
        self.sequence = BodySequence(tracker) if state is None else BodySequence.from_state(tracker, state)
        self.last: FrameFit | None = None   # this pass's fit of the last frame stepped (None: no person)

    def step(self, index: int, seg: PersonSegment | None, reported_pose: np.ndarray,
             reported_tracked: bool = True, compare: bool = True) -> "FrameFit | None":
        """This pass's fit of frame ``index`` (person ``seg``, None for none) when it is the better
        one, else None (``reported_pose`` (D,), from the earlier passes, stays); ``last`` is the fit
        either way.  ``compare`` False: the passes are chosen later, over the whole take
        (:func:`choose_passes` after the refinement), which replaces every reported pose it refines;
        the fit is then returned only where the earlier passes held a pose (no comparison made)."""
        seq = self.sequence
        self.last = None
        if seg is None:
            if seq.q_prev is not None:
                seq.step(None)       # held, as the first pass holds
            return None
        fit = self.last = seq.step(seg)
        if not reported_tracked:     # the earlier passes held a pose here; this one saw a person
            return fit
        if not compare:
            return None
        return fit if seq.tracker.choose_pose(seg, [reported_pose, fit.estimate], key=index) == 1 else None


def pass_plan(passes: int, n_frames: int, seed: int) -> list[tuple[list[int], int]]:
    """The frames (in order) and the seed of each pass after the first (``TrackConfig.passes``):
    backward, forward, backward, ... with the seed raised by one every two passes.

    Example:
        >>> [(frames[0], s) for frames, s in pass_plan(4, 3, seed=0)]
        [(2, 0), (0, 1), (2, 1)]
    """
    plan = []
    for p in range(1, max(1, int(passes))):
        order = list(range(n_frames - 1, -1, -1)) if p % 2 else list(range(n_frames))
        plan.append((order, int(seed) + p // 2))
    return plan


def pass_tracker(tracker, seed: int):
    """``tracker`` itself for its own seed, else a tracker like it with that seed (its own point
    sampling and re-seeding draws: the diversity another pass needs)."""
    if seed == tracker.config.seed:
        return tracker
    return type(tracker)(tracker.body, tracker.camera, tracker.prior, replace(tracker.config, seed=seed))


def _own_previous(refined: np.ndarray, scores: np.ndarray, i: int) -> tuple:
    """A pass's refined poses of frames ``i - 1`` and ``i - 2`` (``refined`` (F, D)), each None where
    that frame was not refined (``scores`` (F,) not finite, or before the first frame)."""
    return tuple(refined[j] if j >= 0 and np.isfinite(scores[j]) else None for j in (i - 1, i - 2))


def choose_passes(scores: np.ndarray, joints: np.ndarray, jump_weight: float) -> np.ndarray:
    """The candidate (pass) reported for each frame (F,): the path through the frames that minimises
    the candidates' scores plus ``jump_weight`` times the mean squared joint displacement (cm²)
    between the candidates reported on consecutive frames (Viterbi, exact).

    Args:
        scores: (P, F) each candidate's score (lower is better; ``inf``: no candidate).  A frame
            without any finite score has none to report (-1) and breaks the path: the frames on
            either side are not compared.
        joints: (P, F, J, 3) each candidate's joint positions in metres.
        jump_weight: 0 chooses each frame's lowest score on its own.

    Frame by frame the scores of the right limb and of a wrong one are often within noise of each
    other, while a wrong limb jumps by decimetres from the frames around it (see
    ``TrackConfig.choice_jump_weight``).

    Example:
        >>> scores = np.array([[1.0, 1.0, 1.0], [1.1, 0.9, 1.1]])        # pass 1 wins frame 1 alone
        >>> joints = np.zeros((2, 3, 1, 3)); joints[1, :, 0, 0] = 0.3      # ... where pass 1 is 30 cm off
        >>> choose_passes(scores, joints, 0.0).tolist(), choose_passes(scores, joints, 0.01).tolist()
        ([0, 1, 0], [0, 0, 0])
    """
    scores = np.asarray(scores, dtype=np.float64)
    joints = np.asarray(joints, dtype=np.float64)
    if scores.ndim != 2 or joints.shape[:2] != scores.shape or joints.ndim != 4 or joints.shape[-1] != 3:
        raise ValueError(f"scores must have shape (P, F) and joints (P, F, J, 3), got {scores.shape} and {joints.shape}")
    P, F = scores.shape
    choice = np.full(F, -1, dtype=np.int64)
    ok = np.isfinite(scores)
    back = np.zeros((F, P), dtype=np.int64)   # back[f, p]: the candidate before p on the best path to it
    cost = None                               # the best path's cost ending in each candidate of frame f
    for f in range(F + 1):
        if f < F and ok[:, f].any():
            u = np.where(ok[:, f], scores[:, f], np.inf)
            if cost is None:
                cost, first = u, f
            else:
                jump = ((joints[:, f, None] - joints[None, :, f - 1]) ** 2).sum(-1).mean(-1) * 1e4   # (P, P before)
                total = cost[None, :] + jump_weight * jump
                back[f] = np.argmin(total, axis=1)
                cost = u + total[np.arange(P), back[f]]
            continue
        if cost is not None:   # a stretch of frames with candidates ended at f - 1: trace it back
            k = int(np.argmin(cost))
            for g in range(f - 1, first - 1, -1):
                choice[g] = k
                k = int(back[g, k])
        cost = None
    return choice


def smooth_poses(poses: np.ndarray, sigma_frames: float) -> np.ndarray:
    """Poses (F, 3 + 3J) smoothed over time by a Gaussian of ``sigma_frames`` (zero phase: offline).

    The root translation is filtered as it is; each rotation as a unit quaternion, signs made
    continuous first (q and -q are the same rotation), the filtered quaternion normalised.  Frame
    by frame the fit carries the depth's noise into the joints; a Gaussian of one frame (at 30 fps)
    averages it out without the lag of a wider one (see ``TrackConfig.output_smoothing_frames``).

    Example:
        >>> q = np.zeros((5, 6)); q[:, 4] = [0.0, 0.2, 0.0, 0.2, 0.0]     # a jittering yaw
        >>> smooth_poses(q, 1.0)[:, 4].round(3).tolist()
        [0.049, 0.091, 0.097, 0.091, 0.049]
        >>> bool(np.array_equal(smooth_poses(q, 0.0), q))
        True
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 2 or (poses.shape[1] - 3) % 3:
        raise ValueError(f"poses must have shape (F, 3 + 3J), got {poses.shape}")
    if not sigma_frames > 0 or len(poses) < 2:
        return poses.copy()
    F = len(poses)
    out = poses.copy()
    out[:, :3] = gaussian_filter1d(poses[:, :3], sigma_frames, axis=0, mode="nearest")
    aa = poses[:, 3:].reshape(F, -1, 3)
    quat = axis_angle_to_quaternion(aa.reshape(-1, 3)).reshape(F, -1, 4)
    flips = np.sign(np.einsum("fjk,fjk->fj", quat[1:], quat[:-1]))
    flips[flips == 0] = 1.0
    quat[1:] *= np.cumprod(flips, axis=0)[..., None]
    quat = gaussian_filter1d(quat, sigma_frames, axis=0, mode="nearest")
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
    out[:, 3:] = quaternion_to_axis_angle(quat.reshape(-1, 4)).reshape(F, -1)
    return out


# -- the one driver of the passes --------------------------------------------------------------------
RECORD_KEYS = ("tracked", "energy", "icp_rms_m", "reseeded", "unexplained", "relocated", "head", "pass")
CANDIDATE_KEYS = ("tracked", "energy", "icp_rms_m", "reseeded", "unexplained", "relocated")


class NoPersonInTake(ValueError):
    """No frame of the take has a person (``first_missing``: why the first frame had none, if known)."""

    def __init__(self, n_frames: int, first_missing=None):
        super().__init__("no frame has a person")
        self.n_frames, self.first_missing = n_frames, first_missing


@dataclass
class TakeProgress:
    """Everything the passes over a take (:func:`run_passes`) have made so far; a checkpoint saves it.

    ``poses``/``tracked_poses``: the reported pose (``FrameFit.estimate``) and the tracked one
    (``FrameFit.q``) of each frame the first pass finished; ``records``: per frame, the
    :data:`RECORD_KEYS` of the fit reported; ``cand_q`` (P, F, D) and ``cand`` ((P, F) per
    :data:`CANDIDATE_KEYS` and ``score``): each pass's pose and record of each frame (the refinement's
    candidates; ``score`` inf until refined).  ``stage`` is the stage under way (0: the first pass,
    1.. the later passes, then the refinement), ``stage_done`` its frames finished and
    ``stage_state`` its :meth:`BodySequence.state` (a later pass).  ``fits``, when kept (the
    in-memory entry), holds the :class:`FrameFit` reported per frame and ``cand_fits`` each pass's.
    """

    sequence: BodySequence
    n_frames: int
    n_passes: int
    poses: list = field(default_factory=list)
    tracked_poses: list = field(default_factory=list)
    records: dict = field(default_factory=lambda: {k: [] for k in RECORD_KEYS})
    cand_q: np.ndarray | None = None
    cand: dict | None = None
    floor: FloorPlane | None = None
    stage: int = 0
    stage_done: int = 0
    stage_state: dict | None = None
    fits: list | None = None
    cand_fits: list | None = None

    def __post_init__(self):
        D = self.sequence.tracker.body.pose_dim
        if self.cand_q is None:
            self.cand_q = np.zeros((self.n_passes, self.n_frames, D))
        if self.cand is None:
            self.cand = {k: np.zeros((self.n_passes, self.n_frames)) for k in CANDIDATE_KEYS}
            self.cand["score"] = np.full((self.n_passes, self.n_frames), np.inf)

    @classmethod
    def start(cls, tracker, n_frames: int, q_start: np.ndarray | None = None, keep_fits: bool = False):
        """A take's progress before its first frame (``q_start``: see :class:`BodySequence`)."""
        n_passes = max(1, tracker.config.passes)
        return cls(BodySequence(tracker, q_start), n_frames, n_passes, fits=[] if keep_fits else None,
                   cand_fits=[[None] * n_frames for _ in range(n_passes)] if keep_fits else None)


def _fit_record(fit: FrameFit, seg: PersonSegment | None, pass_index: int) -> dict:
    """What ``pose.npz`` keeps of a frame's fit besides its pose (``pass_index``: the pass it is from)."""
    return {"tracked": float(fit.tracked), "energy": fit.energy, "icp_rms_m": fit.icp_rms_m, "reseeded": fit.reseeded,
            "unexplained": fit.unexplained, "relocated": float(fit.relocated),
            "head": np.full(3, np.nan) if seg is None else seg.head_center, "pass": float(pass_index)}


Take = Callable[[list, int], Iterable[TakeFrame]]
Checkpoint = Callable[[TakeProgress, "PersonSegment | None", "BodySequence | None"], None]


def in_memory_take(segments: list) -> Take:
    """A :data:`Take` of segments already cut (None: a frame without a person)."""
    def take(order, done: int):
        return (TakeFrame(int(i), segments[i], 0.0, None) for i in list(order)[done:])
    return take


def run_passes(tracker, take: Take, progress: TakeProgress, whole_take: bool = True,
               checkpoint: Checkpoint | None = None, checkpoint_every: int = 25,
               runner: "Callable | None" = None) -> np.ndarray:
    """Track a take and return its reported poses (F, D), smoothed over time: the first pass, and on a
    ``whole_take`` the later passes (``TrackConfig.passes``), the refinement (``refine_iterations``;
    with ``refine_every_pass`` of every pass's pose and the pass each frame reports chosen over the
    take by :func:`choose_passes`) and the smoothing (``output_smoothing_frames``).  The one driver of
    :meth:`BodyTracker.fit` and :func:`~hcap.body.track.folder.track_folder`.

    ``take(order, done)`` gives the frames ``order[done:]`` (:class:`~hcap.body.depth.TakeFrame`), as
    :func:`~hcap.body.depth.segment_take` cuts them; ``progress`` is where the passes stand (a new
    :meth:`TakeProgress.start` or a resumed checkpoint), updated in place; ``checkpoint`` is called
    every ``checkpoint_every`` frames and at each stage's end.  Raises :class:`NoPersonInTake`.
    Without any frame the poses are (0, D).  ``runner`` runs the passes and the refinement instead of
    :func:`serial_passes` (its arguments, its result; :class:`~hcap.body.track.parallel.PassWorkers`:
    on more than one core, the same poses).
    """
    save = checkpoint or (lambda *args: None)
    lead = (runner or serial_passes)(tracker, progress, take, save, checkpoint_every, whole_take)
    D = tracker.body.pose_dim
    if lead is None:
        return np.zeros((0, D))
    for i in range(lead):   # the pose the first frame with a person reports
        progress.poses[i] = progress.poses[lead].copy()
    if progress.fits is not None:
        fits = progress.fits
        for i in range(lead):
            fits[i] = replace(fits[i], q=fits[lead].q.copy(), q_polished=fits[lead].estimate.copy())
    Q_frames = np.asarray(progress.poses)
    return smooth_poses(Q_frames, tracker.config.output_smoothing_frames) if whole_take else Q_frames.copy()


def serial_passes(tracker, progress: TakeProgress, take: Take, save: Checkpoint, checkpoint_every: int,
                  whole_take: bool) -> int | None:
    """The first pass, and on a ``whole_take`` the later passes and the refinement, one after the other
    in this process (what :func:`run_passes` runs by default); returns the first frame with a person
    after the first pass (None: the take has no frames)."""
    _first_pass(progress, take, save, checkpoint_every)
    if not progress.poses:
        return None
    lead = _first_with_person(progress.records["tracked"])
    if whole_take:
        _later_passes(tracker, progress, take, save, checkpoint_every)
        _refine(tracker, progress, take, lead, save, checkpoint_every)
    return lead


def _first_pass(progress: TakeProgress, take: Take, save: Checkpoint, checkpoint_every: int) -> None:
    """The take's first, forward pass from the frame ``progress`` is at; then the frames before the
    first person hold its pose.  Raises :class:`NoPersonInTake`."""
    seq, rec, D = progress.sequence, progress.records, progress.sequence.tracker.body.pose_dim
    first_missing = None   # why the first frame without a person had none
    frames = take(range(progress.n_frames), len(progress.poses))
    try:
        for frame in tqdm(frames, desc="track", unit="frame", initial=len(progress.poses), total=progress.n_frames,
                          disable=None):
            i, seg = frame.index, frame.segment
            if seg is None:
                log.warning("%s; %s", frame.no_person or f"frame {i} has no person",
                            "holding the previous pose" if seq.q_prev is not None
                            else "the frame will hold the first pose found")
                first_missing = first_missing or frame.no_person
            elif progress.floor is None:
                progress.floor = seg.floor   # (the camera stands still: the floor found once serves every later frame)
            # (a take that starts before the person is in view: no pose yet, filled in after the pass)
            fit = _no_pose(D) if seg is None and seq.q_prev is None else seq.step(seg)
            progress.poses.append(fit.estimate)
            progress.tracked_poses.append(fit.q)
            record = _fit_record(fit, seg, 0)
            for k, v in record.items():
                rec[k].append(v)
            progress.cand_q[0, i] = fit.estimate
            for k in CANDIDATE_KEYS:
                progress.cand[k][0, i] = record[k]
            if progress.fits is not None:
                progress.fits.append(fit)
                progress.cand_fits[0][i] = fit if fit.tracked else None
            if (i + 1) % checkpoint_every == 0:
                save(progress, seg, None)
    finally:
        close = getattr(frames, "close", None)
        if close is not None:
            close()   # (a worker process, or a generator: stopped either way)
    if not progress.poses:
        return
    # The frames before the first person hold its pose (tracked False; its first pass's until the
    # reported one is known), as frames after it without one hold the pose before them.
    poses, tracked_poses = progress.poses, progress.tracked_poses
    lead = _first_with_person(rec["tracked"])
    if lead == len(poses):
        raise NoPersonInTake(len(poses), first_missing)
    if lead and not np.isfinite(poses[0]).all():
        log.info("frames 0-%d have no person: they hold the pose of frame %d", lead - 1, lead)
        for i in range(lead):
            poses[i], tracked_poses[i], progress.cand_q[0, i] = poses[lead].copy(), tracked_poses[lead].copy(), poses[lead]
    save(progress, None, None)   # (a stage's end: the next starts from its first frame)


def _later_passes(tracker, progress: TakeProgress, take: Take, save: Checkpoint, checkpoint_every: int) -> None:
    """The passes after the first (:func:`pass_plan`), each frame's fit kept where it is the better one
    (:class:`TrackingPass`), every pass's fit of each frame kept as a candidate of the refinement."""
    cfg, F = tracker.config, progress.n_frames
    rec, cand, cand_q = progress.records, progress.cand, progress.cand_q
    plan = pass_plan(cfg.passes, F, cfg.seed) if F > 1 else []
    # (when the passes are chosen over the take after the refinement, comparing a later pass's fit
    # with the pose reported so far would be overwritten: it is not made)
    compare = not tracker._chooses_over_take(progress.n_passes)
    for p, (order, seed) in enumerate(plan, start=1):
        if p < progress.stage:
            continue
        resuming = p == progress.stage
        later = TrackingPass(pass_tracker(tracker, seed), progress.stage_state if resuming else None)
        progress.stage, progress.stage_done = p, progress.stage_done if resuming else 0
        for frame in tqdm(take(order, progress.stage_done), desc=f"track, pass {p + 1} of {cfg.passes}",
                          unit="frame", initial=progress.stage_done, total=len(order), disable=None):
            i, seg = frame.index, frame.segment
            fit = later.step(i, seg, progress.poses[i], rec["tracked"][i] > 0.5, compare)
            cand["tracked"][p, i] = 0.0
            if later.last is not None:   # (fit, when not None, is later.last)
                record = _fit_record(later.last, seg, p)
                cand_q[p, i] = later.last.estimate
                for k in CANDIDATE_KEYS:
                    cand[k][p, i] = record[k]
                if progress.cand_fits is not None and later.last.tracked:
                    progress.cand_fits[p][i] = later.last
            if fit is not None:
                progress.poses[i] = fit.estimate
                for k, v in record.items():
                    rec[k][i] = v
                if progress.fits is not None:
                    progress.fits[i] = fit
            progress.stage_done += 1
            if progress.stage_done % checkpoint_every == 0:
                save(progress, seg, later.sequence)
        save(progress, None, later.sequence)


def _refine(tracker, progress: TakeProgress, take: Take, lead: int, save: Checkpoint, checkpoint_every: int) -> None:
    """The refinement (``refine_iterations``): every pass's pose of each frame refined along its pass
    and the pass each frame reports chosen over the take (``refine_every_pass``), or the reported pose
    refined against the refined frames before it."""
    cfg, F, P = tracker.config, progress.n_frames, progress.n_passes
    rec, cand, cand_q, poses, fits = progress.records, progress.cand, progress.cand_q, progress.poses, progress.fits
    refine_stage = (len(pass_plan(cfg.passes, F, cfg.seed)) if F > 1 else 0) + 1
    every_pass = tracker._refines_every_pass(P)
    if not (cfg.refine_iterations > 0 and progress.stage <= refine_stage):
        return
    progress.stage_done = progress.stage_done if progress.stage == refine_stage else 0
    progress.stage = refine_stage
    for frame in tqdm(take(range(F), progress.stage_done), desc="refine", unit="frame", initial=progress.stage_done,
                      total=F, disable=None):
        i, seg = frame.index, frame.segment
        if seg is not None and rec["tracked"][i] > 0.5:
            if every_pass:   # each pass's pose refined along its own pass, in place (cand_q)
                seen = [p for p in range(P) if cand["tracked"][p, i] > 0.5]
                qs, sc = tracker.refine_candidates(seg, [cand_q[p, i] for p in seen],
                                                   [_own_previous(cand_q[p], cand["score"][p], i) for p in seen],
                                                   key=i)
                cand_q[seen, i], cand["score"][seen, i] = qs, sc
            else:
                # (the frames before the first person are no motion to be smooth with)
                poses[i] = tracker.refine(seg, poses[i], poses[i - 1] if i > lead else None,
                                          poses[i - 2] if i > lead + 1 else None)
                if fits is not None:
                    fits[i] = replace(fits[i], q_polished=poses[i])
        progress.stage_done += 1
        if progress.stage_done % checkpoint_every == 0:
            save(progress, seg, None)
    if every_pass:
        report_chosen_passes(tracker, progress)


def report_chosen_passes(tracker, progress: TakeProgress) -> None:
    """The pass each frame reports, chosen over the whole take (:meth:`BodyTracker.choose_passes` on
    the refined candidates): its refined pose and its record, into ``progress``."""
    rec, cand, cand_q, poses, fits = progress.records, progress.cand, progress.cand_q, progress.poses, progress.fits
    choice = tracker.choose_passes(cand_q, cand["score"])
    for i in np.flatnonzero(choice >= 0):
        p = int(choice[i])
        poses[i] = cand_q[p, i].copy()
        for key in CANDIDATE_KEYS:
            rec[key][i] = float(cand[key][p, i])
        rec["pass"][i] = float(p)
        if fits is not None:
            fits[i] = replace(progress.cand_fits[p][i], q_polished=poses[i])
