"""A take's frames in order, as a tracker reads them: :func:`segment_take` and its worker process
(:class:`SegmentWorker`), and the previous frame's person rebuilt from a saved silhouette."""

from __future__ import annotations

import dataclasses
import logging
import multiprocessing
import multiprocessing.connection
import os
import pickle
import queue
import threading
import time
from typing import Iterator, NamedTuple

import numpy as np

from hcap.camera import Camera
from hcap.errors import InputError

from hcap.body.depth.segment import (DepthConfig, FloorPlane, NoPersonError, PersonSegment, PreviousPerson,
                                     depth_to_metres, segment_person)
from hcap.io.frames import read_raw_depth

log = logging.getLogger(__name__)


def saved_silhouette_problem(mask: np.ndarray, image_hw: tuple) -> str | None:
    """Why ``mask`` cannot be a frame's saved silhouette (:func:`previous_person`) for frames of
    ``image_hw`` (height, width), or None when it can (an empty array: the frame had no person)."""
    mask = np.asarray(mask)
    if mask.size and (mask.shape != tuple(image_hw) or mask.dtype != bool):
        return f"the saved silhouette is {mask.dtype} {list(mask.shape)}, the frames {list(image_hw)}"
    return None


def previous_person(file: str | os.PathLike, camera: Camera, config: DepthConfig | None, mask: np.ndarray,
                    index: int | None = None) -> PreviousPerson | None:
    """The person of depth ``file`` (frame ``index``) as :func:`segment_take`'s ``previous``, from its
    saved silhouette ``mask`` ((H, W) bool; an empty array: the frame had no person, None).

    Raises:
        InputError: the file cannot be read as depth, or the mask is not of its size.
    """
    mask = np.asarray(mask)
    if mask.size == 0:
        return None
    depth = depth_to_metres(read_raw_depth(file, index), camera, (config or DepthConfig()).scale_m, file)
    why = saved_silhouette_problem(mask, depth.shape)
    if why is not None:
        raise InputError(file, why)
    return PreviousPerson(mask, depth)


class TakeFrame(NamedTuple):
    """One frame of :func:`segment_take`: its index, its person (None: none found, and ``no_person`` is
    the :class:`NoPersonError` that says why) and the seconds its segmentation took."""

    index: int
    segment: PersonSegment | None
    seconds: float
    no_person: NoPersonError | None = None


def segment_take(files, camera: Camera, config: DepthConfig | None = None, floor: FloorPlane | None = None,
                 previous: PersonSegment | PreviousPerson | None = None, frames=None) -> Iterator[TakeFrame]:
    """The person in each of a take's depth files (raw uint16 images), frame after frame as a tracker
    reads them: ``frames`` (indices into ``files``, in the order read; default all of them), each cut
    with the previous one's segment (``previous`` before the first; None after a frame without a
    person), and a floor, once found (or given), held fixed.

    A frame without a person comes out with ``segment`` None (a tracker skips it: it holds the last
    pose, not tracked), and so does one whose segment is surely no person (``PersonSegment.problems``:
    a board held before the body, furniture); any other bad frame raises
    :class:`~hcap.errors.InputError` naming its file.
    """
    for k in range(len(files)) if frames is None else frames:
        t0 = time.perf_counter()
        try:
            seg = segment_person(read_raw_depth(files[k], k), camera, config, floor=floor, source=files[k],
                                 previous=previous)
            why = None
        except NoPersonError as exc:
            seg, why = None, exc
        if seg is not None and seg.floor is not None:
            floor = seg.floor
        if seg is not None and not seg.is_person:
            seg, why = None, NoPersonError(files[k], "the segment is no person: " + "; ".join(seg.problems))
        previous = seg
        yield TakeFrame(int(k), seg, time.perf_counter() - t0, why)


class FacingHints:
    """A take's frames (an iterator of :class:`TakeFrame`) with each segment's ``facing`` set to its
    frame's hint (``facing``: one per file of the take, "toward" / "away" / "" none; another sensor's
    word on the facing, such as capture's face camera seeing the face); :meth:`close` closes the
    frames (a :class:`SegmentWorker`)."""

    def __init__(self, frames, facing):
        self.frames, self.facing = frames, facing
        self._it = iter(frames)

    def __iter__(self):
        return self

    def __next__(self) -> TakeFrame:
        frame = next(self._it)
        seg, hint = frame.segment, str(self.facing[frame.index])
        return frame if seg is None or not hint else frame._replace(segment=dataclasses.replace(seg, facing=hint))

    def close(self) -> None:
        close = getattr(self.frames, "close", None)
        if close is not None:
            close()


def _segment_take_worker(jobs, out) -> None:
    """:class:`SegmentWorker`'s process: its take from ``jobs`` (the arguments of :func:`segment_take`),
    the frames into the queue ``out``, then its error if any.  It ends with its parent, however the
    parent ends (SIGKILL too: :func:`_exit_with_parent`)."""
    _exit_with_parent()
    try:
        for frame in segment_take(*jobs.get()):
            out.put(("frame", frame))
    except Exception as exc:   # reaches the caller, who raises it at that frame
        try:
            pickle.dumps(exc)
        except Exception:
            exc = RuntimeError(f"{type(exc).__name__}: {exc}")
        out.put(("error", exc))


