"""The offline passes over a take on more than one core (:class:`PassWorkers`): the later passes and
the refinement of each pass depend on no other pass, so worker processes run some of them beside
this one, and the results are put together in the order the serial driver
(:func:`~hcap.body.track.offline.serial_passes`) makes them: the same poses, bit for bit.

What depends on what (``TrackConfig.passes`` P, the default settings): the first pass (forward) gives
the floor (found on the first frame with a person) and the records the later passes are compared
with; each later pass p (:func:`~hcap.body.track.offline.pass_plan`: backward or forward, its own
seed) needs only the floor; the refinement of pass p (``refine_every_pass``) needs only pass p's poses
and the take's frames in order.  The floor is found first (the first frames segmented as the first
pass segments them), so every pass can start at once; each process then tracks its passes and
refines its share of them (:func:`plan_work`), and this process merges them pass after pass, as the
serial driver does, then chooses the pass each frame reports over the take.

The workers are spawned (a fresh interpreter, as :class:`~hcap.body.depth.SegmentWorker`: safe beside
torch's and OpenCV's thread pools; a script needs the ``if __name__ == "__main__":`` guard) and run
torch on as many threads as this process.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import pickle
import queue
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from tqdm import tqdm

from hcap.body.depth import DepthConfig, FacingHints, FloorPlane, segment_take
from hcap.body.depth.take import _exit_with_parent
from hcap.body.track.offline import (CANDIDATE_KEYS, RECORD_KEYS, TakeProgress, TrackingPass, _first_pass,
                                     _first_with_person, _fit_record, _own_previous, pass_plan, pass_tracker,
                                     report_chosen_passes, serial_passes)
from hcap.body.track.sequence import BodySequence
from hcap.camera import Camera

log = logging.getLogger("hcap.body.track")

# Below this many frames a worker's start (~1-2 s of interpreter and imports) costs more than it saves.
MIN_FRAMES_FOR_WORKERS = 30


def default_workers(n_frames: int, passes: int) -> int:
    """Processes for the offline passes over a take of ``n_frames``: one per core this process may
    run on, at most 2 and at most ``passes``; 1 for a take shorter than :data:`MIN_FRAMES_FOR_WORKERS`."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:   # (not on Linux)
        cores = os.cpu_count() or 1
    return 1 if n_frames < MIN_FRAMES_FOR_WORKERS else max(1, min(2, cores, int(passes)))


@dataclass(frozen=True)
class FileTake:
    """A take of depth files as a worker process reads it: :func:`~hcap.body.depth.segment_take` of
    ``files`` in a given order from the start, the floor given (picklable, unlike a closure)."""

    files: tuple
    camera: Camera
    depth: DepthConfig
    facing: tuple = ()   # a facing hint per file (:class:`~hcap.body.depth.FacingHints`), () none

    def frames(self, order, floor: FloorPlane | None):
        frames = segment_take(list(self.files), self.camera, self.depth, floor, None, list(order))
        return FacingHints(frames, self.facing) if any(self.facing) else frames

    def first_floor(self) -> FloorPlane | None:
        """The floor the first pass keeps: that of the first frame with a person whose floor was found."""
        for frame in self.frames(range(len(self.files)), None):
            if frame.segment is not None and frame.segment.floor is not None:
                return frame.segment.floor
        return None


class PassResult(NamedTuple):
    """One later pass's fit of each frame (in frame order, not the pass's): ``has`` (F,) where it fitted
    a person, ``estimate`` (F, D) its reported pose there, ``records`` its :data:`RECORD_KEYS` there
    (``head`` (F, 3)), and ``state`` its sequence's :meth:`BodySequence.state` at the end."""

    has: np.ndarray
    estimate: np.ndarray
    records: dict
    state: dict


