"""``hcap sync A B --out sync.json [--plot sync.png]``: align two cameras in time by light flashes."""

from __future__ import annotations

import dataclasses
import logging

from hcap.cli._outputs import writes
from hcap.config import load_config
from hcap.errors import InputError
from hcap.io import open_frames
from hcap.sync import SyncConfig, synchronize
from hcap.sync.plot import plot_sync


@writes(files=("out", "plot"))
def run(args) -> int:
    log = logging.getLogger("hcap.sync")
    if args.plot:
        try:
            import matplotlib  # noqa: F401  - hcap.sync.plot imports it lazily: fail here, early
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
        plot_sync(result, args.plot)
    print(f"offset_s={result.offset_s:.6f} rate={result.rate:.9f} matched={len(result.matched)} "
          f"(A {len(result.events_a)}, B {len(result.events_b)} flashes) residual={result.residual_s * 1e3:.3f} ms "
          f"-> {args.out}")
    return 0
