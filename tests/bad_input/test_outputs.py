"""Unusable outputs, for every command and every output flag: refused before any work, one line
naming the flag and the path, nothing written (hcap.io.outputs)."""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import pytest

UNWRITABLE = Path("/sys/hcap-bad-input")   # sysfs refuses new entries, even to root


def _usable_sysfs() -> bool:
    try:
        UNWRITABLE.mkdir()
    except OSError:
        return True
    UNWRITABLE.rmdir()
    return False


# command -> (argv with {in} for the inputs folder, {OUT...} placeholders; {flag: ("file"|"dir")})
COMMANDS = {
    "sync": (["sync", "{in}/img.png", "{in}/img.png", "--fps-a", "30", "--fps-b", "30", "--out", "{out}", "--plot", "{plot}"],
             {"out": "file", "plot": "file"}),
    "calibrate": (["calibrate", "--color", "{in}", "--depth", "{in}", "--out", "{out}", "--report", "{report}"],
                  {"out": "file", "report": "file"}),
    "face fit": (["face", "fit", "--landmarks", "{in}/x.pts", "--focal", "1000", "--out", "{out}"], {"out": "file"}),
    "landmarks detect": (["landmarks", "detect", "{in}/img.png", "--out", "{out}", "--overlay", "{overlay}"],
                         {"out": "file", "overlay": "dir"}),
    "landmarks eval": (["landmarks", "eval", "{in}", "--out", "{out}", "--plot", "{plot}"], {"out": "file", "plot": "file"}),
    "body synth": (["body", "synth", "--motion", "{in}/clip.bvh", "--out", "{out}"], {"out": "dir"}),
    "body fit-prior": (["body", "fit-prior", "{in}/clip.bvh", "--out", "{out}"], {"out": "file"}),
    "body import": (["body", "import", "{in}/mesh.obj", "--skeleton", "{in}/s.json", "--out", "{out}"], {"out": "file"}),
    "body track": (["body", "track", "{in}", "--intrinsics", "{in}/cam.json", "--out", "{out}"], {"out": "dir"}),
    "body eval": (["body", "eval", "{in}/p.npy", "{in}/g.npy", "--out", "{out}"], {"out": "file"}),
    "body scan": (["body", "scan", "{in}", "--intrinsics", "{in}/cam.json", "--out", "{out}"], {"out": "file"}),
    "body rig": (["body", "rig", "{in}/scan.ply", "--out", "{out}"], {"out": "file"}),
    "capture": (["capture", "{in}", "--out", "{out}"], {"out": "dir"}),
    "simulate": (["simulate", "--out", "{out}"], {"out": "dir"}),
    "demo": (["demo", "--out", "{out}"], {"out": "dir"}),
    "hcap-train landmarks": (["landmarks", "{in}", "--out", "{out}", "--onnx", "{onnx}"], {"out": "file", "onnx": "file"}),
}


def _argv(command: str, inputs: Path, paths: dict[str, Path]) -> list[str]:
    template, _ = COMMANDS[command]
    out = []
    for tok in template:
        tok = tok.replace("{in}", str(inputs))
        for flag, p in paths.items():
            tok = tok.replace("{" + flag + "}", str(p))
        out.append(tok)
    return out


def _fine_paths(command: str, tmp: Path) -> dict[str, Path]:
    """Writable paths for every output flag of ``command`` (none exists yet)."""
    _, flags = COMMANDS[command]
    return {f: tmp / "fine" / (f"{f}_dir" if kind == "dir" else f"{f}.out") for f, kind in flags.items()}


CASES = [(cmd, flag, kind, how) for cmd, (_, flags) in COMMANDS.items() for flag, kind in flags.items()
         for how in ("wrong_kind", "under_a_file", "unwritable_fs")]


