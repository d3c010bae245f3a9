""":mod:`hcap.body.track.segment_cache`: a read of the take kept between the offline passes gives the
segments a new read cuts, array for array, and a take too long for it is cut again."""

from __future__ import annotations

import dataclasses

import numpy as np

from hcap.body.depth import segment_take
from hcap.body.track.config import TrackConfig
from hcap.body.track.segment_cache import SegmentCache
from hcap.camera import Camera
from hcap.io.frames import list_depth_files


def _same_segment(a, b) -> bool:
    if a is None or b is None:
        return a is b
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            if x.dtype != y.dtype or x.shape != y.shape or not np.array_equal(x, y, equal_nan=x.dtype.kind == "f"):
                return False
        elif f.name == "floor":
            if (x is None) != (y is None) or (x is not None and not (np.array_equal(x.normal, y.normal)
                                                                      and x.offset == y.offset)):
                return False
        elif x != y:
            return False
    return True


def test_kept_reads_give_the_segments_a_new_read_cuts(clip):
    cam = Camera.load(clip / "intrinsics.json")
    files = list_depth_files(clip / "depth", "*")
    depth = TrackConfig().depth
    floor = next(segment_take(files, cam, depth)).segment.floor
    backward = list(range(len(files) - 1, -1, -1))
    fresh = {o[0]: list(segment_take(files, cam, depth, floor, None, o)) for o in (list(range(len(files))), backward)}
    cache = SegmentCache()
    made = []

    def maker(order):
        def make():
            made.append(order[0])
            return segment_take(files, cam, depth, floor, None, order)
        return make

    for _ in range(3):
        for order in (list(range(len(files))), backward):
            got = list(cache.frames(order, floor, maker(order)))
            assert [f.index for f in got] == order
            assert all(_same_segment(g.segment, f.segment) for g, f in zip(got, fresh[order[0]]))
            got[0].segment.points[:] = 0.0    # a reader's change does not reach the next read
    assert made == [0, len(files) - 1]          # each order cut once
    assert 0 < cache.bytes < 0.3e6 * 2 * len(files)

    # a read stopped early is not kept; a take over the budget is cut on every read
    order = list(range(len(files)))
    small = SegmentCache(max_bytes=cache.bytes / 4)
    stopped = small.frames(order, floor, maker(order))
    next(stopped)
    stopped.close()
    for _ in range(2):
        assert len(list(small.frames(order, floor, maker(order)))) == len(files)
    assert made[2:] == [0, 0, 0] and small.bytes == 0