def track_pass(tracker, frames, p: int, seed: int, n_frames: int, progress_bar: bool = False) -> PassResult:
    """Later pass ``p`` (seed ``seed``) over ``frames`` (:class:`~hcap.body.depth.TakeFrame`, in the
    pass's order) as :func:`~hcap.body.track.offline._later_passes` steps it when the passes are chosen
    over the take (no frame-by-frame comparison: its fits do not depend on the other passes)."""
    D = tracker.body.pose_dim
    later = TrackingPass(pass_tracker(tracker, seed))
    has, est = np.zeros(n_frames, bool), np.zeros((n_frames, D))
    records = {k: np.zeros((n_frames, 3) if k == "head" else n_frames) for k in RECORD_KEYS}
    for frame in tqdm(frames, desc=f"track, pass {p + 1}", unit="frame", total=n_frames,
                      disable=None if progress_bar else True):
        later.step(frame.index, frame.segment, None, True, compare=False)
        if later.last is not None:
            i = frame.index
            has[i], est[i] = True, later.last.estimate
            for k, v in _fit_record(later.last, frame.segment, p).items():
                records[k][i] = v
    return PassResult(has, est, records, later.sequence.state())


def refine_passes(tracker, frames, candidates: dict, progress_bar: bool = False) -> dict:
    """The refinement of each pass of ``candidates`` ({p: (poses (F, D), tracked (F,))}) along its own
    pass over ``frames`` (the take in order), as :func:`~hcap.body.track.offline._refine` refines it
    (each pass's pose of a frame refined on its own: the same numbers in any grouping of the passes).
    Returns {p: (refined poses (F, D), scores (F,), inf where not refined)}."""
    out = {p: (np.array(q, dtype=np.float64), np.full(len(t), np.inf)) for p, (q, t) in candidates.items()}
    tracked = {p: np.asarray(t) for p, (_, t) in candidates.items()}
    for frame in tqdm(frames, desc=f"refine passes {', '.join(str(p + 1) for p in sorted(out))}", unit="frame",
                      total=len(next(iter(tracked.values()))), disable=None if progress_bar else True):
        i, seg = frame.index, frame.segment
        seen = [p for p in sorted(out) if tracked[p][i] > 0.5]
        if seg is None or not seen:
            continue
        qs, sc = tracker.refine_candidates(seg, [out[p][0][i] for p in seen],
                                           [_own_previous(out[p][0], out[p][1], i) for p in seen], key=i)
        for p, q, s in zip(seen, qs, sc):
            out[p][0][i], out[p][1][i] = q, s
    return out


def plan_work(n_processes: int, passes: list, refine: list, first_share: float) -> tuple[list, list]:
    """Which process (0: this one) tracks each later pass of ``passes`` and refines each pass of
    ``refine``: greedily to the least loaded, counting a pass or a refinement as one unit and the
    first pass (always this process's) as ``first_share``; a refinement goes, among the least loaded,
    to the process that tracked its pass.  Returns (tracks, refines): per process, its passes.

    Example:
        >>> plan_work(2, [1, 2, 3, 4], [0, 1, 2, 3, 4], 1.0)
        ([[2, 4], [1, 3]], [[2, 4], [0, 1, 3]])
    """
    load = [first_share] + [0.0] * (n_processes - 1)
    tracks: list = [[] for _ in range(n_processes)]
    refines: list = [[] for _ in range(n_processes)]
    owner = {0: 0}
    for p in passes:
        k = min(range(n_processes), key=lambda j: (load[j], j))
        tracks[k].append(p)
        owner[p] = k
        load[k] += 1.0
    for p in refine:
        low = min(load)
        tied = [j for j in range(n_processes) if load[j] == low]
        k = owner.get(p, 0) if owner.get(p, 0) in tied else tied[0]
        refines[k].append(p)
        load[k] += 1.0
    return tracks, refines


