"""BVH motion files: reading, writing and forward kinematics.

A BVH file is a joint hierarchy (names, offsets from the parent in the parent's frame, channel lists)
and a table of channel values per frame.  Conventions kept here, as in the Biovision format and
the CMU conversions:

* Rotation channels are Euler angles in degrees, applied in the order listed: ``Zrotation Yrotation
  Xrotation`` means ``R = Rz · Ry · Rx`` (intrinsic), so any of the six orders is read correctly.
* A joint's local transform is ``T(offset) · R``; position channels, where a joint has them (the root),
  replace the offset on their axes (they are the joint's position in the parent's frame, as Blender
  reads them).
* ``End Site`` offsets are kept (per joint) so a file writes back as it was read.
* Units are the file's own (CMU: about 5.6 cm a unit; DAZ: cm); :attr:`Bvh.scale_to_m` is a guess from
  the skeleton's height, and :meth:`Bvh.scaled` changes units.

Example:
    >>> text = '''HIERARCHY
    ... ROOT Hips
    ... {
    ...   OFFSET 0 0 0
    ...   CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
    ...   JOINT Leg
    ...   {
    ...     OFFSET 0 -10 0
    ...     CHANNELS 3 Zrotation Yrotation Xrotation
    ...     End Site
    ...     {
    ...       OFFSET 0 -10 0
    ...     }
    ...   }
    ... }
    ... MOTION
    ... Frames: 1
    ... Frame Time: 0.1
    ... 0 20 0 90 0 0 0 0 0
    ... '''
    >>> bvh = parse_bvh(text)
    >>> bvh.names, bvh.parents.tolist()
    (['Hips', 'Leg'], [-1, 0])
    >>> bvh.global_positions()[0].round(6).tolist()
    [[0.0, 20.0, 0.0], [10.0, 20.0, 0.0]]
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hcap.errors import InputError
from hcap.io.atomic import write_text_atomic
from hcap.so3 import euler_to_matrix

ROTATION_CHANNELS = ("Xrotation", "Yrotation", "Zrotation")
POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")


@dataclass
class Bvh:
    """A parsed BVH clip.

    Attributes:
        names: J joint names, depth first as in the file.
        parents: (J,) parent indices, -1 for the root.
        offsets: (J, 3) offsets from the parent, file units.
        channels: per joint, its channel names in file order.
        end_sites: joint index -> (3,) End Site offset.
        frame_time: seconds per frame.
        motion: (F, C) channel values, C = total channel count, file order.
    """

    names: list[str]
    parents: np.ndarray
    offsets: np.ndarray
    channels: list[tuple[str, ...]]
    end_sites: dict[int, np.ndarray] = field(default_factory=dict)
    frame_time: float = 1 / 120
    motion: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    source: str = "<bvh>"

    # -- sizes ------------------------------------------------------------------------------
    @property
    def num_joints(self) -> int:
        return len(self.names)

    @property
    def num_frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    def channel_slices(self) -> list[slice]:
        out, k = [], 0
        for ch in self.channels:
            out.append(slice(k, k + len(ch)))
            k += len(ch)
        return out

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise InputError(self.source, f"no joint named {name!r} in the BVH") from None

    # -- kinematics -------------------------------------------------------------------------
    def local_rotations(self) -> np.ndarray:
        """(F, J, 3, 3) local rotation matrices from the Euler channels (identity where none)."""
        F, J = self.num_frames, self.num_joints
        R = np.broadcast_to(np.eye(3), (F, J, 3, 3)).copy()
        for j, (ch, sl) in enumerate(zip(self.channels, self.channel_slices())):
            rot = [(k, c) for k, c in enumerate(ch) if c in ROTATION_CHANNELS]
            if not rot:
                continue
            seq = "".join(c[0] for _, c in rot)  # e.g. "ZYX": upper case = intrinsic, in listed order
            angles = self.motion[:, [sl.start + k for k, _ in rot]]
            R[:, j] = euler_to_matrix(angles, seq).reshape(F, 3, 3)
        return R

    def local_translations(self) -> np.ndarray:
        """(F, J, 3) local translations: the offsets, replaced by position channels where present."""
        F = self.num_frames
        T = np.broadcast_to(self.offsets, (F, self.num_joints, 3)).copy()
        for j, (ch, sl) in enumerate(zip(self.channels, self.channel_slices())):
            for k, c in enumerate(ch):
                if c in POSITION_CHANNELS:
                    T[:, j, POSITION_CHANNELS.index(c)] = self.motion[:, sl.start + k]
        return T

    def global_transforms(self, rotations: np.ndarray | None = None, translations: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Global rotations (F, J, 3, 3) and positions (F, J, 3), file units."""
        R = self.local_rotations() if rotations is None else rotations
        T = self.local_translations() if translations is None else translations
        Rg = np.empty_like(R)
        pg = np.empty(R.shape[:2] + (3,))
        for j, p in enumerate(self.parents):
            if p < 0:
                Rg[:, j], pg[:, j] = R[:, j], T[:, j]
            else:
                Rg[:, j] = Rg[:, p] @ R[:, j]
                pg[:, j] = pg[:, p] + np.einsum("fab,fb->fa", Rg[:, p], T[:, j])
        return Rg, pg

    def global_positions(self) -> np.ndarray:
        """(F, J, 3) joint positions, file units."""
        return self.global_transforms()[1]

    def rest_positions(self) -> np.ndarray:
        """(J, 3) joint positions with all rotations zero and the root at its offset."""
        pos = np.zeros((self.num_joints, 3))
        for j, p in enumerate(self.parents):
            pos[j] = self.offsets[j] + (pos[p] if p >= 0 else 0)
        return pos

    @property
    def scale_to_m(self) -> float:
        """Metres per file unit, guessed from the rest skeleton's height as that of a 1.7 m person.

        The joints span about 0.9 of a person's height (the head top and soles are not joints).
        """
        rest = self.rest_positions()
        tips = [rest[j] + o for j, o in self.end_sites.items()]
        pts = np.concatenate([rest] + ([np.stack(tips)] if tips else []))
        height = np.ptp(pts[:, 1])
        return 1.0 if height <= 0 else 1.7 * 0.93 / height

    def scaled(self, factor: float) -> "Bvh":
        """The clip with lengths (offsets, end sites, position channels) multiplied by ``factor``."""
        motion = self.motion.copy()
        for ch, sl in zip(self.channels, self.channel_slices()):
            for k, c in enumerate(ch):
                if c in POSITION_CHANNELS:
                    motion[:, sl.start + k] *= factor
        return Bvh(list(self.names), self.parents.copy(), self.offsets * factor, list(self.channels),
                   {j: o * factor for j, o in self.end_sites.items()}, self.frame_time, motion, self.source)

    def frames(self, start: int = 0, stop: int | None = None, step: int = 1) -> "Bvh":
        """A clip of the frames ``start:stop:step`` (frame time scaled by ``step``)."""
        return Bvh(list(self.names), self.parents.copy(), self.offsets.copy(), list(self.channels),
                   dict(self.end_sites), self.frame_time * step, self.motion[start:stop:step].copy(), self.source)


