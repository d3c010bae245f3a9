"""The foreground split at depth discontinuities into connected parts, and a part's fragments."""

from __future__ import annotations

import logging

import cv2
import numpy as np


log = logging.getLogger(__name__)


# -- step 5: connected parts ---------------------------------------------------------------
def depth_components(depth_m: np.ndarray, mask: np.ndarray, jump_rel: float = 0.04,
                     bridge_px: int = 0, bridge_jump_rel: float = 0.10) -> tuple[np.ndarray, int]:
    """Label the 4-connected parts of ``mask`` whose neighbouring depths differ by < ``jump_rel`` · depth.

    Gaps without readings up to ``bridge_px`` wide between surfaces within ``bridge_jump_rel`` are bridged
    (a stereo camera leaves such rings of holes, e.g. between the head and the shoulders), so the
    labels may cover pixels outside ``mask``; intersect with ``mask`` for the measured ones.

    Returns (labels (H, W) int32 with 0 = none, number of labels).

    Example:
        >>> d = np.array([[1.0, 1.0, 2.0, 2.0]], np.float32)
        >>> depth_components(d, d > 0)[0].tolist()
        [[1, 1, 2, 2]]
    """
    labels, n, _, _ = _depth_components(depth_m, mask, jump_rel, bridge_px, bridge_jump_rel)
    return labels, n


def _depth_components(depth_m, mask, jump_rel, bridge_px, bridge_jump_rel):
    """:func:`depth_components`, each label's bounding box, (n + 1, 4) int ``y0, y1, x0, x1`` (end
    exclusive; row 0 unused): the box of the label's interior pixels grown by the two steps in which
    the border pixels join, so it holds every pixel of the label; and (n + 1,) the number of each
    label's pixels inside ``mask`` (the measured ones; 0 for label 0)."""
    depth_m = np.asarray(depth_m, np.float32)
    measured = mask
    if bridge_px > 1:
        d, mask = _bridge_holes(depth_m, mask, bridge_px, bridge_jump_rel)
        # The filled gap's edges then link with the looser tolerance too: a filled pixel, the pixel
        # below it and the pixels right of those (np.roll's wrap-around at the last row and column
        # kept, so the labels do not change from the earlier implementation).
        loose = mask & ~(depth_m > 0)
        lo2 = loose.copy()
        lo2[1:] |= loose[:-1]
        lo2[0] |= loose[-1]
        lo3 = lo2.copy()
        lo3[:, 1:] |= lo2[:, :-1]
        lo3[:, 0] |= lo2[:, -1]
        tol = np.where(lo3, np.float32(bridge_jump_rel), np.float32(jump_rel)) * d
    else:
        d = np.where(mask, depth_m, np.float32(0))
        tol = np.float32(jump_rel) * d
    h, w = d.shape
    # Links to the right and down neighbours that lie on the same surface (|d1 - d0| and the larger
    # tolerance by OpenCV on the image views: the same floats, half the time of numpy's temporaries).
    right = mask[:, :-1] & mask[:, 1:] & _same_surface(d[:, :-1], d[:, 1:], tol[:, :-1], tol[:, 1:])
    down = mask[:-1, :] & mask[1:, :] & _same_surface(d[:-1, :], d[1:, :], tol[:-1, :], tol[1:, :])
    # A pixel is interior when all of its links inside the mask hold; label the interiors, then give
    # each border pixel the label of a neighbour it links to (so the silhouette keeps its edge pixels).
    broken = np.zeros((h, w), bool)
    broken[:, :-1] |= mask[:, 1:] & ~right
    broken[:, 1:] |= mask[:, :-1] & ~right
    broken[:-1, :] |= mask[1:, :] & ~down
    broken[1:, :] |= mask[:-1, :] & ~down
    interior = mask & ~broken
    n, labels, stats, _ = cv2.connectedComponentsWithStats(interior.astype(np.uint8), connectivity=4,
                                                            ltype=cv2.CV_32S)
    # Border pixels are few (a part's outline): work on their index list, not on whole-image passes.
    # Two passes reach border pixels one step from an interior pixel; within a pass every pixel reads
    # the labels as the pass began, preferring its right, left, lower, then upper neighbour.
    # Pixels of each label inside ``measured`` (the caller's mask): the interiors' areas, less the
    # bridged pixels among them, plus the measured border pixels that join below.
    counts = stats[:, cv2.CC_STAT_AREA].astype(np.int64)
    if measured is not mask:
        uy, ux = np.nonzero(interior & ~measured)
        counts -= np.bincount(labels[uy, ux], minlength=n)
    ty, tx = np.nonzero(mask & broken)  # the border pixels: in the mask, not interior, so unlabelled
    for _ in range(2):
        if len(ty) == 0:
            break
        got = np.zeros(len(ty), np.int32)
        for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            inside = (got == 0) & (ty + dy >= 0) & (ty + dy < h) & (tx + dx >= 0) & (tx + dx < w)
            i = np.flatnonzero(inside)
            yy, xx = ty[i], tx[i]
            link = right[yy, np.minimum(xx, xx + dx)] if dy == 0 else down[np.minimum(yy, yy + dy), xx]
            lab = labels[yy + dy, xx + dx]
            ok = link & (lab > 0)
            got[i[ok]] = lab[ok]
        done = got > 0
        labels[ty[done], tx[done]] = got[done]
        counts += np.bincount(got[done & measured[ty, tx]], minlength=n)
        ty, tx = ty[~done], tx[~done]
    x0, y0, bw, bh = stats[:, 0], stats[:, 1], stats[:, 2], stats[:, 3]
    boxes = np.stack([np.maximum(y0 - 2, 0), np.minimum(y0 + bh + 2, h),
                      np.maximum(x0 - 2, 0), np.minimum(x0 + bw + 2, w)], axis=1).astype(np.int64)
    counts[0] = 0
    return labels, int(n - 1), boxes, counts


