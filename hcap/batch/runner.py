"""Many takes on Ray: a local Ray started for the batch, or an existing cluster joined.

Each take is one Ray task (:func:`hcap.batch.takes.run_take`) with its resources declared
(``num_cpus``, ``memory``), retried when its worker is lost (``max_retries``), in a fresh worker
process (``max_calls=1``).  The driver shows one progress view across the takes and rewrites
``OUT/batch.json`` and ``OUT/batch.html`` as each take ends.
"""

from __future__ import annotations

import contextlib
import dataclasses
import glob
import logging
import os
import signal
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from hcap.batch.report import write_batch
from hcap.batch.takes import TakeResult, TakeSpec, code_version, read_marker, run_take
from hcap.batch_resources import CPUS_PER_TAKE, MAX_RETRIES, MEMORY_PER_TAKE_MB
from hcap.capture import CaptureConfig
from hcap.errors import InputError

log = logging.getLogger(__name__)

#: The Ray release the batch extra pins (pyproject.toml) and the message for a missing Ray names.
RAY_REQUIREMENT = "ray==2.61.0"
#: Ray's shared-memory object store of a local Ray: the takes pass only their small results through
#: it (a few kB each), and Ray's default (30 % of the memory) would reserve ~7 GB of a 24 GB machine.
OBJECT_STORE_MB = 200


@dataclass
class BatchResult:
    """What :func:`capture_many` / :func:`track_many` produced: every take's :class:`TakeResult` in
    the order given, the batch folder, and how it ran."""

    out: Path
    takes: list[TakeResult]
    seconds: float
    cluster: str
    meta: dict = field(default_factory=dict, repr=False)

    @property
    def failed(self) -> list[TakeResult]:
        return [t for t in self.takes if t.status == "failed"]

    @property
    def ok(self) -> bool:
        return not self.failed

    def __getitem__(self, name: str) -> TakeResult:
        for t in self.takes:
            if t.name == name:
                return t
        raise KeyError(name)


def import_ray():
    """``ray``, or an :class:`InputError` saying how to install it."""
    try:
        import ray  # optional: the batch extra (pip install 'hcap[batch]')
    except ImportError:
        raise InputError("ray", "not installed: hcap batch runs its takes on Ray; install the batch extra, "
                                f"pip install -e '.[batch]' (or pip install '{RAY_REQUIREMENT}')") from None
    return ray


# -- which takes ---------------------------------------------------------------------------------
def expand_sources(patterns, kind: str) -> list[Path]:
    """The take folders named by ``patterns``: paths as given, globs expanded (sorted), keeping of a
    glob's matches only what is a take (a session folder or session.toml; a folder for tracking)."""
    out: list[Path] = []
    for pat in patterns:
        pat = os.fspath(pat)
        if not glob.has_magic(pat):
            out.append(Path(pat))
            continue
        matches = [Path(m) for m in sorted(glob.glob(pat))]
        if kind == "capture":
            takes = [m for m in matches if (m / "session.toml").is_file() or (m.is_file() and m.suffix == ".toml")]
        else:
            takes = [m for m in matches if m.is_dir()]
        if not takes:
            raise InputError(pat, "matches no session folder" if kind == "capture" else "matches no folder")
        out += takes
    if not out:
        raise InputError("SESSIONS", "no takes given")
    return out


def take_name(path: Path) -> str:
    """A take's name (its folder in OUT): the session's or depth recording's folder name."""
    p = path.resolve()
    return p.parent.name if p.suffix == ".toml" else p.name


def _unique_names(sources: list[Path]) -> list[str]:
    names = [take_name(p) for p in sources]
    seen: dict[str, Path] = {}
    for name, p in zip(names, sources):
        if name in seen and seen[name].resolve() != p.resolve():
            raise InputError(p, f"another take is also named {name!r} ({seen[name]}): each take is written to "
                                "OUT/<its folder's name>, so the names must differ")
        seen[name] = p
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise InputError(seen[dup], "given twice")
    return names


# -- Ray -----------------------------------------------------------------------------------------
@dataclass
class RaySession:
    """The Ray a batch runs on: ``where`` it is, and (a local Ray the batch started) every process
    of it seen so far (:meth:`note_processes`), stopped when the batch ends."""

    where: str
    local: bool = False
    processes: dict = field(default_factory=dict)

    def note_processes(self) -> None:
        """Remember the local Ray's processes now (a worker's child orphaned by a lost worker is
        no longer under Ray's servers at the end, but is still remembered)."""
        if self.local:
            self.processes.update(_local_ray_processes(import_ray()))


