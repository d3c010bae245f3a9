"""The bad-input suite's harness: run a command in-process and judge how it failed.

:func:`expect_error` runs ``hcap`` (or ``hcap-train``) through its ``main`` in this process and
asserts what every bad input must give: exit status 1 (2 for a usage error argparse refuses),
exactly one ``error:`` line on stderr naming the file (or flag) at fault, no traceback, nothing
of a file's contents echoed, and the outputs exactly as they were before the run (a path that did
not exist still does not; a file or folder that did is byte for byte the same).
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import pytest

MOTION = Path(__file__).resolve().parents[2] / "hcap" / "assets" / "motion_demo.bvh"


def snapshot(path: Path) -> dict | None:
    """Everything at ``path``: None when absent, else {relative path: sha256 or 'dir'} of the tree."""
    path = Path(path)
    if not path.exists() and not path.is_symlink():
        return None
    if path.is_file():
        return {".": hashlib.sha256(path.read_bytes()).hexdigest()}
    out = {}
    for root, dirs, files in os.walk(path):
        for d in dirs:
            out[os.path.relpath(os.path.join(root, d), path)] = "dir"
        for f in files:
            p = os.path.join(root, f)
            out[os.path.relpath(p, path)] = hashlib.sha256(Path(p).read_bytes()).hexdigest()
    return out


def _main(program: str):
    if program == "hcap-train":
        from training.cli import main
    else:
        from hcap.cli import main
    return main


def expect_error(capsys, argv: list[str], names: str | Path | list, outputs=(), program: str = "hcap",
                 code: int = 1, must_not_contain: tuple[str, ...] = ()) -> str:
    """Run ``program argv`` in-process; assert it failed cleanly (see the module doc) and return the line.

    ``names``: what the error line must name (a path, a flag; several: all of them); ``outputs``: the
    paths the run could write, which must be left as they were; ``must_not_contain``: text (a file's
    contents) that must not appear on stderr.
    """
    outputs = [Path(o) for o in outputs]
    before = [snapshot(o) for o in outputs]
    capsys.readouterr()
    try:
        rc = _main(program)(list(map(str, argv)))
    except SystemExit as exc:   # argparse: usage errors
        rc = exc.code
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    assert rc == code, f"exit {rc}, expected {code}: {err}"
    lines = [ln for ln in err.splitlines() if "error:" in ln]
    assert len(lines) == 1, f"expected one error line, got: {err!r}"
    line = lines[0]
    for n in names if isinstance(names, list) else [names]:
        assert str(n) in line, f"{n!s} not named in {line!r}"
    for text in must_not_contain:
        assert text not in err, f"stderr echoes file contents: {err!r}"
    for o, b in zip(outputs, before):
        assert snapshot(o) == b, f"{o} changed by a failed run: {b} -> {snapshot(o)}"
    return line


@pytest.fixture
def bad(capsys):
    """``bad(argv, names, outputs=(), ...)``: :func:`expect_error` with this test's capsys."""
    def run(argv, names, outputs=(), **kw):
        return expect_error(capsys, argv, names, outputs, **kw)
    return run


@pytest.fixture(scope="session")
def depth_clip(tmp_path_factory):
    """A small synthetic depth take (4 frames, 160x120) with its intrinsics and truth, made once."""
    from hcap.synthetic.depth import SynthConfig, synthesize

    d = tmp_path_factory.mktemp("bad_input") / "clip"
    synthesize(MOTION, d, frames=4, config=SynthConfig(size=(160, 120)))
    return d


@pytest.fixture(scope="session")
def fast_track_config(tmp_path_factory):
    p = tmp_path_factory.mktemp("bad_input_cfg") / "fast.toml"
    p.write_text("first_iterations = 12\n")
    return p


@pytest.fixture
def files(tmp_path):
    """A few valid small inputs in a fresh folder: a PNG, a JSON camera, an npz, a BVH."""
    import cv2

    from hcap.camera import Camera

    d = tmp_path / "in"
    d.mkdir()
    img = np.full((120, 160), 90, np.uint8)
    cv2.imwrite(str(d / "img.png"), img)
    Camera.from_focal(200.0, (160, 120)).save(d / "cam.json")
    np.savez(d / "arrays.npz", a=np.arange(10.0))
    (d / "clip.bvh").write_text(MOTION.read_text())
    return d