def _worker(index: int, jobs, results) -> None:
    """A pass worker's process: its setup, then track and refine jobs from ``jobs``, each result into
    ``results`` (an error once, and the worker stops).  It ends with its parent."""
    _exit_with_parent()
    try:
        tracker = source = floor = None
        n_frames, own = 0, {}
        while True:
            job = jobs.get()
            if job[0] == "stop":
                return
            if job[0] == "setup":
                _, cls, body, camera, prior, config, source, floor, threads = job
                torch.set_num_threads(int(threads))
                tracker = cls(body, camera, prior, config)
                n_frames = len(source.files)
            elif job[0] == "track":
                _, p, order, seed = job
                res = track_pass(tracker, source.frames(order, floor), p, seed, n_frames)
                own[p] = (res.estimate, res.records["tracked"] * res.has)
                results.put(("tracked", p, res, time.process_time(), index))
            elif job[0] == "refine":
                _, group, given = job
                cands = {p: given[p] if p in given else own[p] for p in group}
                refined = refine_passes(tracker, source.frames(range(n_frames), floor), cands)
                results.put(("refined", None, refined, time.process_time(), index))
    except Exception as exc:   # reaches the caller, who raises it
        try:
            pickle.dumps(exc)
        except Exception:
            exc = RuntimeError(f"{type(exc).__name__}: {exc}")
        results.put(("error", None, exc, time.process_time(), index))


class _Workers:
    """The spawned pass workers (``n``), their job queues and one queue of results."""

    def __init__(self, n: int):
        ctx = multiprocessing.get_context("spawn")
        self.results = ctx.Queue()
        self.jobs = [ctx.Queue() for _ in range(n)]
        self.cpu_seconds = [0.0] * n   # each worker's CPU time so far (its start included)
        self.processes = [ctx.Process(target=_worker, name=f"hcap-passes-{k + 1}", daemon=True,
                                      args=(k, self.jobs[k], self.results)) for k in range(n)]
        for proc in self.processes:
            proc.start()

    def send(self, k: int, *job) -> None:
        self.jobs[k].put(job)

    def receive(self):
        """The next result (kind, pass, payload); raises a worker's error, or RuntimeError when one died."""
        while True:
            try:
                kind, p, payload, cpu, k = self.results.get(timeout=0.5)
                break
            except queue.Empty:
                dead = [proc for proc in self.processes if not proc.is_alive()]
                if dead:
                    raise RuntimeError(f"the body passes' worker {dead[0].name} stopped (exit code "
                                       f"{dead[0].exitcode}); its error is printed above (the workers are spawned: "
                                       "a script that starts them must run under if __name__ == '__main__')") from None
        if kind == "error":
            raise payload
        self.cpu_seconds[k] = cpu
        return kind, p, payload

    def close(self, stop_now: bool = False) -> None:
        """Stop the workers: each after its last job, or at once (``stop_now``: an error on this side)."""
        for k, proc in enumerate(self.processes):
            if proc.is_alive() and not stop_now:
                self.jobs[k].put(("stop",))
        for proc in self.processes:
            proc.join(timeout=0.0 if stop_now else 2.0)
            if proc.is_alive():
                proc.terminate()
                proc.join()
        for q in (*self.jobs, self.results):
            q.close()
            q.cancel_join_thread()

    def __enter__(self) -> "_Workers":
        return self

    def __exit__(self, exc_type, *exc) -> None:
        self.close(stop_now=exc_type is not None)


