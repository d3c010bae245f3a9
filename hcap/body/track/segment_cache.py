"""A take's segments kept between the offline passes (:class:`SegmentCache`): the passes and the
refinement read the take in the same order again (forward, backward, forward, ...), and cutting
each frame again (:func:`~hcap.body.depth.segment_take`) cost about a fifth of their time."""

from __future__ import annotations

import dataclasses
from typing import Callable, Iterable, Iterator

import numpy as np

from hcap.body.depth import PersonSegment, TakeFrame


class SegmentCache:
    """Whole reads of a take kept for the next read in the same order from the same floor, up to
    ``max_bytes`` in all (the first reads that fit; a longer take is cut again each time).

    :meth:`frames` gives the frames a read makes (``make()``: :func:`~hcap.body.depth.segment_take`
    from the first frame of ``order``, no previous segment, ``floor`` held) or, when that read was
    kept, the same frames again, equal array for array.  A read is kept only when it ran to its end.
    Each segment is kept compact (the mask as bits, the depth as its raw units when they give the
    same metres exactly, the normals dropped when all NaN): ~0.2 MB a frame at 320x240.

    Example:
        >>> cache = SegmentCache(max_bytes=1e6)
        >>> made = []
        >>> def make():
        ...     made.append(1)
        ...     return iter([TakeFrame(0, None, 0.01)])
        >>> [f.index for f in cache.frames([0], None, make)], [f.index for f in cache.frames([0], None, make)], len(made)
        ([0], [0], 1)
    """

    def __init__(self, max_bytes: float = 32e6, scale_m: float = 0.001):
        self.max_bytes, self.scale_m = float(max_bytes), float(scale_m)
        self._reads: dict = {}
        self.bytes = 0

    @staticmethod
    def _key(order, floor) -> tuple:
        plane = None if floor is None else (tuple(np.asarray(floor.normal, np.float64).tolist()), float(floor.offset))
        return tuple(int(i) for i in order), plane

    def frames(self, order, floor, make: Callable[[], Iterable[TakeFrame]]) -> Iterator[TakeFrame]:
        key = self._key(order, floor)
        if key in self._reads:
            for packed in self._reads[key]:
                yield self._unpack(packed)
            return
        frames = make()
        kept, size = [], 0
        try:
            for frame in frames:
                if kept is not None:
                    packed = self._pack(frame)
                    size += _nbytes(packed)
                    kept.append(packed)
                    if self.bytes + size > self.max_bytes:
                        kept = None   # (too long a take for the cache: cut again on the next read)
                yield frame
        finally:
            close = getattr(frames, "close", None)
            if close is not None:
                close()
        if kept is not None and len(kept) == len(key[0]):
            self._reads[key] = kept
            self.bytes += size

    def _pack(self, frame: TakeFrame) -> tuple:
        seg = frame.segment
        if seg is None:
            return frame, None
        fields = {f.name: getattr(seg, f.name) for f in dataclasses.fields(seg)}
        mask = fields.pop("mask")
        fields["mask"] = (np.packbits(mask), mask.shape)
        depth = fields.pop("depth_m")
        raw = np.rint(depth / np.float32(self.scale_m))
        if raw.max(initial=0) <= np.iinfo(np.uint16).max and np.array_equal(
                np.multiply(raw.astype(np.uint16), np.float32(self.scale_m), dtype=np.float32), depth):
            fields["depth_m"] = ("raw", raw.astype(np.uint16))
        else:
            fields["depth_m"] = ("metres", depth.copy())
        normals = fields["normals"]
        if normals.dtype == np.float32 and np.isnan(normals).all():
            fields["normals"] = ("nan", normals.shape)
        else:
            fields["normals"] = normals.copy()
        for name in ("points", "pixels", "contour", "head_center", "up"):
            fields[name] = np.array(fields[name])   # (a copy: the reader of this read may change its own)
        fields["problems"] = list(fields["problems"])
        return frame._replace(segment=None), fields

    def _unpack(self, packed: tuple) -> TakeFrame:
        frame, fields = packed
        if fields is None:
            return frame
        f = dict(fields)
        bits, shape = f["mask"]
        f["mask"] = np.unpackbits(bits, count=int(np.prod(shape))).reshape(shape).astype(bool)
        kind, depth = f["depth_m"]
        f["depth_m"] = (np.multiply(depth, np.float32(self.scale_m), dtype=np.float32) if kind == "raw"
                        else depth.copy())
        if isinstance(f["normals"], tuple):
            f["normals"] = np.full(f["normals"][1], np.nan, np.float32)
        for name in ("points", "pixels", "normals", "contour", "head_center", "up"):
            f[name] = f[name].copy()   # (a fit must not change what the next read gets)
        f["problems"] = list(f["problems"])
        return frame._replace(segment=PersonSegment(**f))


def _nbytes(packed: tuple) -> int:
    _, fields = packed
    if fields is None:
        return 64
    total = 0
    for v in fields.values():
        for x in (v if isinstance(v, tuple) else (v,)):
            total += x.nbytes if isinstance(x, np.ndarray) else 8
    return total
