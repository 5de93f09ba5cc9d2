"""The compiled kernels themselves: numba `@njit` functions on plain arrays and scalars, nothing else.

Each mirrors one NumPy reference (named in its docstring) operation for operation, so that the two agree to
rounding; `mvcap.kernels` wraps them with types and picks the backend. Compiled with `cache=True` into the
cache directory `mvcap.kernels` sets before numba is imported. Detection and the mock's stamps release the
GIL (`nogil=True`: the capture threads run them in parallel); the fusion centre's microsecond steps keep it
(`_JIT_HOLD`). Untyped for mypy (numba has no stubs): only `mvcap.kernels` calls these.
"""

# mypy: ignore-errors
# ruff: noqa: PLR0912, PLR0915, C901, SIM110  (kernels: long loops, spelled out for the compiler)

from __future__ import annotations

import math

import numpy as np
from numba import njit

_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}
# The fusion centre's per-frame-set steps run for microseconds: they keep the GIL (as the NumPy code they replace
# does). Released and taken back around each call, the fusion thread queued behind the capture threads (Python's
# switch interval) at every one: live replay at 240 fps dropped more sets. Detection and the mock's stamps,
# which run in the capture threads for longer, release it.
_JIT_HOLD = {"cache": True, "nogil": False, "error_model": "numpy"}

# -- detection (reference: mvcap.detection._prepare/_select/_fast_blobs) --------------------------------------
_HALF = 6
_WINDOW = 2 * _HALF + 1


@njit(**_JIT)
def _find(parent, i):
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


_LOW7 = np.uint64(0x7F7F7F7F7F7F7F7F)
_HIGH = np.uint64(0x8080808080808080)
_ONES = np.uint64(0x0101010101010101)
_ZERO = np.uint64(0)


@njit(**_JIT)
def _row_hit(words, y, add, high_only):
    """Whether row y of `words` holds a byte > threshold: 8 bytes a word, no carry between bytes, OR-reduced
    over the row without an early exit (so that it vectorises)."""
    acc = _ZERO
    if high_only:
        for wi in range(words.shape[1]):
            word = words[y, wi]
            acc |= ((word & _LOW7) + add) & word
    else:
        for wi in range(words.shape[1]):
            word = words[y, wi]
            acc |= ((word & _LOW7) + add) | word
    return (acc & _HIGH) != _ZERO


@njit(**_JIT)
def _hit(word, add, high_only):
    """`word`'s 8 bytes with the top bit set where the byte is > threshold (`_row_hit`'s test, one word)."""
    return (((word & _LOW7) + add) & word if high_only else ((word & _LOW7) + add) | word) & _HIGH


@njit(**_JIT)
def _tail_hit(row, start, threshold):
    for x in range(start, row.shape[0]):
        if row[x] > threshold:
            return True
    return False


@njit(**_JIT)
def _close(runs, n, y, x0, x1):
    """Append run (y, x0, x1) at index n; the new count, or −1 when `runs` is full."""
    if n == runs.shape[0]:
        return -1
    runs[n, 0], runs[n, 1], runs[n, 2] = y, x0, x1
    return n + 1


_CHUNK = 8  # words (64 bytes) tested together before any is looked at


@njit(**_JIT)
def _byte_runs(row, lo, hi, threshold, runs, n, y, in_run, x0):
    """Bytes lo..hi−1 of row y, one by one, into `runs` (a run open at lo goes on): (n or −1 when full, whether a
    run is open at hi, its start)."""
    for x in range(lo, hi):
        if row[x] > threshold:
            if not in_run:
                in_run = True
                x0 = x
        elif in_run:
            n = _close(runs, n, y, x0, x - 1)
            if n < 0:
                return n, in_run, x0
            in_run = False
    return n, in_run, x0


@njit(**_JIT)
def _row_runs(row, words, y, threshold, add, high_only, runs, n):
    """Append row y's runs of bytes > threshold to `runs` (cap, 3) from index n, skipping the chunks of 64
    bytes and then the words (8 bytes) without one; returns the new count, or −1 when `runs` is full."""
    W = row.shape[0]
    n_words = words.shape[1]
    in_run = False
    x0 = 0
    for c0 in range(0, n_words, _CHUNK):
        c1 = min(c0 + _CHUNK, n_words)
        acc = _ZERO
        for wi in range(c0, c1):
            acc |= _hit(words[y, wi], add, high_only)
        if acc == _ZERO:
            if in_run:  # a run ends at the chunk's edge
                n = _close(runs, n, y, x0, 8 * c0 - 1)
                if n < 0:
                    return n
                in_run = False
            continue
        for wi in range(c0, c1):
            if _hit(words[y, wi], add, high_only) == _ZERO:
                if in_run:  # a run ends at the word's edge
                    n = _close(runs, n, y, x0, 8 * wi - 1)
                    if n < 0:
                        return n
                    in_run = False
                continue
            n, in_run, x0 = _byte_runs(row, 8 * wi, 8 * wi + 8, threshold, runs, n, y, in_run, x0)
            if n < 0:
                return n
    n, in_run, x0 = _byte_runs(row, 8 * n_words, W, threshold, runs, n, y, in_run, x0)  # past the last word
    if n < 0:
        return n
    if in_run:
        n = _close(runs, n, y, x0, W - 1)
    return n


@njit(**_JIT)
def _runs(img, words, threshold, runs):
    """Runs (M, 3) y, x0, x1 (inclusive) of pixels > threshold in raster order into `runs` (cap, 3), each
    run's component label (M,) 0..N−1 (8-connected, in order of first appearance), and N; M = −1 if `runs`
    is too small. `words` (H, W/8) uint64: the same rows 8 pixels a word (or (H, 0): bytes only), tested 8 at
    once for a byte > threshold to skip dark rows."""
    H, W = img.shape
    n_words = words.shape[1]
    add = np.uint64(127 - (threshold & 127)) * _ONES
    high_only = threshold >= 128  # then a byte needs its top bit set as well as low 7 bits > threshold − 128
    tail = 8 * n_words < W
    parent = np.empty(runs.shape[0], np.int32)
    n = 0
    prev_lo = prev_hi = 0
    for y in range(H):
        if not _row_hit(words, y, add, high_only) and not (
            tail and _tail_hit(img[y], 8 * n_words, threshold)
        ):
            prev_lo = prev_hi = n
            continue
        cur_lo = n
        n = _row_runs(img[y], words, y, threshold, add, high_only, runs, n)
        if n < 0:
            return runs[:0], parent[:0], -1
        for i in range(cur_lo, n):
            parent[i] = i
        # 8-connectivity with the previous row's runs: overlap with one pixel of slack either side
        j = prev_lo
        for i in range(cur_lo, n):
            a0, a1 = runs[i, 1], runs[i, 2]
            while j < prev_hi and runs[j, 2] + 1 < a0:
                j += 1
            k = j
            while k < prev_hi and runs[k, 1] <= a1 + 1:
                ri, rk = _find(parent, i), _find(parent, k)
                if ri != rk:
                    if ri < rk:
                        parent[rk] = ri
                    else:
                        parent[ri] = rk
                k += 1
        prev_lo, prev_hi = cur_lo, n
    label = np.empty(n, np.int32)
    root_label = np.full(n, -1, np.int32)
    n_comp = 0
    for i in range(n):
        r = _find(parent, i)
        if root_label[r] < 0:
            root_label[r] = n_comp
            n_comp += 1
        label[i] = root_label[r]
    return runs[:n], label, n_comp


@njit(**_JIT)
def _floor_level(img, threshold, bg_fixed, bg, sigma, floor_sigmas):
    """`mvcap.detection._floor`: background + floor_sigmas · noise over every 8th pixel, below threshold."""
    if not bg_fixed:
        s = 0
        s2 = 0
        count = 0
        H, W = img.shape
        for y in range(0, H, 8):
            for x in range(0, W, 8):
                v = np.int64(img[y, x])
                s += v
                s2 += v * v
                count += 1
        mean = s / count
        var = max(s2 / count - mean * mean, 0.0)
        if math.isnan(bg):
            bg = mean
        if math.isnan(sigma):
            sigma = math.sqrt(var)
    return int(min(threshold - 1, np.rint(bg + floor_sigmas * sigma)))


_PEAK_SHARE = 0.5  # `mvcap.detection._PEAK_SHARE`, `_PEAK_RADIUS_PX`
_PEAK_RADIUS = 2


@njit(**_JIT)
def _peaks(wt):
    """`mvcap.detection._peak_counts` of one blob's weights (h, w): local maxima over a (5, 5) neighbourhood
    in the top half of its range, ties to the first pixel in raster order."""
    h, w = wt.shape
    top = 0.0
    for y in range(h):
        for x in range(w):
            top = max(top, wt[y, x])
    count = 0
    for y in range(h):
        for x in range(w):
            v0 = wt[y, x]
            if not (v0 > 0 and v0 >= _PEAK_SHARE * top):
                continue
            v = v0 - (y * w + x) * 1e-6  # the reference's tie-break
            peak = True
            for yy in range(max(y - _PEAK_RADIUS, 0), min(y + _PEAK_RADIUS + 1, h)):
                for xx in range(max(x - _PEAK_RADIUS, 0), min(x + _PEAK_RADIUS + 1, w)):
                    if wt[yy, xx] - (yy * w + xx) * 1e-6 > v:
                        peak = False
            if peak:
                count += 1
    return count