class PassWorkers:
    """A :func:`~hcap.body.track.offline.run_passes` runner: the passes and the refinement on
    ``workers`` processes (this one and ``workers - 1`` spawned), with the poses, records and
    checkpoints of :func:`~hcap.body.track.offline.serial_passes`.

    Used when it can be: a whole take of ``source``'s files with more than one pass and the pass
    chosen over the take (``refine_iterations`` > 0, ``refine_every_pass``), starting at a stage's
    first frame (a run resumed in the middle of a later pass or of the refinement goes on serially).
    Checkpoints are written as each stage is put together: the first pass as it goes, each later
    pass and the refinement when merged.

    :meth:`start` spawns the workers ahead (their interpreter and imports beside other work; ``source``
    may be given later); a run uses them up (one take each); :meth:`close` stops them unused.
    """

    def __init__(self, source: FileTake | None, workers: int):
        self.source, self.workers = source, int(workers)
        self._pool: _Workers | None = None

    def start(self) -> "PassWorkers":
        """Spawn the ``workers - 1`` worker processes now (none for 1)."""
        if self.workers > 1 and self._pool is None:
            self._pool = _Workers(self.workers - 1)
        return self

    def close(self) -> None:
        """Stop workers :meth:`start` spawned and no run used."""
        if getattr(self, "_pool", None) is not None:
            self._pool.close()
            self._pool = None

    def __del__(self):
        self.close()

    def stages(self, tracker, progress: TakeProgress) -> tuple[list, bool] | None:
        """The later passes still to run and whether the refinement is, or None when the run must be serial."""
        cfg, F, P = tracker.config, progress.n_frames, progress.n_passes
        if (self.workers < 2 or F < 2 or P < 2 or progress.fits is not None or len(self.source.files) != F
                or not tracker._chooses_over_take(P)):
            return None
        refine_stage = P   # (pass_plan's P - 1 later passes, then the refinement)
        if 0 < progress.stage and 0 < progress.stage_done and not (progress.stage < refine_stage
                                                                    and progress.stage_done == F):
            return None    # (in the middle of a stage: the serial driver goes on from its frame)
        done = progress.stage if progress.stage_done == 0 else progress.stage + 1
        passes = [p for p in range(1, P) if p >= max(1, done)]
        return passes, done <= refine_stage

    def __call__(self, tracker, progress: TakeProgress, take, save, checkpoint_every: int,
                 whole_take: bool) -> int | None:
        todo = self.stages(tracker, progress) if whole_take else None
        if todo is None:
            return serial_passes(tracker, progress, take, save, checkpoint_every, whole_take)
        passes, refine = todo
        F, P, cfg = progress.n_frames, progress.n_passes, tracker.config
        floor = progress.floor if progress.floor is not None else self.source.first_floor()
        if floor is None:   # (no person anywhere: the first pass says so)
            return serial_passes(tracker, progress, take, save, checkpoint_every, whole_take)
        seeds = dict(enumerate([cfg.seed] + [s for _, s in pass_plan(P, F, cfg.seed)]))
        orders = dict(enumerate([list(range(F))] + [o for o, _ in pass_plan(P, F, cfg.seed)]))
        n = min(self.workers, len(passes) + int(refine) * P)
        if n < 2:
            return serial_passes(tracker, progress, take, save, checkpoint_every, whole_take)
        tracks, refines = plan_work(n, passes, list(range(P)) if refine else [], 1.0 - len(progress.poses) / F)
        log.info("the body passes on %d processes: passes %s here, %s in workers; refinement of passes %s here, %s",
                 n, [p + 1 for p in tracks[0]], [[p + 1 for p in t] for t in tracks[1:]],
                 [p + 1 for p in refines[0]], [[p + 1 for p in r] for r in refines[1:]])
        cpu_start = time.process_time()
        pool, self._pool = self._pool, None
        with pool if pool is not None and len(pool.processes) >= n - 1 else _Workers(n - 1) as workers:
            if workers is not pool and pool is not None:
                pool.close()
            for k in range(1, n):
                workers.send(k - 1, "setup", type(tracker), tracker.body, tracker.camera, tracker.prior, cfg,
                             self.source, floor, torch.get_num_threads())
                for p in tracks[k]:
                    workers.send(k - 1, "track", p, orders[p], seeds[p])
            results, refined, sent = {}, {}, set()

            def send_ready_refines():
                # a worker's refinement once the passes it does not track itself are done (pass 0: the first)
                for k in range(1, n):
                    need = [p for p in refines[k] if p not in tracks[k]]
                    if refines[k] and k not in sent and all(p in results for p in need):
                        given = {p: _candidates(progress, p) if p == 0 else _from_result(results[p]) for p in need}
                        workers.send(k - 1, "refine", refines[k], given)
                        sent.add(k)

            def receive():
                kind, p, payload = workers.receive()
                if kind == "tracked":
                    results[p] = payload
                    send_ready_refines()
                else:
                    refined.update(payload)

            _first_pass(progress, take, save, checkpoint_every)
            _check_floor(progress.floor, floor)
            lead = _first_with_person(progress.records["tracked"])
            results[0] = None   # (pass 0's candidates are progress's own)
            send_ready_refines()
            for p in tracks[0]:
                results[p] = track_pass(tracker, self.source.frames(orders[p], floor), p, seeds[p], F, True)
                send_ready_refines()
            while not all(p in results for p in passes):
                receive()
            for p in passes:   # in order, as the serial driver merges them
                _merge_pass(progress, p, results[p])
                save(progress, None, BodySequence.from_state(pass_tracker(tracker, seeds[p]), results[p].state))
            if refine:
                progress.stage, progress.stage_done = P, 0
                if refines[0]:
                    refined.update(refine_passes(tracker, self.source.frames(range(F), floor),
                                                 {p: _candidates(progress, p) for p in refines[0]}, True))
                while len(refined) < P:
                    receive()
                _merge_refined(tracker, progress, refined, save)
            log.info("the body passes took %.1f s of CPU here and %s s in the workers (their start included)",
                     time.process_time() - cpu_start, ", ".join(f"{c:.1f}" for c in workers.cpu_seconds))
        return lead


