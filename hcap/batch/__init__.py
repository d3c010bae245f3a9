"""Batch capture: many takes side by side on one machine or a Ray cluster (``hcap batch``).

::

    from hcap.batch import capture_many

    if __name__ == "__main__":          # (each take's capture spawns a depth worker process)
        res = capture_many(["takes/*"], "out", workers=2)
        for take in res.takes:
            print(take.name, take.status, take.error or take.figures["face_lost_frames"])

Each take is captured by :func:`hcap.capture.capture` (or tracked by
:func:`hcap.body.track.track_folder`) into ``OUT/<take>/``, in its own Ray task; ``OUT/batch.json``
and ``OUT/batch.html`` sum the takes up.  A rerun skips the takes finished with the same content
fingerprint (inputs, settings, code) and resumes the interrupted ones.  Ray is the optional extra
``hcap[batch]``; see docs/batch.md.
"""

from hcap.batch.runner import BatchResult, capture_many, track_many
from hcap.batch.takes import TakeResult, TakeSpec, fingerprint, run_take

__all__ = ["BatchResult", "TakeResult", "TakeSpec", "capture_many", "fingerprint", "run_take", "track_many"]
