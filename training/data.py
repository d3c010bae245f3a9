"""Annotated face datasets: readers for 300-W ``.pts``, dlib imglab XML and JSON/CSV lists.

Every reader returns a list of :class:`Annotation` with 0-based pixel coordinates (300-W ``.pts``
files are 1-based: one is subtracted on reading).  All faces of one dataset must have the same
number of points (68 for iBUG/300-W, but any count works).

Formats, chosen by what ``DATA_DIR`` holds (see :func:`read_dataset`):

- ``*.pts`` beside images of the same stem (``img.jpg`` + ``img.pts``, or ``img_1.pts`` for the
  first face of ``img.jpg`` as 300-W names extra faces).
- a dlib imglab XML (``<images><image file=..><box ..><part name=.. x=.. y=../></box>``): 0-based.
- a JSON list ``[{"image": "a.jpg", "points": [[x, y], ...]}, ...]`` (0-based), or a CSV with
  columns ``image,x0,y0,x1,y1,...`` (0-based, one face per row, header optional).

Example:
    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> _ = (d / "a.pts").write_text("version: 1\\nn_points: 2\\n{\\n1 1\\n11.5 21\\n}\\n")
    >>> read_pts(d / "a.pts").tolist()
    [[0.0, 0.0], [10.5, 20.0]]
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from hcap.errors import InputError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")


@dataclasses.dataclass
class Annotation:
    """One annotated face: the image file and its landmarks (L, 2), 0-based pixels."""

    image: Path
    points: np.ndarray


def read_pts(path: str | os.PathLike) -> np.ndarray:
    """Points (L, 2) of a 300-W/iBUG ``.pts`` file, converted to 0-based pixels."""
    p = Path(path)
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(p, f"cannot read ({exc})") from None
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    n = None
    for ln in lines:
        if ln.lower().startswith("n_points"):
            try:
                n = int(ln.split(":", 1)[1])
            except (IndexError, ValueError):
                raise InputError(p, f"bad n_points line {ln!r}") from None
    try:
        start, end = lines.index("{"), lines.index("}")
    except ValueError:
        raise InputError(p, "not a .pts file (no '{' ... '}' block)") from None
    try:
        pts = np.array([[float(v) for v in ln.split()[:2]] for ln in lines[start + 1:end]], dtype=np.float64)
    except ValueError:
        raise InputError(p, "non-numeric coordinate in the point block") from None
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) == 0:
        raise InputError(p, "point block must hold 'x y' pairs")
    if not np.all(np.isfinite(pts)):
        raise InputError(p, f"{int((~np.isfinite(pts)).any(1).sum())} point(s) are NaN or infinite")
    if n is not None and n != len(pts):
        raise InputError(p, f"n_points says {n} but the block has {len(pts)} points")
    return pts - 1.0  # 300-W is 1-based


def _image_for_pts(pts: Path) -> Path | None:
    stems = [pts.stem]
    head, _, tail = pts.stem.rpartition("_")
    if head and tail.isdigit():  # 300-W: img_1.pts, img_2.pts for the faces of img.jpg
        stems.append(head)
    for stem in stems:
        for suf in IMAGE_SUFFIXES + tuple(s.upper() for s in IMAGE_SUFFIXES):
            c = pts.with_name(stem + suf)
            if c.is_file():
                return c
    return None


def read_pts_folder(folder: str | os.PathLike) -> list[Annotation]:
    """All ``.pts`` files in ``folder`` (not recursive), each with the image beside it."""
    d = Path(folder)
    out = []
    for pts in sorted(d.glob("*.pts")):
        img = _image_for_pts(pts)
        if img is None:
            raise InputError(pts, "no image with the same name beside it")
        out.append(Annotation(img, read_pts(pts)))
    return out


def read_imglab_xml(path: str | os.PathLike) -> list[Annotation]:
    """Faces of a dlib imglab XML file (``<part name x y>``, 0-based, ordered by part name)."""
    p = Path(path)
    try:
        root = ET.parse(p).getroot()
    except (OSError, ET.ParseError) as exc:
        raise InputError(p, f"cannot parse XML ({exc})") from None
    out = []
    for image in root.iter("image"):
        file = image.get("file")
        if not file:
            raise InputError(p, "<image> without a file attribute")
        for box in image.iter("box"):
            parts = box.findall("part")
            if not parts:
                continue
            try:
                named = sorted(((int(q.get("name")), float(q.get("x")), float(q.get("y"))) for q in parts))
            except (TypeError, ValueError):
                raise InputError(p, f"bad <part> in the box of {file}") from None
            out.append(Annotation((p.parent / file), np.array([[x, y] for _, x, y in named])))
    return out


def read_json_list(path: str | os.PathLike) -> list[Annotation]:
    """``[{"image": ..., "points": [[x, y], ...]}, ...]`` with 0-based points, images relative to the file."""
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(p, f"cannot read JSON ({exc})") from None
    if isinstance(data, dict):
        data = data.get("faces", data.get("annotations"))
    if not isinstance(data, list):
        raise InputError(p, "expected a list of {'image', 'points'} objects")
    out = []
    for k, item in enumerate(data):
        try:
            pts = np.asarray(item["points"], dtype=np.float64)
            img = p.parent / item["image"]
        except (KeyError, TypeError, ValueError):
            raise InputError(p, f"entry {k}: needs 'image' and 'points' [[x, y], ...]") from None
        if pts.ndim != 2 or pts.shape[1] != 2:
            raise InputError(p, f"entry {k}: points must be [[x, y], ...]")
        out.append(Annotation(img, pts))
    return out


def read_csv_list(path: str | os.PathLike) -> list[Annotation]:
    """Rows ``image,x0,y0,x1,y1,...`` (0-based); a header row is skipped."""
    p = Path(path)
    out = []
    try:
        rows = list(csv.reader(p.read_text().splitlines()))
    except (OSError, csv.Error) as exc:
        raise InputError(p, f"cannot read CSV ({exc})") from None
    for k, row in enumerate(rows):
        if not row:
            continue
        try:
            vals = np.array([float(v) for v in row[1:]])
        except ValueError:
            if k == 0:
                continue  # header
            raise InputError(p, f"row {k + 1}: non-numeric coordinate") from None
        if len(vals) == 0 or len(vals) % 2:
            raise InputError(p, f"row {k + 1}: needs an even number of coordinates")
        out.append(Annotation(p.parent / row[0], vals.reshape(-1, 2)))
    return out


def read_dataset(path: str | os.PathLike) -> list[Annotation]:
    """Annotations from a folder (``.pts`` files, or one XML/JSON/CSV inside) or from such a file.

    Raises InputError when nothing is found, an image is missing, or the point counts differ.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(p, "no such file or folder")
    if p.is_dir():
        if any(p.glob("*.pts")):
            anns = read_pts_folder(p)
        else:
            lists = sorted([*p.glob("*.xml"), *p.glob("*.json"), *p.glob("*.csv")])
            if not lists:
                raise InputError(p, "no .pts files and no .xml/.json/.csv annotation list")
            if len(lists) > 1:
                raise InputError(p, f"several annotation lists ({', '.join(q.name for q in lists)}): name one")
            return read_dataset(lists[0])
    else:
        readers = {".xml": read_imglab_xml, ".json": read_json_list, ".csv": read_csv_list, ".pts": lambda q: [
            Annotation(_image_for_pts(Path(q)) or Path(q).with_suffix(".jpg"), read_pts(q))]}
        if p.suffix.lower() not in readers:
            raise InputError(p, "unknown annotation format (expected .pts, .xml, .json or .csv)")
        anns = readers[p.suffix.lower()](p)
    if not anns:
        raise InputError(p, "no annotated faces found")
    counts = {len(a.points) for a in anns}
    if len(counts) > 1:
        raise InputError(p, f"faces have different point counts {sorted(counts)}")
    for a in anns:
        if not a.image.is_file():
            raise InputError(a.image, "annotated image not found")
    return anns