@contextlib.contextmanager
def ray_session(address: str | None, workers: int, cpus_per_take: float, object_store_mb: int = OBJECT_STORE_MB):
    """Ray for one batch: a caller's running Ray as it is; else ``address``'s cluster joined, or a
    local Ray with ``workers × cpus_per_take`` CPUs started; disconnected (and a local Ray's every
    process stopped) on the way out, also on an error.  Yields a :class:`RaySession`."""
    ray = import_ray()
    if ray.is_initialized():
        yield RaySession("the caller's Ray")
        return
    common = dict(log_to_driver=False, configure_logging=True, logging_level=logging.WARNING,
                  include_dashboard=False)
    if address:
        try:
            ray.init(address=address, **common)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise InputError("--address", f"no Ray cluster to join at {address!r} "
                                          f"({' '.join(str(exc).split())[:160]})") from None
        session = RaySession(f"Ray cluster at {address}")
    else:
        # A local Ray serves this machine only: its servers on the loopback address (not the host's
        # network address, where other nodes could join), no usage report.
        os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        with contextlib.suppress(Exception):
            ray._private.ray_constants.ENABLE_RAY_CLUSTER = False
        ray.init(num_cpus=workers * cpus_per_take, object_store_memory=int(object_store_mb) << 20, **common)
        session = RaySession(f"local Ray, {workers} worker{'s' if workers != 1 else ''}", local=True)
    try:
        yield session
    finally:
        session.note_processes()
        ray.shutdown()
        _reap(session.processes)


def _proc_stat(pid: int) -> tuple[int, int] | None:
    """(parent pid, start time in clock ticks) of a live process, from /proc (None: gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return int(fields[1]), int(fields[19])


def _local_ray_processes(ray) -> dict[int, int]:
    """Every process of the local Ray this batch started (its servers, its workers and what they
    spawned, such as a capture's depth worker), as pid -> start time; {} where /proc is not there."""
    try:
        roots = {p.process.pid for procs in ray._private.worker._global_node.all_processes.values() for p in procs}
        pids = [int(d) for d in os.listdir("/proc") if d.isdigit()]
    except (AttributeError, OSError):
        return {}
    stats = {pid: st for pid in pids if (st := _proc_stat(pid)) is not None}
    found = {pid: stats[pid][1] for pid in roots if pid in stats}
    grew = True
    while grew:
        grew = False
        for pid, (ppid, start) in stats.items():
            if ppid in found and pid not in found and pid != os.getpid():
                found[pid] = start
                grew = True
    return found


def _reap(processes: dict[int, int], wait_s: float = 10.0) -> None:
    """After ``ray.shutdown()``: wait for the local Ray's processes to end, then kill (by pid, the
    same start time: not a reused pid) any still there, so none outlives the batch."""
    deadline = time.monotonic() + wait_s
    alive = dict(processes)
    while alive:
        alive = {pid: t for pid, t in alive.items() if (st := _proc_stat(pid)) is not None and st[1] == t}
        if not alive or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    for pid in alive:
        log.warning("a process of the local Ray (pid %d) was still running after its shutdown: killed", pid)
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)


def _take_task(spec: dict, resume: bool) -> dict:
    """A Ray task's body: one take, its result as plain data."""
    return run_take(TakeSpec(**spec), resume=resume).to_dict()


def _lost(spec: TakeSpec, exc: BaseException, retries: int) -> TakeResult:
    """The result of a take whose worker was lost more often than it is retried (or whose task
    could not run at all)."""
    marker = read_marker(spec.out) or {}
    why = " ".join(str(exc).split())[:200]
    error = (f"{spec.out}: the worker running the take was lost {retries + 1} times ({type(exc).__name__}: {why}); "
             "a rerun resumes it")
    return TakeResult(name=spec.name, source=spec.source, out=spec.out, status="failed", kind=spec.kind,
                      error=error, fingerprint=marker.get("fingerprint", ""), attempts=int(marker.get("attempt", 0)))