def _exit_with_parent() -> None:
    """End this (spawned) process when its parent ends: a daemon thread waits on the parent's
    sentinel (a pipe the parent holds open, which closes with it however it ends, SIGKILL too) and
    exits at once.  Without it a killed ``hcap capture`` left its worker (~100 MB) blocked on a full
    queue for good, and with it the multiprocessing resource tracker, whose pipe the worker holds."""
    parent = multiprocessing.parent_process()
    if parent is None or getattr(parent, "sentinel", None) is None:
        return

    def watch() -> None:
        multiprocessing.connection.wait([parent.sentinel])
        os._exit(0)

    threading.Thread(target=watch, name="hcap-parent-watch", daemon=True).start()


class SegmentWorker:
    """:func:`segment_take` in a worker process, up to ``ahead`` frames ahead of the caller: the two
    cores of a live rig, one fitting the body while the other cuts the next frames' person out.

    The frames are those :func:`segment_take` gives in the caller's process, in the same order (the
    same floor and previous segments: the same arrays).  A thread does not serve here: the fit's many
    small torch ops hold the GIL between them (a thread made the forward tracker's frames slower
    than segmenting in turn, the worker faster; benchmarks/bench_body_track.py).
    The worker is spawned (a fresh interpreter: safe beside torch's and OpenCV's thread pools), so a
    script using it needs the usual ``if __name__ == "__main__":`` guard.  Its start (~0.3-0.6 s of
    interpreter and imports) can be paid early: make it without ``files`` and :meth:`submit` the take
    when it is known (``hcap capture`` does so before its sync and calibration).

    Iterate it for the take's frames (:class:`TakeFrame`); a bad frame's :class:`~hcap.errors.InputError`
    is raised at that frame, after the frames before it.  Close it (or use ``with``) to stop the worker
    early.

    Args:
        files: the take's depth image paths (or None: :meth:`submit` them later).
        camera, config, floor, previous, frames: as :func:`segment_take`.
        ahead: how many segmented frames may wait for the caller (each ~0.5 MB in the queue).
    """

    def __init__(self, files=None, camera: Camera | None = None, config: DepthConfig | None = None,
                 floor: FloorPlane | None = None, previous: PersonSegment | PreviousPerson | None = None, frames=None,
                 ahead: int = 2):
        ctx = multiprocessing.get_context("spawn")
        self._jobs = ctx.Queue(maxsize=1)
        self._queue = ctx.Queue(maxsize=max(1, int(ahead)))
        self._left = 0                # frames still to come
        self._submitted = False
        self._process = ctx.Process(target=_segment_take_worker, name="hcap-segment", daemon=True,
                                    args=(self._jobs, self._queue))
        self._process.start()
        if files is not None:
            self.submit(files, camera, config, floor, previous, frames)

    def submit(self, files, camera: Camera, config: DepthConfig | None = None, floor: FloorPlane | None = None,
               previous: PersonSegment | PreviousPerson | None = None, frames=None) -> "SegmentWorker":
        """Hand the worker its take (once): the arguments of :func:`segment_take`.  Returns the worker."""
        if self._submitted:
            raise RuntimeError("a SegmentWorker segments one take; make another for the next")
        if not isinstance(camera, Camera):
            raise TypeError(f"SegmentWorker.submit: camera must be a hcap.camera.Camera, got {type(camera).__name__}")
        files = [os.fspath(f) for f in files]
        frames = range(len(files)) if frames is None else [int(k) for k in frames]
        self._left = len(frames)
        self._jobs.put((files, camera, config, floor, previous, frames))
        self._submitted = True
        return self

    def __iter__(self) -> "SegmentWorker":
        return self

    def __next__(self) -> TakeFrame:
        if not self._submitted:
            raise RuntimeError("SegmentWorker: submit() a take before reading its frames")
        if self._left <= 0 or getattr(self, "_process", None) is None:
            self.close()
            raise StopIteration
        while True:
            try:
                kind, payload = self._queue.get(timeout=0.5)
                break
            except queue.Empty:
                if not self._process.is_alive():
                    code = self._process.exitcode
                    self.close()
                    raise RuntimeError(f"the depth segmentation worker stopped (exit code {code}) with "
                                       f"{self._left} frames to go; its error is printed above (the worker is "
                                       "spawned: a script that starts one, as hcap.capture.capture and "
                                       "track_folder(realtime=True) do, must run under "
                                       "if __name__ == '__main__', and not from standard input)") from None
        if kind == "error":
            self.close()
            raise payload
        self._left -= 1
        return payload

    def close(self) -> None:
        """Stop the worker (it may be waiting to hand over frames no one will read)."""
        if getattr(self, "_process", None) is not None:
            self._process.terminate()
            self._process.join()
            self._process = None
            self._queue.close()
            self._jobs.close()
            self._jobs.cancel_join_thread()   # (a take the worker never read must not hold up the exit)

    def __enter__(self) -> "SegmentWorker":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        self.close()


