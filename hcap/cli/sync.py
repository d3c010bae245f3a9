"""``hcap sync A B --out sync.json [--plot sync.png]``: align two cameras in time by light flashes."""

from __future__ import annotations

import argparse

from hcap.cli._outputs import writes


def register(sub) -> None:
    p = sub.add_parser(
        "sync",
        help="synchronise two recordings by light flashes (clock map t_b = rate * t_a + offset)",
        description="Find the light flashes both cameras saw (bright-pixel counts, sub-frame onsets from "
                    "partially lit frames), match them (a stream may miss some) and fit t_b = rate * t_a + "
                    "offset_s; rate is fitted with two or more matched flashes, else 1. Times are each "
                    "stream's own clock: frame index / fps, or its timestamps CSV.",
    )
    p.add_argument("a", help="recording A: video file or image folder")
    p.add_argument("b", help="recording B: video file or image folder")
    p.add_argument("--out", required=True, help="sync result JSON to write")
    p.add_argument("--plot", help="PNG of both bright-pixel curves with the events")
    p.add_argument("--fps-a", type=float, help="frame rate of A (overrides the video's declared rate)")
    p.add_argument("--fps-b", type=float, help="frame rate of B")
    p.add_argument("--timestamps-a", help="CSV of A's per-frame times (seconds, or a t_ms/timestamp_us column)")
    p.add_argument("--timestamps-b", help="CSV of B's per-frame times")
    p.add_argument("--config", help="TOML overriding the defaults (see configs/sync.toml)")
    p.add_argument("--min-rise", type=float, help="fraction of the frame a flash must brighten (default 0.05)")
    p.add_argument("--fit-rate", action=argparse.BooleanOptionalAction, default=None,
                   help="fit the clock rate with two or more matched flashes (default: yes)")
    p.set_defaults(func=run)


@writes(files=("out", "plot"))
def run(args) -> int:
    import dataclasses
    import logging

    from hcap.config import load_config
    from hcap.errors import InputError
    from hcap.io import open_frames
    from hcap.sync import SyncConfig, synchronize

    log = logging.getLogger("hcap.sync")
    if args.plot:
        try:
            import matplotlib  # noqa: F401  (optional dependency: hcap[plot])
        except ImportError:
            raise InputError("--plot", "needs matplotlib (pip install 'hcap[plot]')") from None
    cfg = load_config(SyncConfig, args.config)
    if args.min_rise is not None:
        if not 0.0 < args.min_rise < 1.0:
            raise InputError("--min-rise", f"must be a fraction in (0, 1), got {args.min_rise}")
        cfg = dataclasses.replace(cfg, events=dataclasses.replace(cfg.events, min_rise_fraction=args.min_rise))
    if args.fit_rate is not None:
        cfg = dataclasses.replace(cfg, matching=dataclasses.replace(cfg.matching, fit_rate=args.fit_rate))
    for name in ("fps_a", "fps_b"):
        v = getattr(args, name)
        if v is not None and not v > 0:
            raise InputError("--" + name.replace("_", "-"), f"must be positive, got {v}")
    a = open_frames(args.a, fps=args.fps_a, timestamps=args.timestamps_a)
    b = open_frames(args.b, fps=args.fps_b, timestamps=args.timestamps_b)
    for src, flag in ((a, "a"), (b, "b")):
        if not src.measured_fps():
            raise InputError(src.path, f"frame rate unknown: give --fps-{flag} or --timestamps-{flag}")
    result = synchronize(a, b, cfg, progress=log.isEnabledFor(logging.INFO))
    result.save(args.out)
    if args.plot:
        from hcap.sync.plot import plot_sync

        plot_sync(result, args.plot)
    print(f"offset_s={result.offset_s:.6f} rate={result.rate:.9f} matched={len(result.matched)} "
          f"(A {len(result.events_a)}, B {len(result.events_b)} flashes) residual={result.residual_s * 1e3:.3f} ms "
          f"-> {args.out}")
    return 0