@njit(**_JIT)
def _shape(m00, m10, m01, m20, m11, m02):
    """`mvcap.detection._central` and `_shape`: μ20, μ11, μ02, roundness and the major axis's angle (rad)."""
    cx, cy = m10 / m00, m01 / m00
    a, b, c = m20 - m10 * cx, m11 - m10 * cy, m02 - m01 * cy
    half = 0.5 * (a - c)
    half_diff = math.sqrt(half * half + b * b)
    mean = 0.5 * (a + c)
    lam1, lam2 = mean + half_diff, max(mean - half_diff, 0.0)
    roundness = math.sqrt(lam2 / lam1) if lam1 > 0 else 1.0
    return a, b, c, roundness, 0.5 * math.atan2(2 * b, a - c)


@njit(**_JIT)
def _filled_mask(runs, label, comp, bx0, by0, w, h, x0, y0, rw, rh, grow):
    """(rh, rw) 0/1 of the ROI with corner (x0, y0): the component's outer contour filled (its pixels and
    its holes, as cv2.drawContours fills it) in its box (corner bx0, by0, w × h), dilated `grow` times by a
    3 × 3 square (Chebyshev distance ≤ grow)."""
    grid = np.zeros((h + 2, w + 2), np.uint8)  # 1: the component; 2: background reached from outside
    for r in range(runs.shape[0]):
        if label[r] == comp:
            grid[runs[r, 0] - by0 + 1, runs[r, 1] - bx0 + 1 : runs[r, 2] - bx0 + 2] = 1
    stack = np.empty((h + 2) * (w + 2), np.int64)
    stack[0] = 0
    grid[0, 0] = 2
    top = 1
    while top:  # 4-connected flood of the background from the frame around the box
        top -= 1
        y, x = divmod(stack[top], w + 2)
        for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            yy, xx = y + dy, x + dx
            if 0 <= yy < h + 2 and 0 <= xx < w + 2 and grid[yy, xx] == 0:
                grid[yy, xx] = 2
                stack[top] = yy * (w + 2) + xx
                top += 1
    rows = np.zeros((rh, rw), np.uint8)  # dilated along x, then along y
    for y in range(h):
        ry = y + by0 - y0
        for x in range(w):
            if grid[y + 1, x + 1] != 2:
                rx = x + bx0 - x0
                for xx in range(max(rx - grow, 0), min(rx + grow + 1, rw)):
                    rows[ry, xx] = 1
    mask = np.zeros((rh, rw), np.float64)
    for y in range(rh):
        for x in range(rw):
            if rows[y, x]:
                for yy in range(max(y - grow, 0), min(y + grow + 1, rh)):
                    mask[yy, x] = 1.0
    return mask


@njit(**_JIT)
def _slow_blob(img, runs, label, comp, box, crowd, floor, threshold, pad, cfg, out, k):
    """`mvcap.detection._one_blob`: blob `comp` measured on its own padded ROI (masked by its filled, dilated
    contour if crowded), split along its minor axis if it is two; its rows written to `out` from column k.
    `cfg`: min and max area, max, merge, split and max split elongation. Returns the new column count."""
    H, W = img.shape
    bx0, by0, bx1, by1 = box[0], box[1], box[2], box[3]
    area = 0
    for y in range(by0, by1 + 1):
        for x in range(bx0, bx1 + 1):
            if img[y, x] > threshold:
                area += 1
    if not cfg[0] <= area <= cfg[1]:
        return k
    x0, y0 = max(bx0 - pad, 0), max(by0 - pad, 0)
    rw, rh = min(bx1 + pad + 1, W) - x0, min(by1 + pad + 1, H) - y0
    wt = np.empty((rh, rw))
    peak = 0
    for y in range(rh):
        for x in range(rw):
            v = np.int64(img[y0 + y, x0 + x])
            peak = max(peak, v)
            wt[y, x] = min(max(v - floor, 0), 255)  # cv2.subtract: saturated
    if crowd:
        wt *= _filled_mask(
            runs, label, comp, bx0, by0, bx1 - bx0 + 1, by1 - by0 + 1, x0, y0, rw, rh, max(pad, 1)
        )
    m00 = m10 = m01 = m20 = m11 = m02 = 0.0  # cv2.moments: sums of integers, exact
    for y in range(rh):
        for x in range(rw):
            v = wt[y, x]
            m00 += v
            m10 += v * x
            m01 += v * y
            m20 += v * x * x
            m11 += v * x * y
            m02 += v * y * y
    if m00 <= 0:
        return k
    cx, cy = m10 / m00, m01 / m00
    mu20, mu11, mu02, roundness, angle = _shape(m00, m10, m01, m20, m11, m02)
    if roundness * cfg[2] < 1.0:
        return k
    merged = roundness * cfg[3] < 1.0
    peaks = _peaks(wt) if merged else 1
    split = merged and roundness * cfg[4] <= 1.0 <= roundness * cfg[5]
    if split:  # `mvcap.detection._split`: the halves either side of the minor axis
        c, s = math.cos(angle), math.sin(angle)
        t0 = x0a = y0a = t1 = x1a = y1a = 0.0
        for y in range(rh):
            for x in range(rw):
                v = wt[y, x]
                if (x - cx) * c + (y - cy) * s > 0:
                    t0 += v
                    x0a += v * x
                    y0a += v * y
                else:
                    t1 += v
                    x1a += v * x
                    y1a += v * y
        if t0 > 0 and t1 > 0:
            centres = ((x0a / t0, y0a / t0), (x1a / t1, y1a / t1))
        else:
            centres = ((cx, cy), (np.nan, np.nan))
    else:
        centres = ((cx, cy), (np.nan, np.nan))
    for px, py in centres:
        if math.isnan(px):
            continue
        out[0, k], out[1, k] = x0 + px, y0 + py
        out[2, k] = area / 2 if split else area
        out[3, k] = roundness
        out[4, k] = peak
        out[5, k] = 1.0 if merged else 0.0
        out[6, k], out[7, k], out[8, k] = mu20 / m00, mu11 / m00, mu02 / m00
        out[9, k] = peaks
        k += 1
    return k