def _same_surface(d0, d1, t0, t1) -> np.ndarray:
    """``|d1 - d0| < max(t0, t1)`` of float32 image views (OpenCV when the views are not empty)."""
    if d0.size == 0:
        return np.zeros(d0.shape, bool)
    return cv2.absdiff(d1, d0) < cv2.max(t0, t1)


def _bridge_holes(depth_m: np.ndarray, mask: np.ndarray, k: int, jump_rel: float) -> tuple[np.ndarray, np.ndarray]:
    """Fill the pixels without a reading whose k x k neighbourhood holds readings of one surface only
    (max - min below ``jump_rel`` of the depth, counting every reading, also those outside ``mask``)
    and whose nearest reading is in ``mask``; they take that nearest depth."""
    kernel = np.ones((k, k), np.uint8)
    d_all = np.asarray(depth_m, np.float32)
    big = np.float32(1e6)
    pos = d_all > 0
    far = cv2.dilate(d_all, kernel)
    near_all = cv2.erode(np.where(pos, d_all, big), kernel)
    near_fg = cv2.erode(np.where(mask, d_all, big), kernel)
    fill = ~pos & (near_fg < 1e5) & (near_fg <= near_all) & (far - near_all < jump_rel * near_all)
    d = np.where(mask, d_all, np.float32(0))
    d[fill] = near_fg[fill]
    return d, mask | fill