def _merge_refined(tracker, progress: TakeProgress, refined: dict, save) -> None:
    """Every pass's refined poses and scores into ``progress`` (the refinement's stage saved as done),
    then the pass each frame reports chosen over the take."""
    for p, (q, score) in refined.items():
        done = np.isfinite(score)
        progress.cand_q[p, done], progress.cand["score"][p, done] = q[done], score[done]
    progress.stage_done = progress.n_frames
    save(progress, None, None)
    report_chosen_passes(tracker, progress)


def _candidates(progress: TakeProgress, p: int) -> tuple[np.ndarray, np.ndarray]:
    """Pass ``p``'s poses (F, D) and tracked flags (F,) in ``progress`` (the refinement's input)."""
    return progress.cand_q[p].copy(), progress.cand["tracked"][p].copy()


def _from_result(res: PassResult) -> tuple[np.ndarray, np.ndarray]:
    """A later pass's poses and tracked flags as the refinement reads them after :func:`_merge_pass`."""
    return res.estimate, res.records["tracked"] * res.has


def _merge_pass(progress: TakeProgress, p: int, res: PassResult) -> None:
    """Later pass ``p``'s fits into ``progress`` as :func:`~hcap.body.track.offline._later_passes` puts
    them: every fit a candidate, and the reported pose and record where the earlier passes held a pose."""
    rec, cand, cand_q = progress.records, progress.cand, progress.cand_q
    for i in range(progress.n_frames):
        cand["tracked"][p, i] = 0.0
        if not res.has[i]:
            continue
        cand_q[p, i] = res.estimate[i]
        for k in CANDIDATE_KEYS:
            cand[k][p, i] = res.records[k][i]
        if not rec["tracked"][i] > 0.5:   # (the earlier passes held a pose here; this one saw a person)
            progress.poses[i] = res.estimate[i].copy()
            for k in RECORD_KEYS:
                rec[k][i] = res.records[k][i].copy() if k == "head" else float(res.records[k][i])
    progress.stage, progress.stage_done = p, progress.n_frames


def _check_floor(found: FloorPlane | None, given: FloorPlane) -> None:
    """The floor the first pass kept must be the one the workers were given (found the same way)."""
    if found is None or not (np.array_equal(found.normal, given.normal) and found.offset == given.offset):
        raise RuntimeError(f"the first pass kept another floor ({found}) than the one found for the passes' "
                           f"workers ({given})")