# -- reading ------------------------------------------------------------------------------------
def read_bvh(path: str | os.PathLike) -> Bvh:
    """Read a BVH file; problems are :class:`InputError` naming the file and line."""
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "BVH file not found")
    try:
        text = p.read_text(encoding="utf-8", errors="strict")
    except UnicodeDecodeError:
        try:
            text = p.read_text(encoding="latin-1")
        except OSError as exc:  # pragma: no cover - OS-level failure
            raise InputError(p, f"cannot read ({exc})") from None
    return parse_bvh(text, source=str(p))


class _Lines:
    """BVH text read a line of tokens at a time, errors naming ``source`` and the line number."""

    def __init__(self, text: str, source: str):
        self.lines = text.splitlines()
        self.pos = 0
        self.source = source

    def err(self, lineno: int, msg: str) -> InputError:
        return InputError(f"{self.source}:{lineno}", msg)

    def next_tokens(self) -> tuple[int, list[str]]:
        while self.pos < len(self.lines):
            toks = self.lines[self.pos].split()
            self.pos += 1
            if toks:
                return self.pos, toks
        raise self.err(len(self.lines), "unexpected end of file in HIERARCHY")


def parse_bvh(text: str, source: str = "<bvh>") -> Bvh:
    """Parse BVH text (see :func:`read_bvh`)."""
    reader = _Lines(text, source)
    names, parents, offsets, channels, end_sites = _read_hierarchy(reader)
    n_ch = sum(len(c) for c in channels)
    n_frames, frame_time, motion = _read_motion(reader, n_ch)
    return Bvh(names, np.asarray(parents, dtype=np.int64), np.asarray(offsets, dtype=np.float64), channels,
               end_sites, frame_time, motion.reshape(n_frames, n_ch), source)