@njit(**_JIT)
def detect(img, words, runs_buf, threshold, bg_fixed, bg, sigma, floor_sigmas, pad, cfg):
    """One frame's blobs, as `mvcap.detection.detect_blobs` finds them: components, the batched path on fixed
    windows (`_fast_blobs`) and the slow path on each blob's own ROI (`_one_blob`). `cfg`: min and max area,
    max, merge, split and max split elongation.

    Returns the blobs sorted by y then x: xy (K, 2), area, radius, roundness, peak, merged, central second
    moments (K, 3) xx, xy, yy (px²) and peak count; whether a box lies strictly inside
    another (a blob in a ring's hole, which the reference's external contours never see: the caller
    then runs the reference); False for the last when `runs_buf` was too small (the caller retries)."""
    H, W = img.shape
    min_area, max_area, max_elongation, merge_elongation = cfg[0], cfg[1], cfg[2], cfg[3]
    split_elongation, max_split_elongation = cfg[4], cfg[5]
    runs, label, n = _runs(img, words, threshold, runs_buf)
    if n < 0:  # more runs than the buffer holds
        e = np.empty(0)
        return (
            np.empty((0, 2)),
            e,
            e,
            e,
            e,
            np.empty(0, np.bool_),
            np.empty((0, 3)),
            np.empty(0, np.int64),
            False,
            False,
        )
    floor = _floor_level(img, threshold, bg_fixed, bg, sigma, floor_sigmas)
    boxes = np.empty((n, 4), np.int64)
    boxes[:, 0] = W
    boxes[:, 1] = H
    boxes[:, 2] = -1
    boxes[:, 3] = -1
    for r in range(runs.shape[0]):
        c = label[r]
        boxes[c, 0] = min(boxes[c, 0], runs[r, 1])
        boxes[c, 1] = min(boxes[c, 1], runs[r, 0])
        boxes[c, 2] = max(boxes[c, 2], runs[r, 2])
        boxes[c, 3] = max(boxes[c, 3], runs[r, 0])
    fit = max(_WINDOW - 2 * pad, 0) if min(W, H) >= _WINDOW else 0
    inside_x, inside_y = 2 * (W - _WINDOW) + 1, 2 * (H - _WINDOW) + 1
    cols = np.empty((10, 2 * n))  # a split blob gives two
    slow = np.empty(n, np.int64)
    crowded = np.zeros(n, np.bool_)
    window = np.zeros((_WINDOW, _WINDOW))
    k = 0
    s = 0
    nested = False  # a box strictly inside another: the component may sit in the other's hole
    for i in range(n):
        x0, y0, x1, y1 = boxes[i, 0], boxes[i, 1], boxes[i, 2], boxes[i, 3]
        for j in range(n):
            if boxes[j, 0] < x0 and boxes[j, 1] < y0 and boxes[j, 2] > x1 and boxes[j, 3] > y1:
                nested = True
        w, h = x1 - x0 + 1, y1 - y0 + 1
        if w * h < min_area:  # `big`: the box must hold min_area_px
            continue
        reach = 0  # boxes reaching into this one padded by pad (itself included)
        for j in range(n):
            if (
                boxes[j, 0] < x1 + 1 + pad
                and boxes[j, 1] < y1 + 1 + pad
                and boxes[j, 2] + 1 > x0 - pad
                and boxes[j, 3] + 1 > y0 - pad
            ):
                reach += 1
        crowd = reach > 1
        q0, q1 = x0 + x1 + 1 - 2 * _HALF, y0 + y1 + 1 - 2 * _HALF
        fits = 0 <= q0 <= inside_x and 0 <= q1 <= inside_y and w <= fit and h <= fit
        if crowd or not fits:
            slow[s] = i
            crowded[s] = crowd
            s += 1
            continue
        cx, cy = q0 >> 1, q1 >> 1  # the window's corner
        m00 = m10 = m01 = m20 = m11 = m02 = 0
        area = 0
        peak = 0
        for yy in range(y0 - pad, y1 + pad + 1):
            wy = yy - cy
            for xx in range(x0 - pad, x1 + pad + 1):
                v = np.int64(img[yy, xx])
                wt = min(max(v - floor, 0), 255)  # cv2.subtract: saturated
                wx = xx - cx
                m00 += wt
                m10 += wt * wx
                m01 += wt * wy
                m20 += wt * wx * wx
                m11 += wt * wx * wy
                m02 += wt * wy * wy
                if v > threshold:
                    area += 1
                peak = max(peak, v)
        f00, f10, f01 = float(m00), float(m10), float(m01)
        # `_roundness`: m00 · (μ20, μ11, μ02), exact integers
        c20 = f00 * float(m20) - f10 * f10
        c11 = f00 * float(m11) - f10 * f01
        c02 = f00 * float(m02) - f01 * f01
        trace, diff = c20 + c02, math.hypot(c20 - c02, 2.0 * c11)
        roundness = math.sqrt((max(trace - diff, 0.0) + 1e-300) / (trace + diff + 1e-300))
        ok = min_area <= area <= max_area and roundness * max_elongation >= 1.0
        if not ok:
            continue
        merged = roundness * merge_elongation < 1.0
        if merged and roundness * split_elongation <= 1.0 and roundness * max_split_elongation >= 1.0:
            slow[s] = i  # two touching discs: the split path
            crowded[s] = False
            s += 1
            continue
        mx, my = f10 / f00, f01 / f00  # in window coordinates, as the reference divides
        cols[0, k] = mx + cx
        cols[1, k] = my + cy
        cols[2, k] = area
        cols[3, k] = roundness
        cols[4, k] = peak
        cols[5, k] = 1.0 if merged else 0.0
        cols[6, k] = float(m20) / f00 - mx * mx  # central second moments, px²
        cols[7, k] = float(m11) / f00 - mx * my
        cols[8, k] = float(m02) / f00 - my * my
        cols[9, k] = 1.0
        if merged:  # its peaks, on the window's weights within its padded box (`_fast_blobs`)
            window[:] = 0.0
            for yy in range(y0 - pad, y1 + pad + 1):
                for xx in range(x0 - pad, x1 + pad + 1):
                    window[yy - cy, xx - cx] = min(max(np.int64(img[yy, xx]) - floor, 0), 255)
            cols[9, k] = _peaks(window)
        k += 1
    for j in range(s):
        k = _slow_blob(
            img, runs, label, slow[j], boxes[slow[j]], crowded[j], floor, threshold, pad, cfg, cols, k
        )
    order = np.argsort(cols[0, :k], kind="mergesort")  # np.lexsort((x, y)): by y, then x
    order = order[np.argsort(cols[1, :k][order], kind="mergesort")]
    xy, mom = np.empty((k, 2)), np.empty((k, 3))
    area, radius, roundness, peak = np.empty(k), np.empty(k), np.empty(k), np.empty(k)
    merged, peaks = np.empty(k, np.bool_), np.empty(k, np.int64)
    for j in range(k):
        o = order[j]
        xy[j, 0], xy[j, 1] = cols[0, o], cols[1, o]
        area[j] = cols[2, o]
        radius[j] = math.sqrt(cols[2, o] / math.pi)
        roundness[j], peak[j], merged[j] = cols[3, o], cols[4, o], cols[5, o] > 0.5
        mom[j, 0], mom[j, 1], mom[j, 2] = cols[6, o], cols[7, o], cols[8, o]
        peaks[j] = np.int64(cols[9, o])
    return xy, area, radius, roundness, peak, merged, mom, peaks, nested, True


# -- undistortion (reference: mvcap.geometry._undistort_radial / _undistort_general) -------------------------
_STEP_TOL = 1e-6
_MAX_ITER = 30


@njit(**_JIT_HOLD)
def undistort(xd, yd, cam, dist, general, min_iter, out):
    """Ideal normalised (x, y) into `out` (2, M) of distorted normalised x_d, y_d (M,) of cameras `cam` (M,)
    with OpenCV coefficients `dist` (C, 8) k1 k2 p1 p2 k3 k4 k5 k6, by Newton per point (1-D on the scale for
    a radial model, 2-D when `general`). Returns False if a point did not converge."""
    for i in range(xd.shape[0]):
        c = cam[i]
        k1, k2, p1, p2, k3 = dist[c, 0], dist[c, 1], dist[c, 2], dist[c, 3], dist[c, 4]
        k4, k5, k6 = dist[c, 5], dist[c, 6], dist[c, 7]
        u, v = xd[i], yd[i]
        done = False
        if not general:
            rho = u * u + v * v
            s = 1.0 / (((k3 * rho + k2) * rho + k1) * rho + 1.0)
            for it in range(1, _MAX_ITER + 1):
                q = s * s * rho
                step = (((k3 * q + k2) * q + k1) * q + 1.0) * s - 1.0
                step /= ((7.0 * k3 * q + 5.0 * k2) * q + 3.0 * k1) * q + 1.0
                s -= step
                if it >= min_iter and abs(step) <= _STEP_TOL:
                    done = True
                    break
            out[0, i] = u * s
            out[1, i] = v * s
        else:
            r2 = u * u + v * v
            g = (((k3 * r2 + k2) * r2 + k1) * r2 + 1.0) / (((k6 * r2 + k5) * r2 + k4) * r2 + 1.0)
            x2, y2, xy = u * u, v * v, u * v
            tx = (3.0 * x2 + y2) * p2 + 2.0 * xy * p1
            ty = (x2 + 3.0 * y2) * p1 + 2.0 * xy * p2
            x, y = (u - tx) / g, (v - ty) / g
            for it in range(1, _MAX_ITER + 1):
                x2, y2, xy = x * x, y * y, x * y
                q = x2 + y2
                num = ((k3 * q + k2) * q + k1) * q + 1.0
                den = ((k6 * q + k5) * q + k4) * q + 1.0
                g = num / den
                dg2 = (
                    (6.0 * k3 * q + 4.0 * k2) * q + 2.0 * k1 - g * ((6.0 * k6 * q + 4.0 * k5) * q + 2.0 * k4)
                )
                dg2 /= den
                tx = (3.0 * x2 + y2) * p2 + 2.0 * xy * p1
                ty = (x2 + 3.0 * y2) * p1 + 2.0 * xy * p2
                ex, ey = u - x * g - tx, v - y * g - ty
                j11 = x2 * dg2 + g + (2.0 * p1 * y + 6.0 * p2 * x)
                j22 = y2 * dg2 + g + (6.0 * p1 * y + 2.0 * p2 * x)
                j12 = xy * dg2 + (2.0 * p1 * x + 2.0 * p2 * y)
                det = j11 * j22 - j12 * j12
                dx = (j22 * ex - j12 * ey) / det
                dy = (j11 * ey - j12 * ex) / det
                x += dx
                y += dy
                if it >= min_iter and abs(dx) <= _STEP_TOL and abs(dy) <= _STEP_TOL:
                    done = True
                    break
            out[0, i] = x
            out[1, i] = y
        if not done:
            return False
    return True


# -- N-view triangulation (reference: mvcap.geometry.Triangulator.solve / solve_weighted) -------------------
# The cofactors of a symmetric 3×3 stored as m00 m01 m02 m11 m12 m22 (geometry._COF) and their 3×3 layout.
_C0 = (3, 2, 1, 0, 1, 0)
_C1 = (5, 4, 4, 5, 2, 3)
_C2 = (4, 1, 2, 2, 0, 1)
_C3 = (4, 5, 3, 2, 4, 1)
_ADJ = ((0, 1, 2), (1, 3, 4), (2, 4, 5))