class _Progress:
    """The progress view across takes: takes done / running / failed, and frames/s (the frames this
    run finished, counted live from a capture's per-frame state files)."""

    def __init__(self, specs: list[TakeSpec], batch_id: str, enabled: bool):
        self.specs, self.batch_id = specs, batch_id
        self.t0 = time.perf_counter()
        self.frames_done = 0
        self.first_seen: dict[str, int] = {}   # a running take's state files when first seen running
        self.counts = {"done": 0, "skipped": 0, "failed": 0}
        self.bar = tqdm(total=len(specs), desc="batch", unit="take", disable=not enabled)

    @staticmethod
    def _state_frames(spec: TakeSpec) -> int:
        return len(list((Path(spec.out) / ".state").glob("frame_*.npz"))) if spec.kind == "capture" else 0

    def finished(self, res: TakeResult) -> None:
        self.counts[res.status] += 1
        if res.status == "done" and res.frames:
            self.frames_done += res.frames - int(res.figures.get("resumed_from") or 0)
        self.first_seen.pop(res.name, None)
        self.bar.update(1)
        if res.status == "failed":
            log.warning("take %s failed: %s", res.name, res.error)
        else:
            log.info("take %s %s: %s frames, flags: %s", res.name, res.status, res.frames, "; ".join(res.flags) or "none")

    def refresh(self, pending: list[TakeSpec]) -> None:
        live, running = 0, 0
        for spec in pending:
            m = read_marker(spec.out)
            if not m or m.get("status") != "running" or m.get("batch_id") != self.batch_id:
                continue
            running += 1
            n = self._state_frames(spec)
            live += n - self.first_seen.setdefault(spec.name, n)
        dt = time.perf_counter() - self.t0
        self.bar.set_postfix(done=self.counts["done"] + self.counts["skipped"], running=running,
                             failed=self.counts["failed"], fps=f"{(self.frames_done + live) / dt:.1f}" if dt > 0 else "-",
                             refresh=True)

    def close(self) -> None:
        self.bar.close()


def run_batch(specs: list[TakeSpec], out: Path, address: str | None = None, workers: int | None = None,
              cpus_per_take: float = CPUS_PER_TAKE, memory_per_take_mb: float = MEMORY_PER_TAKE_MB,
              max_retries: int = MAX_RETRIES, resume: bool = True, progress: bool = True) -> BatchResult:
    """Run the takes on Ray and write ``OUT/batch.json`` / ``batch.html``; see :func:`capture_many`."""
    workers = int(workers) if workers is not None else default_workers(cpus_per_take)
    for name, v in (("--workers", workers), ("--cpus-per-take", cpus_per_take), ("--memory-per-take", memory_per_take_mb)):
        if not v > 0:
            raise InputError(name, f"must be positive, got {v}")
    if max_retries < 0:
        raise InputError("--retries", f"must be >= 0, got {max_retries}")
    out.mkdir(parents=True, exist_ok=True)
    ray = import_ray()
    t0 = time.perf_counter()
    results: dict[str, TakeResult] = {}
    meta = {"kind": specs[0].kind, "out": str(out), "code_version": code_version(), "workers": workers,
            "cpus_per_take": cpus_per_take, "memory_per_take_mb": memory_per_take_mb, "max_retries": max_retries}

    def write(cluster: str) -> dict:
        ordered = [results[s.name] for s in specs if s.name in results]
        return write_batch(out, ordered, {**meta, "cluster": cluster, "seconds": round(time.perf_counter() - t0, 2)})

    with ray_session(address, workers, cpus_per_take) as session:
        cluster = session.where
        # A fresh process per take (max_calls=1): a take's memory goes back when it ends and no state
        # passes from one take to the next.  Ray's OMP_NUM_THREADS=num_cpus is turned off: the take
        # runs with the thread pools hcap capture has on that machine (OpenMP's count changes the
        # last bits of the calibration), so that its outputs are hcap capture's bit for bit.
        task = ray.remote(num_cpus=cpus_per_take, memory=int(memory_per_take_mb * 2**20), max_retries=max_retries,
                          retry_exceptions=False, max_calls=1,
                          runtime_env={"env_vars": {"RAY_NUM_THREADS_ENV_VARS": ""}})(_take_task)
        pending = {task.remote(s.to_dict(), resume): s for s in specs}
        view = _Progress(specs, specs[0].batch_id, progress)
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=len(pending), timeout=1.0)
                for ref in ready:
                    spec = pending.pop(ref)
                    try:
                        res = TakeResult.from_dict(ray.get(ref))
                    except ray.exceptions.RayError as exc:
                        res = _lost(spec, exc, max_retries)
                    results[spec.name] = res
                    view.finished(res)
                    write(cluster)
                view.refresh(list(pending.values()))
                session.note_processes()
        except BaseException:
            for ref, spec in pending.items():   # (an interrupt: what is left resumes on a rerun)
                ray.cancel(ref, force=True)
                results[spec.name] = TakeResult(name=spec.name, source=spec.source, out=spec.out, status="failed",
                                                kind=spec.kind, error=f"{spec.out}: interrupted; a rerun resumes it")
            write(cluster)
            raise
        finally:
            view.close()
        summary = write(cluster)
    return BatchResult(out, [results[s.name] for s in specs], summary["seconds"], cluster, summary)