def _read_hierarchy(reader: _Lines):
    """The HIERARCHY section: joint names, parents, offsets, channels and End Sites."""
    err, next_tokens = reader.err, reader.next_tokens
    ln, toks = next_tokens()
    if toks[0].upper() != "HIERARCHY":
        raise err(ln, "expected HIERARCHY on its first line (not a BVH file?)")
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[tuple[str, ...]] = []
    end_sites: dict[int, np.ndarray] = {}
    stack: list[int] = []  # joint indices whose braces are open; -2 marks an End Site
    ln, toks = next_tokens()
    if toks[0] != "ROOT" or len(toks) < 2:
        raise err(ln, "expected 'ROOT name' after HIERARCHY")

    def floats(ln: int, toks: list[str], n: int, what: str) -> list[float]:
        if len(toks) != n + 1:
            raise err(ln, f"{what} needs {n} numbers, got {len(toks) - 1}")
        try:
            vals = [float(t) for t in toks[1:]]
        except ValueError:
            raise err(ln, f"{what} has a value that is not a number: {' '.join(toks[1:])!r}") from None
        if not all(np.isfinite(vals)):
            raise err(ln, f"{what} has NaN or infinity")
        return vals

    def open_joint(ln: int, name: str, parent: int) -> None:
        if name in names:
            raise err(ln, f"joint name {name!r} used twice")
        names.append(name)
        parents.append(parent)
        offsets.append([0.0, 0.0, 0.0])
        channels.append(())
        l2, t2 = next_tokens()
        if t2 != ["{"]:
            raise err(l2, f"expected '{{' after joint {name!r}")
        stack.append(len(names) - 1)

    open_joint(ln, " ".join(toks[1:]), -1)
    while stack:
        ln, toks = next_tokens()
        kw = toks[0]
        top = stack[-1]
        if kw == "OFFSET":
            vals = floats(ln, toks, 3, "OFFSET")
            if top == -2:
                end_sites[stack[-2]] = np.asarray(vals)
            else:
                offsets[top] = vals
        elif kw == "CHANNELS":
            if top == -2:
                raise err(ln, "an End Site has no channels")
            try:
                n = int(toks[1])
            except (IndexError, ValueError):
                raise err(ln, "CHANNELS needs a count") from None
            ch = tuple(toks[2:])
            if len(ch) != n:
                raise err(ln, f"CHANNELS says {n} but lists {len(ch)}")
            bad = [c for c in ch if c not in ROTATION_CHANNELS + POSITION_CHANNELS]
            if bad:
                raise err(ln, f"unknown channel {bad[0]!r}")
            channels[top] = ch
        elif kw == "JOINT":
            if top == -2:
                raise err(ln, "a JOINT inside an End Site")
            open_joint(ln, " ".join(toks[1:]), top)
        elif kw == "End":
            if top == -2:
                raise err(ln, "an End Site inside an End Site")
            l2, t2 = next_tokens()
            if t2 != ["{"]:
                raise err(l2, "expected '{' after End Site")
            stack.append(-2)
        elif kw == "}":
            stack.pop()
        else:
            raise err(ln, f"unexpected {kw!r} in HIERARCHY")
    return names, parents, offsets, channels, end_sites