def _median(v: np.ndarray) -> float:
    """``float(np.median(v))`` of a non-empty 1-D array without NaN, the same value (the middle element,
    or the two middle ones averaged in ``v``'s dtype) without np.median's per-call overhead, which
    dominates for the small parts it is called on several times a frame."""
    k = len(v)
    p = np.partition(v, ((k - 1) // 2, k // 2))
    return float((p[(k - 1) // 2] + p[k // 2]) / 2)


def _label_boxes(labels: np.ndarray) -> np.ndarray:
    """Bounding boxes (L + 1, 4) ``y0, y1, x0, x1`` of the labels 1..L of an int image (empty ones 0, 0, 0, 0)."""
    ys, xs = np.nonzero(labels > 0)
    lab = labels[ys, xs]
    m = int(labels.max()) + 1 if labels.size else 1
    boxes = np.zeros((m, 4), np.int64)
    if len(lab):
        boxes[:, 0], boxes[:, 2] = labels.shape[0], labels.shape[1]
        np.minimum.at(boxes[:, 0], lab, ys)
        np.maximum.at(boxes[:, 1], lab, ys + 1)
        np.minimum.at(boxes[:, 2], lab, xs)
        np.maximum.at(boxes[:, 3], lab, xs + 1)
        empty = boxes[:, 1] == 0
        boxes[empty] = 0
    return boxes


def attach_fragments(labels: np.ndarray, person: int, depth_m: np.ndarray, reach_px: int,
                     jump_rel: float = 0.10, max_share: float = 0.6, passes: int = 2,
                     boxes: np.ndarray | None = None) -> np.ndarray:
    """The person's mask (H, W) with the small parts that lie within ``reach_px`` of it at its depth.

    Edge holes cut thin limbs at a distance (a hand at 4 m is two pixels wide, and the sensor drops
    pixels beside depth jumps), leaving a hand, a foot or both shins as fragments of their own.  A
    part joins when it is smaller than ``max_share`` of the person and some of the person's pixels
    next to it lie within ``jump_rel`` of its median depth; ``passes`` rounds reach fragments of fragments.
    ``boxes`` (L + 1, 4) ``y0, y1, x0, x1``: boxes holding each label (found when not given); each part
    is examined in its box grown by ``reach_px``, not over the whole image.

    Example:
        >>> lab = np.zeros((1, 12), np.int32); lab[0, :6] = 1; lab[0, 8] = 2; lab[0, 7] = 3
        >>> d = np.full((1, 12), 2.0, np.float32); d[0, 7] = 3.0       # part 3 is a metre behind
        >>> attach_fragments(lab, 1, d, 3).astype(int).tolist()
        [[1, 1, 1, 1, 1, 1, 0, 0, 1, 0, 0, 0]]
    """
    mask = labels == person
    if reach_px < 1:
        return mask
    if boxes is None:
        boxes = _label_boxes(labels)
    h, w = labels.shape
    r = int(reach_px)
    k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    n_person = int(np.count_nonzero(mask))
    out = mask.copy()
    done = {int(person)}

    def grow(b):  # a box y0, y1, x0, x1 grown by the reach, inside the image
        return max(int(b[0]) - r, 0), min(int(b[1]) + r, h), max(int(b[2]) - r, 0), min(int(b[3]) + r, w)

    ob = tuple(int(v) for v in boxes[person])  # the box of `out`
    for _ in range(passes):
        # Parts within reach of the mask: looked for in the mask's box grown by the reach.
        y0, y1, x0, x1 = grow(ob)
        o, lb = out[y0:y1, x0:x1], labels[y0:y1, x0:x1]
        near = cv2.dilate(np.ascontiguousarray(o).view(np.uint8), k).view(bool)
        cand = [int(c) for c in np.unique(lb[near & ~o & (lb > 0)]) if int(c) not in done]
        grown = False
        for lab in cand:
            y0, y1, x0, x1 = grow(boxes[lab])
            part = labels[y0:y1, x0:x1] == lab
            if int(np.count_nonzero(part)) > max_share * n_person:
                continue
            done.add(lab)
            d = depth_m[y0:y1, x0:x1]
            o = out[y0:y1, x0:x1]
            touch = cv2.dilate(part.view(np.uint8), k).view(bool) & o & (d > 0)
            part_z = part & (d > 0)
            if not touch.any() or not part_z.any():
                continue
            # Joined when some of the person's pixels next to it lie at its depth (a raised knee
            # beside a standing shin is nearer; the thigh the shin belongs to is not).
            z_part = _median(d[part_z])
            same = np.abs(d[touch] - z_part) < jump_rel * z_part
            if int(same.sum()) >= min(3, int(touch.sum())):
                o |= part
                b = boxes[lab]
                ob = (min(ob[0], int(b[0])), max(ob[1], int(b[1])), min(ob[2], int(b[2])), max(ob[3], int(b[3])))
                grown = True
        if not grown:
            break
    return out