@njit(**_JIT)
def _cofactors(S, cof):
    """Cofactors (6,) of a symmetric 3×3 `S` (6,) (its adjugate) and its determinant."""
    for j in range(6):
        cof[j] = S[_C0[j]] * S[_C1[j]] - S[_C2[j]] * S[_C3[j]]
    return S[0] * cof[0] + S[1] * cof[1] + S[2] * cof[2]


@njit(**_JIT)
def _gn_system(X, coef, n, weights, hess_c, grad_c, rows, hess, grad):
    """`Triangulator._gauss_newton_system` for point n at the conditioned X (3,): Σ JᵀJ into `hess` (6,), Σ Jᵀr
    into `grad` (3,), each view's share times `weights[n, v]` when weights has columns."""
    V = coef.shape[1]
    hess[:] = 0.0
    grad[:] = 0.0
    weighted = weights.shape[1] > 0
    for v in range(V):
        pr0 = rows[v, 0] * X[0] + rows[v, 1] * X[1] + rows[v, 2] * X[2] + rows[v, 3]
        pr1 = rows[V + v, 0] * X[0] + rows[V + v, 1] * X[1] + rows[V + v, 2] * X[2] + rows[V + v, 3]
        pr2 = rows[2 * V + v, 0] * X[0] + rows[2 * V + v, 1] * X[1] + rows[2 * V + v, 2] * X[2]
        pr2 += rows[2 * V + v, 3]
        iw = coef[4, v, n] / pr2
        xh, yh = pr0 * iw, pr1 * iw
        h4 = iw * iw
        if weighted:
            h4 *= weights[n, v]
        h2, h3 = xh * h4, yh * h4
        h0, h1 = xh * h2, yh * h3
        g0 = (coef[2, v, n] - xh) * iw
        g1 = (coef[3, v, n] - yh) * iw
        if weighted:
            g0 *= weights[n, v]
            g1 *= weights[n, v]
        g2, g3 = xh * g0, yh * g1
        for r in range(6):
            hess[r] += (
                hess_c[r, v] * h0
                + hess_c[r, V + v] * h1
                + hess_c[r, 2 * V + v] * h2
                + hess_c[r, 3 * V + v] * h3
                + hess_c[r, 4 * V + v] * h4
            )
        for r in range(3):
            grad[r] += grad_c[r, v] * g0 + grad_c[r, V + v] * g1 + grad_c[r, 2 * V + v] * g2
            grad[r] += grad_c[r, 3 * V + v] * g3


@njit(**_JIT)
def _dlt_point(dlt, coef, n, S, cof, X):
    """The conditioned DLT of point n of the coefficients (5, V, N) into X (3,): its normal equations into S
    (10,), solved by the cofactors `cof` (6,); NaN where fewer than two views see it (S[9], the view count)."""
    V = coef.shape[1]
    S[:] = 0.0
    for k in range(5):
        for v in range(V):
            c = coef[k, v, n]
            if c != 0.0:
                for r in range(10):
                    S[r] += dlt[r, k * V + v] * c
    det = _cofactors(S, cof)
    if S[9] < 1.5:
        det = np.nan
    for i in range(3):
        X[i] = (cof[_ADJ[i][0]] * S[6] + cof[_ADJ[i][1]] * S[7] + cof[_ADJ[i][2]] * S[8]) / det


@njit(**_JIT)
def _gn_solve(X, hess, grad, cof, ridge):
    """One Gauss–Newton step on the conditioned X (3,) from Σ JᵀJ `hess` (6,), `ridge` added to its diagonal,
    and Σ Jᵀr `grad` (3,), by its cofactors into `cof` (6,). Returns its determinant (the covariance is
    cof / det)."""
    hess[0] += ridge
    hess[3] += ridge
    hess[5] += ridge
    det = _cofactors(hess, cof)
    for i in range(3):
        X[i] += (cof[_ADJ[i][0]] * grad[0] + cof[_ADJ[i][1]] * grad[1] + cof[_ADJ[i][2]] * grad[2]) / det
    return det


@njit(**_JIT)
def _cov_into(cov, n, cof, det, spread):
    """Point n's covariance into cov (N, 3, 3) mm² from the step's cofactors and determinant (conditioned)."""
    s2 = spread * spread
    for i in range(3):
        for j in range(3):
            cov[n, i, j] = cof[_ADJ[i][j]] / det * s2


@njit(**_JIT_HOLD)
def triangulate(dlt, coef, weights, hess_c, grad_c, rows, mode, ridge, spread, centre, out, cov):
    """Points into `out` (N, 3) mm from the coefficients (5, V, N): the conditioned DLT, then (mode 1) one
    Gauss–Newton step, or (mode 2) one weighted by `weights` (N, V) with the covariance into `cov` (N, 3, 3)
    (`ridge` added to the diagonal in the conditioned frame); mode 0 the DLT alone. NaN where fewer than two
    views see a point."""
    N = coef.shape[2]
    S = np.empty(10)
    cof = np.empty(6)
    X = np.empty(3)
    hess = np.empty(6)
    grad = np.empty(3)
    for n in range(N):
        _dlt_point(dlt, coef, n, S, cof, X)
        if mode > 0:
            _gn_system(X, coef, n, weights, hess_c, grad_c, rows, hess, grad)
            det = _gn_solve(X, hess, grad, cof, ridge if mode == 2 else 0.0)
            if mode == 2:
                _cov_into(cov, n, cof, det, spread)
        for i in range(3):
            out[n, i] = X[i] * spread + centre[i]


@njit(**_JIT_HOLD)
def _views_solve(k, uv, used, w, tri, proj, coef, wk, X, cov, err, S, cof, Xc, hess, grad):
    """`fusion.nview.views.solve_points` for point k on its `used[k]` views: the conditioned DLT, one weighted
    Gauss–Newton step and the covariance into X[k], cov[k] (`triangulate` mode 2 on one point), then each used
    view's reprojection error into err[k] (NaN elsewhere)."""
    dlt, hess_c, grad_c, rows, offset, ridge, spread, centre = tri
    A01, t01, A2, t2, f2, c2 = proj
    V = uv.shape[1]
    for v in range(V):
        if used[k, v]:
            x, y = uv[k, v, 0] - offset[v, 0], uv[k, v, 1] - offset[v, 1]
            coef[0, v, 0], coef[1, v, 0], coef[2, v, 0], coef[3, v, 0], coef[4, v, 0] = (
                x * x,
                y * y,
                x,
                y,
                1.0,
            )
            wk[0, v] = w[k, v]
        else:
            for r in range(5):
                coef[r, v, 0] = 0.0
            wk[0, v] = 0.0
    _dlt_point(dlt, coef, 0, S, cof, Xc)
    _gn_system(Xc, coef, 0, wk, hess_c, grad_c, rows, hess, grad)
    _cov_into(cov, k, cof, _gn_solve(Xc, hess, grad, cof, ridge), spread)
    for i in range(3):
        X[k, i] = Xc[i] * spread + centre[i]
    for v in range(V):  # `CameraStack.project_kc`: ideal pixels of X in every used view
        if not used[k, v]:
            err[k, v] = np.nan
            continue
        z = X[k, 0] * A2[0, v] + X[k, 1] * A2[1, v] + X[k, 2] * A2[2, v] + t2[v]
        iz = 1.0 / z
        e2 = 0.0
        for a in range(2):
            col = 2 * v + a
            q = (X[k, 0] * A01[0, col] + X[k, 1] * A01[1, col] + X[k, 2] * A01[2, col] + t01[col]) * iz
            d = q * f2[col] + c2[col] - uv[k, v, a]
            e2 += d * d
        err[k, v] = math.sqrt(e2)


@njit(**_JIT_HOLD)
def triangulate_views(uv, used, w, thr, min_keep, tri, proj, X, cov, err):
    """`fusion.nview.views.triangulate_views` without a prior, in place on `used` (K, C) and into X (K, 3),
    cov (K, 3, 3), err (K, C): each point solved on its finite used views, and while one reprojects beyond
    its threshold `thr` and more than `min_keep` remain, the worst view (ratio err / thr; ties: the lower
    camera; NaN errors never chosen) is dropped and the point solved again (§V: the wrong position is
    eliminated)."""
    K, V = uv.shape[0], uv.shape[1]
    coef = np.zeros((5, V, 1))
    wk = np.zeros((1, V))
    S = np.empty(10)
    cof = np.empty(6)
    Xc = np.empty(3)
    hess = np.empty(6)
    grad = np.empty(3)
    for k in range(K):
        n = 0
        for v in range(V):
            used[k, v] = used[k, v] and np.isfinite(uv[k, v, 0]) and np.isfinite(uv[k, v, 1])
            n += used[k, v]
        _views_solve(k, uv, used, w, tri, proj, coef, wk, X, cov, err, S, cof, Xc, hess, grad)
        for _ in range(V):
            worst, top = -1, -1.0
            for v in range(V):
                if used[k, v]:
                    ratio = err[k, v] / thr[k, v]
                    if ratio > top:  # NaN never compares greater (np.fmax and nanargmax skip it)
                        worst, top = v, ratio
            if not (top > 1.0 and n > min_keep):
                break
            used[k, worst] = False
            n -= 1
            _views_solve(k, uv, used, w, tri, proj, coef, wk, X, cov, err, S, cof, Xc, hess, grad)


