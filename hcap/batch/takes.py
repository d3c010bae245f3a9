"""One take of a batch: what it is (:class:`TakeSpec`), its fingerprint, its run, its result.

Nothing here knows about Ray: :func:`run_take` is the whole work of one take, called by a Ray task
(:mod:`hcap.batch.runner`) or directly.  A take's folder ``OUT/<name>/`` holds the outputs of
``hcap capture`` (or of ``hcap body track``), and beside them:

* ``batch_take.json``: the take's state for the batch, written atomically at each change: its
  fingerprint, ``status`` (``running`` / ``done`` / ``failed``), the attempt, the process and host
  running it, and when done or failed the :class:`TakeResult` fields;
* ``batch.log``: the take's own log lines (every attempt, appended);
* ``error.log``: the traceback of an unexpected error (a bug, not bad input), for the developers.

A rerun with the same fingerprint skips a ``done`` take and resumes a ``running`` (interrupted: its
worker was lost) or ``failed`` one through the stage's own resume (``capture(resume=True)``, the
tracker's checkpoint); with another fingerprint the take starts again from nothing.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import logging
import os
import resource
import socket
import time
import traceback
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any, Literal

import torch

from hcap.batch.report import take_figures
from hcap.io.frames import list_depth_files
from hcap.body.track import track_folder
from hcap.capture import CaptureConfig, capture
from hcap.config import load_config
from hcap.errors import InputError
from hcap.io.atomic import write_text_atomic
from hcap.io.fingerprint import code_version as hcap_code_version
from hcap.session import load_session

log = logging.getLogger(__name__)

MARKER = "batch_take.json"
#: Version of the fingerprint's recipe (a change re-runs every take once).
FINGERPRINT_VERSION = 1
#: What a finished take must have in its folder to be skipped (else it is run again).
OUTPUTS = {"capture": ("summary.json", "params.npz", "capture.bvh", "frames.csv"),
           "track": ("track_summary.json", "pose.npz", "joints.npy", "motion.bvh")}

Status = Literal["done", "skipped", "failed"]


@dataclass
class TakeSpec:
    """One take to run: ``kind`` "capture" (a session folder) or "track" (a depth folder).

    ``settings``: JSON values only; for a capture the fields of
    :class:`hcap.capture.CaptureConfig` plus ``max_frames``; for tracking the arguments of
    :func:`hcap.body.track.track_folder`.  ``batch_id`` tells which batch run a ``running``
    marker belongs to (the progress view counts only its own).
    """

    kind: Literal["capture", "track"]
    name: str
    source: str
    out: str
    settings: dict = field(default_factory=dict)
    batch_id: str = ""

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class TakeResult:
    """What became of one take.

    ``status``: ``done`` (run now), ``skipped`` (finished by an earlier run with the same
    fingerprint: its figures are that run's) or ``failed`` (``error``: one line naming the file
    and the problem).  ``figures``: the summary figures and lost-frame counts
    (:func:`hcap.batch.report.capture_figures`); ``flags``: the confidence flags, one short
    sentence each; ``report``: the take's ``report.html`` relative to the batch folder (captures).
    ``attempts``: how many times a worker started the take in this fingerprint (a lost worker's
    retry counts); ``seconds``: this run's wall time of the take (0 when skipped);
    ``cpu_seconds``: the CPU time the take used (its process and the processes it started, such as
    a capture's depth worker); ``peak_rss_mb``: the take's process's largest resident memory (in a
    process of its own, as the batch runs it: that take's), ``child_peak_rss_mb``: the largest of
    its child processes'.
    """

    name: str
    source: str
    out: str
    status: Status
    kind: str = "capture"
    error: str | None = None
    fingerprint: str = ""
    attempts: int = 0
    resumed: bool = False
    seconds: float = 0.0
    frames: int | None = None
    figures: dict = field(default_factory=dict)
    flags: list[str] = field(default_factory=list)
    report: str | None = None
    host: str = ""
    cpu_seconds: float | None = None
    peak_rss_mb: float | None = None
    child_peak_rss_mb: float | None = None

    @property
    def ok(self) -> bool:
        return self.status != "failed"

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TakeResult":
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


# -- fingerprints --------------------------------------------------------------------------------
def _hash_file(h, path: Path) -> None:
    h.update(b"\0file\0" + os.fsencode(path.name) + b"\0")
    with open(path, "rb") as f:
        for chunk in iter(functools.partial(f.read, 1 << 20), b""):
            h.update(chunk)


def _hash_path(h, path: Path, source: str) -> None:
    """A file's bytes, or a folder's files (names relative to it, sorted) and their bytes."""
    if path.is_file():
        _hash_file(h, path)
    elif path.is_dir():
        for p in sorted(q for q in path.rglob("*") if q.is_file()):
            h.update(os.fsencode(p.relative_to(path)))
            _hash_file(h, p)
    else:
        raise InputError(path, f"not found (an input of {source})")


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """What the outputs depend on besides the inputs and settings: hcap's code and shipped assets
    (:func:`hcap.io.fingerprint.code_version`, its command line, the synthetic-data package and this
    batch package excluded: they do not change a take's outputs) and the versions of the numeric
    libraries under it."""
    h = hashlib.sha256(hcap_code_version(exclude=("batch", "cli", "synthetic")).encode())
    for dist in ("torch", "numpy", "opencv-contrib-python-headless", "onnxruntime", "scipy"):
        try:
            h.update(f"{dist} {metadata.version(dist)}\0".encode())
        except metadata.PackageNotFoundError:
            h.update(f"{dist} -\0".encode())
    return h.hexdigest()[:16]


def _capture_inputs(source: str) -> list[Path]:
    """Every file a capture of the session reads: session.toml and the paths it names."""
    sess = load_session(source)
    toml = Path(source) / "session.toml" if Path(source).is_dir() else Path(source)
    paths = [toml, sess.face_video, sess.depth, *sess.calib_color, *sess.calib_depth]
    paths += [p for p in (sess.kinect_color, sess.rig, sess.depth_intrinsics, sess.face_timestamps,
                          sess.kinect_timestamps) if p is not None]
    return paths


def _track_inputs(source: str, settings: dict) -> list[Path]:
    paths = [*list_depth_files(source, settings.get("pattern", "*")), Path(settings["intrinsics"])]
    for key in ("config_path", "body", "prior"):
        value = settings.get(key)
        if value and value not in ("default", "none"):
            paths.append(Path(value))
    return paths


def fingerprint(spec: TakeSpec) -> str:
    """The content fingerprint of a take: the bytes of every input file, the settings and the code
    version (:func:`code_version`), as 24 hex digits of SHA-256.  Paths enter only as names relative
    to their folder, so a session moved or copied elsewhere keeps its fingerprint.

    Raises:
        InputError: an input that is missing or unreadable.
    """
    inputs = _capture_inputs(spec.source) if spec.kind == "capture" else _track_inputs(spec.source, spec.settings)
    h = hashlib.sha256(json.dumps({"v": FINGERPRINT_VERSION, "kind": spec.kind, "code": code_version(),
                                   "settings": {k: v for k, v in spec.settings.items()
                                                if k not in ("intrinsics", "config_path", "body", "prior")
                                                or v in (None, "default", "none")}},
                                  sort_keys=True, default=str).encode())
    for p in inputs:
        _hash_path(h, Path(p), spec.source)
    return h.hexdigest()[:24]


# -- the take's marker ---------------------------------------------------------------------------
def read_marker(out: str | os.PathLike) -> dict | None:
    """The take's ``batch_take.json`` (None when absent or unreadable: the take is run again)."""
    p = Path(out) / MARKER
    try:
        d = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    return d if isinstance(d, dict) and "fingerprint" in d else None


def write_marker(out: str | os.PathLike, marker: dict) -> None:
    write_text_atomic(Path(out) / MARKER, json.dumps(marker, indent=2, default=float) + "\n")


def outputs_present(kind: str, out: str | os.PathLike) -> bool:
    return all((Path(out) / name).is_file() for name in OUTPUTS[kind])


# -- running a take ------------------------------------------------------------------------------
def _one_line(exc: BaseException) -> str:
    """An error as one line: an :class:`InputError` names its file; anything else its type."""
    text = str(exc) if isinstance(exc, InputError) else f"{type(exc).__name__}: {exc}"
    return " ".join(text.split()) or type(exc).__name__


def _usage() -> dict:
    """CPU seconds so far and peak resident memory (MB) of this process and of its finished
    children (the largest of them), from getrusage."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return {"cpu_s": me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime,
            "peak_rss_mb": round(me.ru_maxrss / 1024.0, 1), "child_peak_rss_mb": round(kids.ru_maxrss / 1024.0, 1)}


def _resources(before: dict) -> dict:
    now = _usage()
    return {"cpu_seconds": round(now["cpu_s"] - before["cpu_s"], 2), "peak_rss_mb": now["peak_rss_mb"],
            "child_peak_rss_mb": now["child_peak_rss_mb"]}


def _run_capture(spec: TakeSpec, resume: bool) -> int:
    settings = dict(spec.settings)
    max_frames = settings.pop("max_frames", None)
    # (the settings as dataclasses.asdict gave them: nested tables rebuilt as config.py reads TOML)
    cfg = load_config(CaptureConfig, None, **settings)
    res = capture(spec.source, spec.out, cfg, resume=resume, progress=False, max_frames=max_frames)
    return int(res.summary["frames"])


def _run_track(spec: TakeSpec, resume: bool) -> int:
    s = spec.settings
    torch.set_num_threads(int(s.get("threads", 1)))
    t0 = time.perf_counter()
    summary = track_folder(spec.source, s["intrinsics"], spec.out, body=s.get("body", "default"),
                           prior=s.get("prior", "default"), config_path=s.get("config_path"),
                           scale_m=s.get("scale_m"), select=s.get("select"), fps=float(s.get("fps", 30.0)),
                           max_frames=s.get("max_frames"), restart=not resume, passes=s.get("passes"),
                           realtime=bool(s.get("realtime", False)), pattern=s.get("pattern", "*"))
    summary["seconds_total"] = time.perf_counter() - t0
    write_text_atomic(Path(spec.out) / "track_summary.json", json.dumps(summary, indent=2) + "\n")
    return int(summary["frames"])


def _result(spec: TakeSpec, status: Status, marker: dict, **kw: Any) -> TakeResult:
    return TakeResult(name=spec.name, source=spec.source, out=spec.out, status=status, kind=spec.kind,
                      fingerprint=marker.get("fingerprint", ""), attempts=int(marker.get("attempt", 0)),
                      host=marker.get("host", ""), **kw)


def run_take(spec: TakeSpec | dict, resume: bool = True) -> TakeResult:
    """Run one take into ``spec.out`` (skip it when an earlier run with the same fingerprint
    finished it; resume it when one was interrupted).  Never raises for the take's own problems: a
    bad input or a failing stage is a ``failed`` result with its one-line error (the traceback of an
    unexpected error goes to ``OUT/<name>/error.log``).  ``resume=False`` runs it from nothing."""
    spec = TakeSpec(**spec) if isinstance(spec, dict) else spec
    out = Path(spec.out)
    out.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(out / "batch.log")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    hcap_log = logging.getLogger("hcap")
    hcap_log.addHandler(handler)
    level = hcap_log.level
    hcap_log.setLevel(min(level or logging.INFO, logging.INFO))
    t0, usage = time.perf_counter(), _usage()
    marker: dict = {"fingerprint": ""}
    try:
        fp = fingerprint(spec)
        before = read_marker(out)
        same = before is not None and before.get("fingerprint") == fp
        if resume and same and before.get("status") == "done" and outputs_present(spec.kind, out):
            log.info("take %s: finished earlier with the same fingerprint %s: skipped", spec.name, fp)
            prev = TakeResult.from_dict({**before.get("result", {}), "status": "skipped", "seconds": 0.0})
            return dataclasses.replace(prev, name=spec.name, source=spec.source, out=spec.out)
        resume_stage = resume and same
        marker = {"fingerprint": fp, "status": "running", "attempt": int(before.get("attempt", 0)) + 1 if same else 1,
                  "pid": os.getpid(), "host": socket.gethostname(), "batch_id": spec.batch_id,
                  "started": time.time(), "resumed": bool(resume_stage), "kind": spec.kind, "source": spec.source}
        write_marker(out, marker)
        log.info("take %s: attempt %d (fingerprint %s, %s)", spec.name, marker["attempt"], fp,
                 "resuming" if resume_stage else "from the start")
        frames = (_run_capture if spec.kind == "capture" else _run_track)(spec, resume_stage)
        figures, flags, report = take_figures(spec.kind, out)
        res = _result(spec, "done", marker, resumed=bool(resume_stage), seconds=time.perf_counter() - t0,
                      frames=frames, figures=figures, flags=flags, report=report, **_resources(usage))
        write_marker(out, {**marker, "status": "done", "finished": time.time(), "result": res.to_dict()})
        return res
    except Exception as exc:  # noqa: BLE001 - a take's failure is reported, the batch goes on
        if not isinstance(exc, InputError):
            (out / "error.log").write_text(traceback.format_exc())
        error = _one_line(exc)
        log.error("take %s failed: %s", spec.name, error)
        res = _result(spec, "failed", marker, error=error, seconds=time.perf_counter() - t0,
                      **_resources(usage))
        if marker.get("fingerprint"):
            write_marker(out, {**marker, "status": "failed", "finished": time.time(), "result": res.to_dict()})
        return res
    finally:
        hcap_log.removeHandler(handler)
        hcap_log.setLevel(level)
        handler.close()