def default_workers(cpus_per_take: float = CPUS_PER_TAKE) -> int:
    """Takes run side by side on a local Ray by default: one per core (CPUS_PER_TAKE each)."""
    return max(1, int((os.cpu_count() or 1) // max(cpus_per_take, 1e-9)))


# -- the two kinds of batch ----------------------------------------------------------------------
def capture_many(sessions, out: str | os.PathLike, config=None, address: str | None = None,
                 workers: int | None = None, *, resume: bool = True, max_frames: int | None = None,
                 cpus_per_take: float = CPUS_PER_TAKE, memory_per_take_mb: float = MEMORY_PER_TAKE_MB,
                 max_retries: int = MAX_RETRIES, progress: bool = True) -> BatchResult:
    """Capture many sessions, each into ``OUT/<session folder name>/`` as ``hcap capture`` would, on
    Ray.

    Args:
        sessions: session folders (or their session.toml); globs are expanded.
        out: the batch folder (``batch.json``, ``batch.html`` and a folder per take).
        config: a :class:`hcap.capture.CaptureConfig` for every take (default: its defaults).
        address: a Ray cluster to join (``"auto"``, ``"HOST:6379"``, ``"ray://HOST:10001"``); None
            starts a local Ray with ``workers`` takes side by side (default: one per core).  Every node
            needs this hcap installed and the sessions and ``out`` at the same paths (shared storage).
        resume: skip takes finished with the same fingerprint, resume interrupted ones; False runs
            every take from nothing.
        max_frames: only the first N depth frames of each take.
        cpus_per_take, memory_per_take_mb: the resources each take's task declares.
        max_retries: how often a take whose worker was lost is started again.

    Returns:
        :class:`BatchResult`; a take's failure is in its :class:`TakeResult` (``status="failed"``,
        ``error``), never raised.

    Raises:
        InputError: Ray is not installed, a glob matches nothing, two takes share a name, or a
        setting is out of range.
    """
    cfg = config or CaptureConfig()
    sources = expand_sources([sessions] if isinstance(sessions, (str, os.PathLike)) else sessions, "capture")
    settings = {**dataclasses.asdict(cfg), "max_frames": max_frames}
    batch_id = uuid.uuid4().hex
    out = Path(out).resolve()
    specs = [TakeSpec("capture", name, str(p.resolve()), str(out / name), settings, batch_id)
             for name, p in zip(_unique_names(sources), sources)]
    return run_batch(specs, out, address, workers, cpus_per_take, memory_per_take_mb, max_retries, resume, progress)


def track_many(folders, out: str | os.PathLike, intrinsics: str | os.PathLike | None = None,
               config_path: str | os.PathLike | None = None, address: str | None = None, workers: int | None = None,
               *, resume: bool = True, realtime: bool = False, passes: int | None = None, pattern: str = "*",
               fps: float = 30.0, max_frames: int | None = None, body: str = "default", prior: str = "default",
               cpus_per_take: float = CPUS_PER_TAKE, memory_per_take_mb: float = MEMORY_PER_TAKE_MB,
               max_retries: int = MAX_RETRIES, progress: bool = True) -> BatchResult:
    """``hcap body track`` over many depth recordings on Ray (:func:`hcap.body.track.track_folder`
    for each), each into ``OUT/<folder name>/``; as :func:`capture_many` otherwise.

    A folder is a recording's depth images, or holds them in ``depth/`` (the layout of
    ``hcap body synth`` and of a session); its camera is ``intrinsics`` or else the folder's own
    ``intrinsics.json``.  The other arguments are ``hcap body track``'s.
    """
    sources = expand_sources([folders] if isinstance(folders, (str, os.PathLike)) else folders, "track")
    batch_id = uuid.uuid4().hex
    out = Path(out).resolve()
    specs = []
    for name, p in zip(_unique_names(sources), sources):
        p = p.resolve()
        depth = p / "depth" if (p / "depth").is_dir() else p
        cam = Path(intrinsics).resolve() if intrinsics else p / "intrinsics.json"
        settings = {"intrinsics": str(cam), "config_path": str(Path(config_path).resolve()) if config_path else None,
                    "realtime": realtime, "passes": passes, "pattern": pattern, "fps": fps, "max_frames": max_frames,
                    "body": body, "prior": prior, "threads": 1}
        specs.append(TakeSpec("track", name, str(depth), str(out / name), settings, batch_id))
    return run_batch(specs, out, address, workers, cpus_per_take, memory_per_take_mb, max_retries, resume, progress)