@njit(**_JIT_HOLD)
def ray_pairs(origin, cam_of, d, i_in, j_in, all_pairs, min_sin, max_gap, min_depth, X, gap, i_out, j_out):
    """`fusion.nview.candidates.pair_candidates`' cross lines (`mvcap.geometry.midpoint_two_rays`): of the ray
    pairs i < j of different cameras (`all_pairs`) or of the pairs (i_in, j_in), those whose gap is ≤ `max_gap`
    with both feet beyond `min_depth`, in pair order into X (E, 3), gap, i_out, j_out (E,). Returns E."""
    G = cam_of.shape[0]
    n_in = i_in.shape[0]
    total = G * (G - 1) // 2 if all_pairs else n_in
    m = 0
    a_i, b_i = 0, 0
    for e in range(total):
        if all_pairs:
            if e == 0:
                a_i, b_i = 0, 1
            else:
                b_i += 1
                if b_i == G:
                    a_i += 1
                    b_i = a_i + 1
            if cam_of[a_i] == cam_of[b_i]:
                continue
            i, j = a_i, b_i
        else:
            i, j = i_in[e], j_in[e]
        ci, cj = cam_of[i], cam_of[j]
        g, s, t = _cross_line(origin[ci], d[i], origin[cj], d[j], min_sin, X[m])
        if not (s > min_depth and t > min_depth and g <= max_gap):  # NaN (near-parallel rays): never kept
            continue
        gap[m], i_out[m], j_out[m] = g, i, j
        m += 1
    return m


@njit(**_JIT_HOLD)
def project_gate(X, P, A01, R2, A2, t01, t2, f2, c2, uv, JT, z, MT):
    """`mvcap.geometry.CameraStack.project_kc` with its Jacobian for points X (T, 3) into uv (T, C, 2), JT
    (T, 3, 2C), z (T, C), and MT = P Jᵀ (T, 3, 2C) for their position covariances P (T, 3, 3): what
    `fusion.nview.mode.NViewFusion._assign_2d` gates with."""
    T, C = z.shape
    for k in range(T):
        for c in range(C):
            zz = X[k, 0] * A2[0, c] + X[k, 1] * A2[1, c] + X[k, 2] * A2[2, c] + t2[c]
            z[k, c] = zz
            iz = 1.0 / zz
            for a in range(2):
                col = 2 * c + a
                xy = (X[k, 0] * A01[0, col] + X[k, 1] * A01[1, col] + X[k, 2] * A01[2, col] + t01[col]) * iz
                uv[k, c, a] = xy * f2[col] + c2[col]
                fz = f2[col] * iz
                for r in range(3):
                    JT[k, r, col] = fz * (A01[r, col] - xy * R2[r, col])
        for r in range(3):
            for col in range(2 * C):
                MT[k, r, col] = (
                    P[k, r, 0] * JT[k, 0, col] + P[k, r, 1] * JT[k, 1, col] + P[k, r, 2] * JT[k, 2, col]
                )


@njit(**_JIT_HOLD)
def sigma_sums(used, err, w, ok, any_merged, w_min):
    """`fusion.nview.noise.BlobNoise._adapt_sigma`'s sums over the points `ok` (K,) (with `any_merged`, only
    those whose used views all weigh ≥ `w_min`): the degrees of freedom Σ (2N − 3) and Σ r² of the used views'
    finite errors."""
    dof = 0
    sq = 0.0
    for k in range(used.shape[0]):
        if not ok[k]:
            continue
        if any_merged:
            light = False
            for v in range(used.shape[1]):
                if used[k, v] and not w[k, v] >= w_min:
                    light = True
            if light:
                continue
        n = 0
        for v in range(used.shape[1]):
            if used[k, v]:
                n += 1
                e = err[k, v]
                if np.isfinite(e):
                    sq += e * e
        dof += 2 * n - 3
    return dof, sq


@njit(**_JIT_HOLD)
def share_merged(assign, uv, pred, merged, centroid, spread, few, lim, tracked, uncertain):
    """`fusion.nview.mode.NViewFusion._share_merged` in place on `assign` (T, C), `uv` (T, C, 2) and
    `uncertain` (n,): each marker with `few` views and no blob in a camera takes the nearest merged blob
    (flags `merged` (C, B)) another marker took there whose disc moments `spread` (C, B, 3) hold its
    prediction within d² ≤ `lim`; one sharer per blob (the first marker); both get the centroid shifted by
    their own offset from the pair's mean prediction."""
    T, C = assign.shape
    takers = np.empty((C, T), np.int64)  # each camera's rows that took a merged blob, ascending
    n_takers = np.zeros(C, np.int64)
    for t in range(T):
        for c in range(C):
            b = assign[t, c]
            if b >= 0 and merged[c, b]:
                takers[c, n_takers[c]] = t
                n_takers[c] += 1
    best = np.full((T, C), -1, np.int64)  # the taker (row) whose blob each (marker, camera) would share
    for tx in range(T):
        if not few[tx]:
            continue
        for c in range(C):
            if assign[tx, c] >= 0:
                continue
            top = np.inf
            for q in range(n_takers[c]):
                tj = takers[c, q]
                b = assign[tj, c]
                sxx, sxy, syy = spread[c, b, 0], spread[c, b, 1], spread[c, b, 2]
                det = sxx * syy - sxy * sxy
                r0 = pred[tx, c, 0] - centroid[c, b, 0]
                r1 = pred[tx, c, 1] - centroid[c, b, 1]
                d2 = (syy * r0 * r0 - 2 * sxy * r0 * r1 + sxx * r1 * r1) / det
                if det > 0 and d2 <= lim and d2 < top:
                    best[tx, c], top = tj, d2
    claimed = np.zeros((T, C), np.bool_)  # (taker, camera): its blob has its sharer
    for tx in range(T):
        for c in range(C):
            tj = best[tx, c]
            if tj < 0 or claimed[tj, c]:
                continue
            claimed[tj, c] = True
            b = assign[tj, c]
            assign[tx, c] = b
            for a in range(2):
                mid = 0.5 * (pred[tx, c, a] + pred[tj, c, a])
                uv[tx, c, a] = centroid[c, b, a] + (pred[tx, c, a] - mid)
                uv[tj, c, a] = centroid[c, b, a] + (pred[tj, c, a] - mid)
            uncertain[tracked[tx]] = True
            uncertain[tracked[tj]] = True


@njit(**_JIT_HOLD)
def views_summary(used, err, X, thr, min_views, ok, n_views, rms, mask):
    """`fusion.nview.views.summarize` into ok, n_views, rms, mask (K,): `consistent` (≥ `min_views` views, all
    within their thresholds `thr`, a finite point), the views used, their RMS error (`rms_residual`, NaN where
    none is finite) and their camera bits (`camera_mask`)."""
    for k in range(used.shape[0]):
        n, n_fin, worst, sq, bits = 0, 0, -1.0, 0.0, 0
        for v in range(used.shape[1]):
            if not used[k, v]:
                continue
            n += 1
            bits |= 1 << v
            e = err[k, v]
            r = e / thr[k, v]
            if np.isnan(r):
                worst = np.inf  # a used view without an error fails (`worst_ratio`)
            elif r > worst:
                worst = r
            if np.isfinite(e):
                n_fin += 1
                sq += e * e
        n_views[k] = n
        mask[k] = bits
        rms[k] = math.sqrt(sq / n_fin) if n_fin > 0 else np.nan
        ok[k] = n >= min_views and worst <= 1.0 and np.isfinite(X[k, 0])


@njit(**_JIT_HOLD)
def mahalanobis(d, S, out):
    """dᵀ S⁻¹ d into out (K,) for differences d (K, 3) and invertible S (K, 3, 3), S⁻¹ by its adjugate
    (`mvcap.geometry.mahalanobis`)."""
    inv = np.empty(9)
    for k in range(d.shape[0]):
        h0, h1, h2 = S[k, 0, 0], S[k, 0, 1], S[k, 0, 2]
        h3, h4, h5 = S[k, 1, 0], S[k, 1, 1], S[k, 1, 2]
        h6, h7, h8 = S[k, 2, 0], S[k, 2, 1], S[k, 2, 2]
        inv[0], inv[1], inv[2] = h4 * h8 - h5 * h7, h2 * h7 - h1 * h8, h1 * h5 - h2 * h4
        inv[3], inv[4], inv[5] = h5 * h6 - h3 * h8, h0 * h8 - h2 * h6, h2 * h3 - h0 * h5
        inv[6], inv[7], inv[8] = h3 * h7 - h4 * h6, h1 * h6 - h0 * h7, h0 * h4 - h1 * h3
        det = h0 * inv[0] + h1 * inv[3] + h2 * inv[6]
        acc = 0.0
        for i in range(3):
            row = (
                (inv[3 * i] / det) * d[k, 0]
                + (inv[3 * i + 1] / det) * d[k, 1]
                + (inv[3 * i + 2] / det) * d[k, 2]
            )
            acc += d[k, i] * row
        out[k] = acc