@pytest.mark.parametrize("command,flag,kind,how", CASES, ids=[f"{c}-{f}-{h}" for c, f, _, h in CASES])
def test_unusable_output_is_refused_before_any_work(command, flag, kind, how, tmp_path, files, bad):
    paths = _fine_paths(command, tmp_path)
    if how == "wrong_kind":      # a folder where a file is wanted, or a file where a folder is
        target = tmp_path / "taken"
        if kind == "file":
            target.mkdir()
            (target / "keep.txt").write_text("mine")
        else:
            target.write_text("mine")
        expect = "a folder is wanted" if kind == "dir" else "a file is wanted"
    elif how == "under_a_file":
        (tmp_path / "plain.txt").write_text("mine")
        target = tmp_path / "plain.txt" / "sub" / "x.out"
        expect = "is a file"
    else:
        if not _usable_sysfs():
            pytest.skip("no read-only sysfs here")
        target = UNWRITABLE / "x.out"
        expect = "cannot be written"
    paths[flag] = target
    program = "hcap-train" if command.startswith("hcap-train") else "hcap"
    line = bad(_argv(command, files, paths), [f"--{flag}", target], outputs=[*paths.values(), tmp_path / "plain.txt"],
               program=program)
    assert expect in line


SAME_PATH = [("sync", "out", "plot"), ("calibrate", "out", "report"), ("landmarks eval", "out", "plot"),
             ("hcap-train landmarks", "out", "onnx")]


@pytest.mark.parametrize("command,a,b", SAME_PATH, ids=[c for c, _, _ in SAME_PATH])
def test_two_outputs_at_one_path_are_refused(command, a, b, tmp_path, files, bad):
    paths = _fine_paths(command, tmp_path)
    paths[b] = paths[a]
    program = "hcap-train" if command.startswith("hcap-train") else "hcap"
    line = bad(_argv(command, files, paths), [f"--{b}", paths[a]], outputs=[paths[a]], program=program)
    assert f"is also --{a}" in line


def _as_nobody(argv: list[str]) -> tuple[int, str]:
    """Run ``hcap argv`` in a forked child that has become user 'nobody': (exit status, stderr)."""
    import hcap.cli
    import hcap.cli._outputs
    import hcap.io.outputs
    import hcap.io.run_dir  # noqa: F401  (imported before the fork: the child may not read /root)

    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:   # the child
        try:
            os.close(r)
            os.dup2(w, 2)
            sys.stderr = os.fdopen(2, "w", buffering=1)
            os.setgid(65534)
            os.setuid(65534)
            rc = hcap.cli.main(argv)
        except SystemExit as exc:
            rc = exc.code
        except BaseException:
            import traceback

            traceback.print_exc()
            rc = 99
        sys.stderr.flush()
        os._exit(int(rc or 0))
    os.close(w)
    with os.fdopen(r) as f:
        err = f.read()
    _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status), err


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to run a command as another user")
@pytest.mark.parametrize("command", ["sync", "body track", "simulate", "body fit-prior"])
def test_read_only_folder_refused_for_a_user_without_write_permission(command, files):
    """A folder the user may not write (mode 0555, the command run as 'nobody')."""
    base = Path(tempfile.mkdtemp(prefix="hcap-ro-", dir="/tmp"))
    try:
        os.chmod(base, 0o755)
        ro = base / "ro"
        ro.mkdir()
        inputs = base / "in"
        inputs.mkdir()
        for f in files.iterdir():
            (inputs / f.name).write_bytes(f.read_bytes())
        os.chmod(ro, 0o555)
        paths = {f: ro / f"{f}.out" for f in COMMANDS[command][1]}
        rc, err = _as_nobody(_argv(command, inputs, paths))
        assert rc == 1 and "Traceback" not in err, err
        lines = [ln for ln in err.splitlines() if "error:" in ln]
        assert len(lines) == 1 and "permission denied" in lines[0] and str(ro) in lines[0], err
        assert os.listdir(ro) == []
    finally:
        os.chmod(base / "ro", 0o755)
        import shutil

        shutil.rmtree(base, ignore_errors=True)
