"""The arguments of ``hcap batch`` (its handlers: :mod:`hcap.cli.batch`, imported when it runs)."""

from __future__ import annotations

from hcap.batch_resources import CPUS_PER_TAKE, MAX_RETRIES, MEMORY_PER_TAKE_MB


def register(sub) -> None:
    p = sub.add_parser(
        "batch", help="capture many sessions (or track many depth folders) side by side, on Ray",
        description="Capture every session folder (globs allowed) into OUT/<session name>/ as hcap capture does, "
                    "each take one Ray task on a local Ray started for the batch (or on the cluster --address "
                    "names), retried when its worker is lost. A rerun skips the takes finished with the same "
                    "inputs, settings and code, and resumes the interrupted ones. OUT/batch.json and "
                    "OUT/batch.html sum the takes up: figures, lost frames, confidence flags, failed takes "
                    "with their error. Needs the batch extra: pip install -e '.[batch]'. Exit status 1 when a "
                    "take failed (the others are still finished and listed).")
    p.add_argument("sessions", nargs="+", metavar="SESSIONS",
                   help="session folders or their session.toml (with --track: depth folders); quoted globs are expanded")
    p.add_argument("--out", required=True, help="batch folder: a folder per take, batch.json, batch.html")
    p.add_argument("--config", help="TOML of settings for every take (configs/capture.toml; with --track "
                                    "configs/body_track.toml)")
    p.add_argument("--address", help="join this Ray cluster ('auto', HOST:6379 or ray://HOST:10001) instead of "
                                     "starting a local Ray; its nodes need hcap and the takes at the same paths")
    p.add_argument("--workers", type=int, help="takes side by side on the local Ray (default: one per core)")
    p.add_argument("--cpus-per-take", type=float, default=CPUS_PER_TAKE,
                   help=f"CPUs each take's task declares (default {CPUS_PER_TAKE:g}: the fit runs on one core)")
    p.add_argument("--memory-per-take", type=float, default=MEMORY_PER_TAKE_MB / 1024, metavar="GB",
                   help=f"memory each take's task declares (default {MEMORY_PER_TAKE_MB / 1024:g} GB)")
    p.add_argument("--retries", type=int, default=MAX_RETRIES,
                   help=f"restarts of a take whose worker was lost (default {MAX_RETRIES})")
    p.add_argument("--no-resume", action="store_true", help="run every take from the start, finished or not")
    p.add_argument("--max-frames", type=int, help="only the first N depth frames of each take")
    p.add_argument("--no-overlays", action="store_true", help="skip the captures' overlay videos")
    t = p.add_argument_group("tracking (--track: hcap body track on each folder)")
    t.add_argument("--track", action="store_true", help="track the body in depth folders instead of capturing sessions")
    t.add_argument("--intrinsics", help="depth camera JSON for every folder (default: each folder's intrinsics.json)")
    t.add_argument("--pattern", default="*", help="glob of the depth files in each folder (default all images)")
    t.add_argument("--realtime", action="store_true", help="the live tracker (one forward pass; see hcap body track)")
    t.add_argument("--passes", type=int, help="passes over each recording (default: the config's)")
    t.add_argument("--fps", type=float, default=30.0, help="frame rate of the recordings, for motion.bvh (default 30)")
    p.set_defaults(handler="hcap.cli.batch:run_batch")