@njit(**_JIT_HOLD)
def frame_fill(norm, counts, f, c, merged, roundness, area, radius, limits, uv, usable, flags, whole, spread):
    """`fusion.nview.blobs.Frame.build` from every camera's blobs concatenated (M,): ideal pixels uv (C, B, 2)
    = norm (M, 2) · f + c per camera (`counts` (C,) blobs each), NaN-padded, `usable` where finite; the merged
    `flags` (C, B); `whole` (C, B) the merged blobs the detector left whole (roundness · split elongation > 1)
    or too small (area < split minimum; `limits` those two); `spread` (C, B, 3) a disc's moments r²/4 (1, 0,
    1). Returns whether any blob is flagged merged."""
    split_elongation, split_min_area = limits
    C, B = usable.shape
    any_merged = False
    m = 0
    for cam in range(C):
        for b in range(B):
            if b < counts[cam]:
                for a in range(2):
                    uv[cam, b, a] = norm[m, a] * f[cam, a] + c[cam, a]
                usable[cam, b] = np.isfinite(uv[cam, b, 0])
                mg = merged[m]
                flags[cam, b] = mg
                any_merged |= mg
                whole[cam, b] = mg and (roundness[m] * split_elongation > 1.0 or area[m] < split_min_area)
                q = radius[m] * radius[m] / 4
                spread[cam, b, 0], spread[cam, b, 1], spread[cam, b, 2] = q, q * 0.0, q
                m += 1
            else:
                uv[cam, b, 0] = uv[cam, b, 1] = np.nan
                usable[cam, b] = flags[cam, b] = whole[cam, b] = False
                spread[cam, b, 0] = spread[cam, b, 1] = spread[cam, b, 2] = np.nan
    return any_merged


@njit(**_JIT_HOLD)
def _cross_line(o1, d1, o2, d2, min_sin, mid):
    """The common perpendicular of the rays o1 + s d1, o2 + t d2 ((3,) each): its midpoint into mid (3,);
    returns its length and the feet s, t, NaN where the rays meet at sin ≤ `min_sin`."""
    w0, w1, w2 = o1[0] - o2[0], o1[1] - o2[1], o1[2] - o2[2]
    a = d1[0] * d1[0] + d1[1] * d1[1] + d1[2] * d1[2]
    b = d1[0] * d2[0] + d1[1] * d2[1] + d1[2] * d2[2]
    c = d2[0] * d2[0] + d2[1] * d2[1] + d2[2] * d2[2]
    dd = d1[0] * w0 + d1[1] * w1 + d1[2] * w2
    ee = d2[0] * w0 + d2[1] * w1 + d2[2] * w2
    ac = a * c
    den = ac - b * b
    if not den > ac * (min_sin * min_sin):
        den = np.nan
    s = (b * ee - c * dd) / den
    t = (a * ee - b * dd) / den
    g2 = 0.0
    for k in range(3):
        p1 = o1[k] + s * d1[k]
        p2 = o2[k] + t * d2[k]
        mid[k] = (p1 + p2) * 0.5
        g2 += (p1 - p2) * (p1 - p2)
    return math.sqrt(g2), s, t


@njit(**_JIT_HOLD)
def cross_lines(o1, d1, o2, d2, min_sin, points, gap, s_out, t_out):
    """`mvcap.geometry.midpoint_two_rays` for N ray pairs: origins o1, o2 (1, 3) (shared) or (N, 3), directions
    d1, d2 (N, 3) → the common perpendicular's midpoints (N, 3), lengths, and feet s, t (N,); NaN where the
    rays meet at sin ≤ `min_sin`."""
    shared1, shared2 = o1.shape[0] == 1, o2.shape[0] == 1
    for n in range(d1.shape[0]):
        i1 = 0 if shared1 else n
        i2 = 0 if shared2 else n
        gap[n], s_out[n], t_out[n] = _cross_line(o1[i1], d1[n], o2[i2], d2[n], min_sin, points[n])


@njit(**_JIT_HOLD)
def pairwise_distance(a, b, out):
    """Euclidean distances into out (A, B) between the rows of a (A, K) and b (B, K), squares added in order."""
    for i in range(a.shape[0]):
        for j in range(b.shape[0]):
            total = 0.0
            for k in range(a.shape[1]):
                d = a[i, k] - b[j, k]
                total += d * d
            out[i, j] = math.sqrt(total)


# -- nview's constant-velocity Kalman filter (reference: fusion.nview.filter.KalmanSteps) -------------------


@njit(**_JIT_HOLD)
def kf_predict(x, P, alive, F, Q, accel, accel_sigma, top):
    """x ← F x, P ← F P Fᵀ + s Q in place for the `alive` markers (x (n, 6), P (n, 6, 6)); s = (|a| / σ)² of
    each marker's smoothed acceleration a (n, 3) within [1, top²] (`KalmanSteps._accel_scale`; 1 if top ≤ 1)."""
    xo = np.empty(6)
    FP = np.empty((6, 6))
    for i in range(x.shape[0]):
        if not alive[i]:
            continue
        scale = 1.0
        if top > 1.0:
            r = math.sqrt(accel[i, 0] * accel[i, 0] + accel[i, 1] * accel[i, 1] + accel[i, 2] * accel[i, 2])
            r = min(max(r / accel_sigma, 1.0), top)
            scale = r * r
        for r in range(6):
            acc = 0.0
            for k in range(6):
                acc += x[i, k] * F[r, k]
            xo[r] = acc
        x[i, :] = xo
        for r in range(6):
            for c in range(6):
                acc = 0.0
                for k in range(6):
                    acc += F[r, k] * P[i, k, c]
                FP[r, c] = acc
        for r in range(6):
            for c in range(6):
                acc = 0.0
                for k in range(6):
                    acc += FP[r, k] * F[c, k]
                P[i, r, c] = acc + scale * Q[r, c]


@njit(**_JIT_HOLD)
def kf_update(x, P, accel, since, idx, z, R, dt):
    """Markers `idx` (K,) updated with 3D measurements z (K, 3), R (K, 3, 3) in place: K = P Hᵀ S⁻¹ (S = P₃₃ +
    R, inverted by its adjugate), x += K (z − x₃), P ← sym(P − K P₃·); the smoothed acceleration follows the
    velocity's change where the marker was measured in the previous frame too, else resets."""
    S = np.empty(9)
    Si = np.empty((3, 3))
    Kg = np.empty((6, 3))
    Pn = np.empty((6, 6))
    v_old = np.empty(3)
    for m in range(idx.shape[0]):
        i = idx[m]
        for r in range(3):
            for c in range(3):
                S[3 * r + c] = P[i, r, c] + R[m, r, c]
        a0 = S[4] * S[8] - S[5] * S[7]
        a1 = S[2] * S[7] - S[1] * S[8]
        a2 = S[1] * S[5] - S[2] * S[4]
        a3 = S[5] * S[6] - S[3] * S[8]
        a4 = S[0] * S[8] - S[2] * S[6]
        a5 = S[2] * S[3] - S[0] * S[5]
        a6 = S[3] * S[7] - S[4] * S[6]
        a7 = S[1] * S[6] - S[0] * S[7]
        a8 = S[0] * S[4] - S[1] * S[3]
        det = S[0] * a0 + S[1] * a3 + S[2] * a6
        Si[0, 0], Si[0, 1], Si[0, 2] = a0 / det, a1 / det, a2 / det
        Si[1, 0], Si[1, 1], Si[1, 2] = a3 / det, a4 / det, a5 / det
        Si[2, 0], Si[2, 1], Si[2, 2] = a6 / det, a7 / det, a8 / det
        for r in range(6):  # K[r, c] = (S⁻¹ P₃·)[c, r]
            for c in range(3):
                acc = 0.0
                for k in range(3):
                    acc += Si[c, k] * P[i, k, r]
                Kg[r, c] = acc
        for k in range(3):
            v_old[k] = x[i, 3 + k]
        d0, d1, d2 = z[m, 0] - x[i, 0], z[m, 1] - x[i, 1], z[m, 2] - x[i, 2]
        for r in range(6):
            x[i, r] += Kg[r, 0] * d0 + Kg[r, 1] * d1 + Kg[r, 2] * d2
        for r in range(6):
            for c in range(6):
                Pn[r, c] = P[i, r, c] - (
                    Kg[r, 0] * P[i, 0, c] + Kg[r, 1] * P[i, 1, c] + Kg[r, 2] * P[i, 2, c]
                )
        for r in range(6):
            for c in range(6):
                P[i, r, c] = 0.5 * (Pn[r, c] + Pn[c, r])
        cont = since[i] <= 1  # measured in the previous frame too
        for k in range(3):
            accel[i, k] = 0.7 * accel[i, k] + 0.3 * (x[i, 3 + k] - v_old[k]) / dt if cont else 0.0


