"""Half of each limb re-seeding try made in a second process: live tracking on two cores.

A re-seeding try (:meth:`~hcap.body.tracking.BodyTracker.reseed_limbs`) scores candidates for the
two limbs nearest the unexplained depth and refits the best two: ~75 ms on one core, two to three
plain frames, and on the benchmark's render a third of the fitting time.  The two limbs' candidates
and the two refits do not depend on each other, so :class:`ReseedHelper` makes one of each in a
worker process while the tracker makes the other: the same numbers (the worker runs the same code on
a copy of the tracker, on the frame's own sampled points; tested equal to a try made in turn), in
a little over half the time.  Both processes run torch on one thread.

The worker is started by ``spawn`` (a forked child of a process with torch's threads can
deadlock), so a script that makes one must guard its entry point with
``if __name__ == "__main__":``.

Example:
    >>> from hcap.body.tracking import BodySequence                        # doctest: +SKIP
    >>> with ReseedHelper(tracker) as helper:                              # doctest: +SKIP
    ...     seq = BodySequence(tracker, helper=helper)
    ...     fits = [seq.step(seg) for seg in segments]
"""

from __future__ import annotations

import logging

log = logging.getLogger(__name__)

# The worker process's state: its copy of the tracker, and the frame the last job sent.
_WORKER: dict = {}


def _frame(key: int, payload):
    """The job's frame: built from ``payload`` (the person segment and its sampled points) when the
    job is the first of its frame, else the one the worker built for it."""
    if payload is not None:
        seg, points = payload
        _WORKER["frame"] = (key, _WORKER["tracker"].frame_data(seg, points=points))
    k, frame = _WORKER.get("frame", (None, None))
    if k != key:
        raise RuntimeError(f"re-seeding helper: frame {key} was never sent (the worker holds frame {k})")
    return frame


def _candidates(key, payload, q, lost, limbs, per_group):
    return _WORKER["tracker"].limb_try_candidates(_frame(key, payload), q, lost, limbs, per_group)


def _refits(key, payload, q, chosen, q_prev, q_prev2, e_fit):
    tr, frame = _WORKER["tracker"], _frame(key, payload)
    return [tr.limb_try(frame, q, li, value, q_prev, q_prev2, e_fit) for _, li, value in chosen]


_JOBS = {"candidates": _candidates, "refits": _refits}


def _serve(conn, tracker) -> None:
    """The worker process: jobs from ``conn`` until None (or the pipe closes), each answered with
    ("ok", result) or ("error", its traceback)."""
    import traceback

    import torch

    torch.set_num_threads(1)   # the worker has one core; more threads fight the tracker's
    _WORKER["tracker"] = tracker
    conn.send(("ok", "ready"))
    while True:
        try:
            job = conn.recv()
        except EOFError:
            return
        if job is None:
            return
        kind, args = job
        try:
            conn.send(("ok", _JOBS[kind](*args)))
        except Exception:   # the tracker's caller gets it, with the worker's traceback
            conn.send(("error", traceback.format_exc()))


class _Reply:
    """The answer to the job just sent, read from the pipe when asked for."""

    def __init__(self, helper: "ReseedHelper"):
        self._helper = helper

    def result(self):
        return self._helper._receive()


class ReseedHelper:
    """A worker process that makes half of each limb re-seeding try of ``tracker``.

    Args:
        tracker: the :class:`~hcap.body.tracking.BodyTracker` (copied into the worker once, so a
            tracker changed afterwards needs a new helper).

    Pass it to :class:`~hcap.body.tracking.BodySequence` (``helper=``) or to
    :meth:`~hcap.body.tracking.BodyTracker.reseed_limbs`.  One job is under way at a time.  Use it as
    a context manager, or :meth:`close` it (the worker process ends).

    The jobs go through a pipe that this thread writes and reads itself: a pool's threads would wait
    for the interpreter lock behind the tracker's own work (up to its 5 ms switch interval per hop).
    """

    def __init__(self, tracker):
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        self.tracker = tracker
        self._frame = None    # the last frame sent (held, so that no other frame can take its id)
        self._key = 0
        self._waiting = False
        self.jobs = 0         # jobs made by the worker
        self._conn, child = ctx.Pipe()
        self._process = ctx.Process(target=_serve, args=(child, tracker), daemon=True, name="hcap-reseed-helper")
        self._process.start()
        child.close()
        # Started now (importing torch there takes a second or two), not within the first try.
        self._waiting = True
        self._receive()

    def __enter__(self) -> "ReseedHelper":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """End the worker process."""
        if self._process is None:
            return
        try:
            if self._waiting:
                self._receive()
            self._conn.send(None)
        except (OSError, RuntimeError):
            pass
        self._process.join(timeout=10)
        if self._process.is_alive():
            self._process.terminate()
        self._conn.close()
        self._process = None

    def _send(self, kind: str, *args) -> _Reply:
        if self._process is None:
            raise RuntimeError("the re-seeding helper is closed")
        if self._waiting:
            raise RuntimeError("the re-seeding helper's last job has not been collected")
        self._conn.send((kind, args))
        self._waiting = True
        self.jobs += 1
        return _Reply(self)

    def _receive(self):
        try:
            status, value = self._conn.recv()
        except EOFError:
            raise RuntimeError("the re-seeding helper process ended unexpectedly") from None
        finally:
            self._waiting = False
        if status != "ok":
            raise RuntimeError(f"the re-seeding helper failed:\n{value}")
        return value

    def _payload(self, frame):
        """The frame's key, and what the worker needs to build it when it does not hold it yet."""
        if frame is self._frame:
            return self._key, None
        self._frame, self._key = frame, self._key + 1
        return self._key, (frame.seg, frame.points_np)

    def candidates(self, frame, q, lost, limbs, per_group) -> _Reply:
        """:meth:`BodyTracker.limb_try_candidates` made by the worker (``.result()``: its list)."""
        return self._send("candidates", *self._payload(frame), q, lost, list(limbs), per_group)

    def refits(self, frame, q, chosen, q_prev, q_prev2, e_fit) -> _Reply:
        """:meth:`BodyTracker.limb_try` of each candidate (score, limb, angles) of ``chosen``, made
        by the worker (``.result()``: their list)."""
        return self._send("refits", *self._payload(frame), q, list(chosen), q_prev, q_prev2, e_fit)
