"""``hcap batch``: many takes captured (or tracked) side by side on Ray (:mod:`hcap.batch`)."""

from __future__ import annotations

import sys

from hcap.batch import capture_many, track_many
from hcap.batch.runner import import_ray
from hcap.capture import CaptureConfig
from hcap.config import load_config
from hcap.errors import InputError
from hcap.io.outputs import check_outputs
from hcap.io.run_dir import RunLock


def run_batch(args) -> int:
    if args.max_frames is not None and args.max_frames < 1:
        raise InputError("--max-frames", f"must be positive, got {args.max_frames}")
    if args.track and args.no_overlays:
        raise InputError("--no-overlays", "only without --track (a tracked folder has no overlay videos)")
    if not args.track:
        for flag in ("intrinsics", "passes"):
            if getattr(args, flag) is not None:
                raise InputError(f"--{flag}", "only with --track")
        if args.realtime:
            raise InputError("--realtime", "only with --track")

    import_ray()   # (before any work: a missing Ray is one line)

    # The folder checked writable and held by this run alone; a failed batch keeps every take it
    # finished (no rollback: each take's own capture cleans up after itself).
    check_outputs(dirs={"--out": args.out})
    lock = RunLock(args.out).acquire()
    try:
        return _run(args)
    finally:
        lock.release()


def _run(args) -> int:
    common = dict(address=args.address, workers=args.workers, resume=not args.no_resume, max_frames=args.max_frames,
                  cpus_per_take=args.cpus_per_take, memory_per_take_mb=args.memory_per_take * 1024,
                  max_retries=args.retries)
    if args.track:
        res = track_many(args.sessions, args.out, intrinsics=args.intrinsics, config_path=args.config,
                         realtime=args.realtime, passes=args.passes, pattern=args.pattern, fps=args.fps, **common)
    else:
        cfg = load_config(CaptureConfig, args.config, overlays=False if args.no_overlays else None)
        res = capture_many(args.sessions, args.out, cfg, **common)
    c = res.meta["counts"]
    print(f"{c['takes']} takes: {c['done']} done, {c['skipped']} skipped (finished earlier), {c['failed']} failed "
          f"in {res.seconds:.1f} s on {res.cluster} -> {res.out / 'batch.html'}")
    for t in res.failed:
        print(f"hcap batch: take {t.name} failed: {t.error}", file=sys.stderr)
    return 0 if res.ok else 1