# -- the α-β filter (reference: fusion.filter.AlphaBetaFilter, Eqs. 2–7) ------------------------------------


@njit(**_JIT_HOLD)
def ab_predict(p, v_hat, a_hat, dp, dv, da, dt, use_acc, p_hat, dp_hat):
    """Eqs. (2), (3) into p_hat, dp_hat (n, 3): p̂ = p + v̂ Δt + ½ â Δt², Δp̂ = Δp + Δv Δt + ½ Δa Δt²."""
    for i in range(p.shape[0]):
        for j in range(3):
            acc = a_hat[i, j] if use_acc else 0.0
            dacc = da[i, j] if use_acc else 0.0
            p_hat[i, j] = p[i, j] + v_hat[i, j] * dt + 0.5 * acc * dt * dt
            dp_hat[i, j] = dp[i, j] + dv[i, j] * dt + 0.5 * dacc * dt * dt


@njit(**_JIT_HOLD)
def ab_update(
    meas, is_measured, target, alpha, beta, dt, v_decay, a_decay,
    p, p_hat, dp, dp_hat, v, v_hat, dv, a, a_hat, da, p_last, frames_since, n_measured,
):  # fmt: skip
    """Eqs. (3)–(7) in place for every marker: measured again (Eqs. 4–7, Δp = |p − p̂|), measured for the first
    time (v = a = 0), or only predicted (p = p̂, Δp = Δp̂, v̂ and â damped towards `target` and zero)."""
    for i in range(p.shape[0]):
        m = is_measured[i] and np.isfinite(meas[i, 0]) and np.isfinite(meas[i, 1]) and np.isfinite(meas[i, 2])
        acquired = np.isfinite(p[i, 0])
        if m and n_measured[i] > 0:
            elapsed = float(frames_since[i] + 1) * dt
            p_hat_ok = np.isfinite(p_hat[i, 0])
            for j in range(3):
                v_new = (meas[i, j] - p_last[i, j]) / elapsed
                vh = alpha * v_new + (1 - alpha) * v_hat[i, j]  # Eq. (4)
                dv_new = alpha * abs(vh - v_new) + (1 - alpha) * dv[i, j]  # Eq. (5)
                a_new = (vh - v_hat[i, j]) / elapsed if n_measured[i] >= 2 else 0.0
                ah = beta * a_new + (1 - beta) * a_hat[i, j]  # Eq. (6)
                da_new = beta * abs(ah - a_new) + (1 - beta) * da[i, j]  # Eq. (7)
                if p_hat_ok:
                    dp[i, j] = abs(meas[i, j] - p_hat[i, j])
                v[i, j], v_hat[i, j], dv[i, j] = v_new, vh, dv_new
                a[i, j], a_hat[i, j], da[i, j] = a_new, ah, da_new
        elif m:
            for j in range(3):
                v[i, j] = v_hat[i, j] = a[i, j] = a_hat[i, j] = dp[i, j] = dv[i, j] = da[i, j] = 0.0
        if m:
            for j in range(3):
                p[i, j] = meas[i, j]
                p_last[i, j] = meas[i, j]
            frames_since[i] = 0
            n_measured[i] += 1
        elif acquired:
            for j in range(3):
                p[i, j] = p_hat[i, j]
                dp[i, j] = dp_hat[i, j]
                v_new = target[j] + (v_hat[i, j] - target[j]) * v_decay
                a_new = a_hat[i, j] * a_decay
                dv[i, j] = dv[i, j] + abs(v_new - v_hat[i, j])
                da[i, j] = da[i, j] + abs(a_new - a_hat[i, j])
                v_hat[i, j] = v_new
                a_hat[i, j] = a_new
            frames_since[i] += 1


# -- gating and assignment (reference: fusion.nview.mode._assign_2d, fusion.nview.gating) ------------------


@njit(**_JIT)
def _gate_query(uv, c, order, start, stop, pu, pv, lim, hit_b, hit_x, hit_y):
    """The blobs of camera c within the squared radius lim of (pu, pv), ascending by blob index: their count,
    into hit_b, hit_x, hit_y (offsets blob − prediction). Candidates by a binary search of the camera's blobs
    sorted along u (`order[start:stop]`), each then tested exactly, as `gating.gate_px` tests it."""
    r = math.sqrt(lim) * (1.0 + 1e-9) + 1e-6
    lo, hi = start, stop
    while lo < hi:  # first blob with u ≥ pu − r
        mid = (lo + hi) // 2
        if uv[c, order[mid], 0] < pu - r:
            lo = mid + 1
        else:
            hi = mid
    n = 0
    for k in range(lo, stop):
        b = order[k]
        if uv[c, b, 0] > pu + r:
            break
        rx = uv[c, b, 0] - pu
        ry = uv[c, b, 1] - pv
        if rx * rx + ry * ry <= lim:
            j = n  # insertion by blob index: the reference's flat (T, C, B) order
            while j > 0 and hit_b[j - 1] > b:
                hit_b[j], hit_x[j], hit_y[j] = hit_b[j - 1], hit_x[j - 1], hit_y[j - 1]
                j -= 1
            hit_b[j], hit_x[j], hit_y[j] = b, rx, ry
            n += 1
    return n


@njit(**_JIT)
def _gate_covariance(MT, JT, t, c, var):
    """S = J P Jᵀ + var·I of marker t in camera c by its entries a, b, d, as `_assign_2d` sums them."""
    a = MT[t, 0, 2 * c] * JT[t, 0, 2 * c] + MT[t, 1, 2 * c] * JT[t, 1, 2 * c]
    a = a + MT[t, 2, 2 * c] * JT[t, 2, 2 * c] + var
    d = MT[t, 0, 2 * c + 1] * JT[t, 0, 2 * c + 1] + MT[t, 1, 2 * c + 1] * JT[t, 1, 2 * c + 1]
    d = d + MT[t, 2, 2 * c + 1] * JT[t, 2, 2 * c + 1] + var
    b = MT[t, 0, 2 * c] * JT[t, 0, 2 * c + 1] + MT[t, 1, 2 * c] * JT[t, 1, 2 * c + 1]
    b = b + MT[t, 2, 2 * c] * JT[t, 2, 2 * c + 1]
    return a, b, d


@njit(**_JIT_HOLD)
def gate_edges(uv, pred, MT, JT, z, var, chi2, max_gate_sq, min_depth):
    """Steps 2–3's gate: the (marker, camera, blob) triples with |r|² within chi2·λmax(S) (and `max_gate_sq`,
    the marker in front of the camera) and Mahalanobis d² = rᵀ S⁻¹ r ≤ chi2, in (marker, camera, blob) order:
    rows, cameras, blobs (E,) and costs d² + log det S (E,). uv (C, B, 2) blobs, pred (T, C, 2) predictions,
    MT = P Jᵀ and JT = Jᵀ (T, 3, 2C), z (T, C) depths mm."""
    n_t, n_cam = z.shape
    n_blob = uv.shape[1]
    order = np.empty((n_cam, n_blob), np.int64)
    count = np.zeros(n_cam, np.int64)
    for c in range(n_cam):  # each camera's finite blobs sorted along u
        keys = np.empty(n_blob)
        idx = np.empty(n_blob, np.int64)
        m = 0
        for b in range(n_blob):
            if np.isfinite(uv[c, b, 0]) and np.isfinite(uv[c, b, 1]):
                keys[m] = uv[c, b, 0]
                idx[m] = b
                m += 1
        srt = np.argsort(keys[:m])
        for k in range(m):
            order[c, k] = idx[srt[k]]
        count[c] = m
    cap = 64
    rows = np.empty(cap, np.int64)
    cams = np.empty(cap, np.int64)
    cols = np.empty(cap, np.int64)
    costs = np.empty(cap)
    hit_b = np.empty(n_blob, np.int64)
    hit_x = np.empty(n_blob)
    hit_y = np.empty(n_blob)
    n_e = 0
    for t in range(n_t):
        for c in range(n_cam):
            a, b, d = _gate_covariance(MT, JT, t, c, var)
            det = a * d - b * b
            half = 0.5 * (a + d)
            lam = half + math.sqrt(max(half * half - det, 0.0))  # λmax(S)
            lim = chi2 * lam * (1.0 + 1e-9)
            if not lim <= max_gate_sq and not np.isnan(lim):  # np.minimum, NaN kept
                lim = max_gate_sq
            if not z[t, c] > min_depth:
                lim = -1.0
            pu, pv = pred[t, c, 0], pred[t, c, 1]
            if not (lim >= 0.0 and np.isfinite(pu) and np.isfinite(pv)):
                continue
            n = _gate_query(uv, c, order[c], 0, count[c], pu, pv, lim, hit_b, hit_x, hit_y)
            for k in range(n):
                ex, ey = hit_x[k], hit_y[k]
                d2 = (d * ex * ex - 2.0 * b * ex * ey + a * ey * ey) / det
                if not d2 <= chi2:
                    continue
                if n_e == cap:
                    cap *= 2
                    rows, cams = _grow(rows, cap), _grow(cams, cap)
                    cols, costs = _grow(cols, cap), _grow(costs, cap)
                rows[n_e], cams[n_e], cols[n_e] = t, c, hit_b[k]
                costs[n_e] = d2 + np.log(det)
                n_e += 1
    return rows[:n_e], cams[:n_e], cols[:n_e], costs[:n_e]


