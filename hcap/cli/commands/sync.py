"""The arguments of ``hcap sync`` (its handlers: :mod:`hcap.cli.sync`, imported when it runs)."""

from __future__ import annotations

import argparse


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
    p.set_defaults(handler="hcap.cli.sync:run")