def _read_motion(reader: _Lines, n_ch: int):
    """The MOTION section: the frame count, the frame time and the (F, n_ch) channel values."""
    err, next_tokens, lines = reader.err, reader.next_tokens, reader.lines
    ln, toks = next_tokens()
    if toks[0].upper() != "MOTION":
        raise err(ln, f"expected MOTION, got {toks[0]!r}")
    ln, toks = next_tokens()
    if len(toks) != 2 or toks[0] != "Frames:":
        raise err(ln, "expected 'Frames: N'")
    try:
        n_frames = int(toks[1])
    except ValueError:
        raise err(ln, f"frame count {toks[1]!r} is not an integer") from None
    ln, toks = next_tokens()
    if len(toks) != 3 or toks[:2] != ["Frame", "Time:"]:
        raise err(ln, "expected 'Frame Time: seconds'")
    try:
        frame_time = float(toks[2])
    except ValueError:
        raise err(ln, f"frame time {toks[2]!r} is not a number") from None
    if not frame_time > 0:
        raise err(ln, f"frame time must be positive, got {frame_time}")
    rows = [(i + 1, l) for i, l in enumerate(lines[reader.pos:], start=reader.pos) if l.strip()]
    if len(rows) < n_frames:
        raise err(len(lines), f"'Frames: {n_frames}' but only {len(rows)} frame lines")
    if len(rows) > n_frames:
        raise err(rows[n_frames][0], f"more frame lines than 'Frames: {n_frames}'")
    try:
        motion = np.array([l.split() for _, l in rows], dtype=np.float64) if rows else np.zeros((0, n_ch))
    except ValueError:
        # Ragged rows or a token that is not a number: find the first bad line for the message.
        for lno, l in rows:
            t = l.split()
            if len(t) != n_ch:
                raise err(lno, f"frame line has {len(t)} values, the hierarchy has {n_ch} channels") from None
            try:
                [float(x) for x in t]
            except ValueError:
                raise err(lno, "frame line has a value that is not a number") from None
        raise
    if motion.ndim != 2 or (n_frames and motion.shape[1] != n_ch):
        for lno, l in rows:
            if len(l.split()) != n_ch:
                raise err(lno, f"frame line has {len(l.split())} values, the hierarchy has {n_ch} channels")
    if not np.all(np.isfinite(motion)):
        bad = int(np.argwhere(~np.isfinite(motion))[0, 0])
        raise err(rows[bad][0], "frame line has NaN or infinity")
    return n_frames, frame_time, motion


# -- writing ------------------------------------------------------------------------------------
def _num(x: float) -> str:
    """Shortest text that reads back as the same float (exact round trip)."""
    r = repr(float(x))
    return r[:-2] if r.endswith(".0") else r


def format_bvh(bvh: Bvh) -> str:
    """BVH text of a clip; :func:`parse_bvh` of it gives the same arrays exactly."""
    children: dict[int, list[int]] = {j: [] for j in range(bvh.num_joints)}
    for j, p in enumerate(bvh.parents):
        if p >= 0:
            children[int(p)].append(j)
    out = ["HIERARCHY"]

    def emit(j: int, depth: int) -> None:
        ind = "\t" * depth
        out.append(f"{ind}{'ROOT' if bvh.parents[j] < 0 else 'JOINT'} {bvh.names[j]}")
        out.append(f"{ind}{{")
        out.append(f"{ind}\tOFFSET {' '.join(_num(v) for v in bvh.offsets[j])}")
        if bvh.channels[j]:
            out.append(f"{ind}\tCHANNELS {len(bvh.channels[j])} {' '.join(bvh.channels[j])}")
        for c in children[j]:
            emit(c, depth + 1)
        if j in bvh.end_sites:
            out.append(f"{ind}\tEnd Site")
            out.append(f"{ind}\t{{")
            out.append(f"{ind}\t\tOFFSET {' '.join(_num(v) for v in bvh.end_sites[j])}")
            out.append(f"{ind}\t}}")
        out.append(f"{ind}}}")

    # Depth-first order must match the channel order of the motion lines.
    order: list[int] = []

    def dfs(j: int) -> None:
        order.append(j)
        for c in children[j]:
            dfs(c)

    dfs(0)
    if order != list(range(bvh.num_joints)):
        raise ValueError("joints must be listed depth first (children after their parent, subtrees contiguous)")
    emit(0, 0)
    out += ["MOTION", f"Frames: {bvh.num_frames}", f"Frame Time: {_num(bvh.frame_time)}"]
    out += [" ".join(_num(v) for v in row) for row in bvh.motion]
    return "\n".join(out) + "\n"


def write_bvh(path: str | os.PathLike, bvh: Bvh) -> None:
    """Write a clip atomically."""
    write_text_atomic(path, format_bvh(bvh))