@njit(**_JIT)
def _grow(a, cap):
    out = np.empty(cap, a.dtype)
    out[: len(a)] = a
    return out


@njit(**_JIT_HOLD)
def assign_edges(rows, cams, cols, costs, n_cam, n_row, n_col, out):
    """`gating.assign_sparse` on the gated edges (E,) in (row, camera, col) order, into out (n_row, n_cam)
    (-1 = none): an edge alone on its row and its blob in its camera is taken; a camera's conflicting edges
    that share one row or one blob go to the cheapest (the first of equals, as `np.argmin`). Returns the
    edges (indices) of the cameras left for the Hungarian method, by camera, each in edge order."""
    out[:] = -1
    n_e = len(rows)
    row_deg = np.zeros(n_row * n_cam, np.int64)
    col_deg = np.zeros(n_cam * n_col, np.int64)
    for k in range(n_e):
        row_deg[rows[k] * n_cam + cams[k]] += 1
        col_deg[cams[k] * n_col + cols[k]] += 1
    hard = np.empty(n_e, np.int64)
    n_h = 0
    for k in range(n_e):
        if row_deg[rows[k] * n_cam + cams[k]] == 1 and col_deg[cams[k] * n_col + cols[k]] == 1:
            out[rows[k], cams[k]] = cols[k]
        else:
            hard[n_h] = k
            n_h += 1
    left = np.empty(n_h, np.int64)
    n_left = 0
    mine = np.empty(n_h, np.int64)
    for c in range(n_cam):
        m = 0
        for i in range(n_h):
            if cams[hard[i]] == c:
                mine[m] = hard[i]
                m += 1
        if m == 0:
            continue
        one_row, one_col = True, True
        for i in range(1, m):
            one_row = one_row and rows[mine[i]] == rows[mine[0]]
            one_col = one_col and cols[mine[i]] == cols[mine[0]]
        if one_row or one_col:
            best = mine[0]
            for i in range(1, m):  # np.argmin: the first minimum, or the first NaN
                if np.isnan(costs[best]):
                    break
                if costs[mine[i]] < costs[best] or np.isnan(costs[mine[i]]):
                    best = mine[i]
            out[rows[best], c] = cols[best]
        else:
            left[n_left : n_left + m] = mine[:m]
            n_left += m
    return left[:n_left]


@njit(**_JIT_HOLD)
def double_blobs(uv, spread, assign, pred, z, lim_sq, share_sq4, min_depth, double):
    """`fusion.nview.mode.NViewFusion._double_blobs`: for each blob a tracked marker took (`assign` (T, C)), the
    other markers with no blob in that camera, in front of it (`z` (T, C) > `min_depth`), whose prediction
    (`pred` (T, C, 2)) lies within `lim_sq` px² of the centroid and, on the blob's second moments `spread`
    (C, B, 3), d² ≤ `share_sq4`, with the pair's mean prediction nearer the centroid than the taker's: the
    taker's view set in `double` (T, C), in place. The reference's arithmetic, term by term; True if any."""
    n_t, n_cam = assign.shape
    owner = np.full((n_cam, uv.shape[1]), -1, np.int64)  # the row that took each blob (the last, as NumPy's)
    for tj in range(n_t):
        for c in range(n_cam):
            if assign[tj, c] >= 0:
                owner[c, assign[tj, c]] = tj
    found = False
    for c in range(n_cam):
        for tj in range(n_t):
            b = assign[tj, c]
            if b < 0 or owner[c, b] != tj:
                continue
            u, v = uv[c, b, 0], uv[c, b, 1]
            sxx, sxy, syy = spread[c, b, 0], spread[c, b, 1], spread[c, b, 2]
            det = sxx * syy - sxy * sxy
            if not det > 0:
                continue
            jx, jy = u - pred[tj, c, 0], v - pred[tj, c, 1]  # centroid − the taker's prediction
            for tx in range(n_t):
                if assign[tx, c] >= 0 or not z[tx, c] > min_depth:
                    continue
                ex, ey = u - pred[tx, c, 0], v - pred[tx, c, 1]  # centroid − the other's prediction
                if not ex * ex + ey * ey <= lim_sq:
                    continue
                d2 = (syy * ex * ex - 2 * sxy * ex * ey + sxx * ey * ey) / det
                mx, my = 0.5 * (jx + ex), 0.5 * (jy + ey)
                if d2 <= share_sq4 and mx * mx + my * my < jx * jx + jy * jy:
                    double[tj, c] = True
                    found = True
                    break
    return found


@njit(**_JIT_HOLD)
def one_view_update(x, P, uv, merged, uv_pred, jt, rows, tracked, cam, blob, var, chi2, clear, floor3):
    """`fusion.nview.mode.NViewFusion._one_view`: each coasting marker `tracked[rows[m]]` with one blob `blob[m]`
    in camera `cam[m]` corrected by it in place (x (n, 6), P (n, 6, 6)): the EKF update on the pixel, where
    d² ≤ `chi2`, the blob is not merged and no other tracked marker predicts within `clear` × its own distance
    + `floor3` px of it. The reference's arithmetic, term by term; returns how many were corrected."""
    n_t = uv_pred.shape[0]
    count = 0
    pht = np.empty((6, 2))
    hp = np.empty((2, 6))
    for m in range(rows.shape[0]):
        row, c, b, i = rows[m], cam[m], blob[m], tracked[rows[m]]
        if merged[c, b]:
            continue
        rx, ry = uv[c, b, 0] - uv_pred[row, c, 0], uv[c, b, 1] - uv_pred[row, c, 1]
        for k in range(6):
            for a in range(2):
                acc = 0.0
                for j in range(3):
                    acc += P[i, k, j] * jt[row, j, 2 * c + a]
                pht[k, a] = acc
        s = np.zeros((2, 2))
        for a in range(2):
            for bb in range(2):
                acc = 0.0
                for k in range(3):
                    acc += jt[row, k, 2 * c + a] * pht[k, bb]
                s[a, bb] = acc + (var if a == bb else 0.0)
        det = s[0, 0] * s[1, 1] - s[0, 1] * s[1, 0]
        i00, i01, i10, i11 = s[1, 1] / det, -s[0, 1] / det, -s[1, 0] / det, s[0, 0] / det
        d2 = rx * (i00 * rx + i01 * ry) + ry * (i10 * rx + i11 * ry)
        if not (np.isfinite(d2) and d2 <= chi2):
            continue
        if clear > 0:
            near = np.inf
            for t in range(n_t):
                if t == row:
                    continue
                dx, dy = uv_pred[t, c, 0] - uv[c, b, 0], uv_pred[t, c, 1] - uv[c, b, 1]
                d = math.sqrt(dx * dx + dy * dy)
                if np.isfinite(d) and d < near:
                    near = d
            if not near > clear * math.sqrt(rx * rx + ry * ry) + floor3:
                continue
        for a in range(2):
            for j in range(6):
                acc = 0.0
                for k in range(3):
                    acc += jt[row, k, 2 * c + a] * P[i, k, j]
                hp[a, j] = acc
        gain = np.empty((6, 2))
        for k in range(6):
            gain[k, 0] = pht[k, 0] * i00 + pht[k, 1] * i10
            gain[k, 1] = pht[k, 0] * i01 + pht[k, 1] * i11
        new = np.empty((6, 6))
        for k in range(6):
            x[i, k] += gain[k, 0] * rx + gain[k, 1] * ry
            for j in range(6):
                new[k, j] = P[i, k, j] - (gain[k, 0] * hp[0, j] + gain[k, 1] * hp[1, j])
        for k in range(6):
            for j in range(6):
                P[i, k, j] = 0.5 * (new[k, j] + new[j, k])
        count += 1
    return count


# -- the mock camera's blobs -----------------------------------------------------------------------------------
@njit(**_JIT)
def draw_stamps(img, flat, offset, size, q, xi, yi, ix, iy, sub):
    """Max-blend one stamp per blob k into img (H, W) uint8, clipped at the borders (`drivers.mock._draw`):
    stamp (iy, ix) of diameter bucket q is flat[offset[q] + (iy·sub + ix)·s² + r·s + c], s = size[q], its
    centre pixel (s // 2, s // 2) at (xi, yi). A max is order-free: the same image as one blob at a time."""
    h, w = img.shape
    for k in range(q.size):
        s = size[q[k]]
        base = offset[q[k]] + (iy[k] * sub + ix[k]) * s * s
        x0 = xi[k] - s // 2
        y0 = yi[k] - s // 2
        c0, c1 = max(0, -x0), min(s, w - x0)
        for r in range(max(0, -y0), min(s, h - y0)):
            row = base + r * s
            for c in range(c0, c1):
                v = flat[row + c]
                img[y0 + r, x0 + c] = max(img[y0 + r, x0 + c], v)
