"""Compiled (numba) kernels of Theta* with multi-goals; the API and its docs are in theta_star.py.

Everything here works on flat C-order indices (i = row * cols + col) of arrays the caller owns:
a search allocates nothing of grid size. Per-cell scratch arrays are valid only where their
stamp says so (`mark[i] == 2*sid` open, `2*sid + 1` closed; `goal_mark[i] == sid` goal), so a
new search costs nothing to reset.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from agents.core._grid_kernels import has_line_of_sight_flat

# s1..s8 of grid.NEIGHBOUR_OFFSETS (E, NE, N, NW, W, SW, S, SE): the expansion order is part of
# the tie-breaking, so the bench's naive Theta* uses the same order.
_OFF_R = np.array([0, -1, -1, -1, 0, 1, 1, 1], dtype=np.int64)
_OFF_C = np.array([1, 1, 0, -1, -1, -1, 0, 1], dtype=np.int64)
_STEP = np.array([1.0, math.sqrt(2.0)] * 4, dtype=np.float64)  # c(s, s') of each move
_NO_GOAL = np.int64(1) << 62


@njit(cache=True, nogil=True)
def _is_before(f1: float, h1: float, n1: int, f2: float, h2: float, n2: int) -> bool:
    """Heap order: f, then h (deeper first), then insertion counter (FIFO): a total order."""
    if f1 != f2:
        return f1 < f2
    if h1 != h2:
        return h1 < h2
    return n1 < n2


@njit(cache=True, nogil=True)
def _heap_push(hf, hh, hn, hv, size, f, h, n, v):
    i = size
    while i > 0:
        up = (i - 1) >> 1
        if not _is_before(f, h, n, hf[up], hh[up], hn[up]):
            break
        hf[i], hh[i], hn[i], hv[i] = hf[up], hh[up], hn[up], hv[up]
        i = up
    hf[i], hh[i], hn[i], hv[i] = f, h, n, v


@njit(cache=True, nogil=True)
def _heap_pop(hf, hh, hn, hv, size):
    """Remove the top; returns its cell. `size` is the size before the pop."""
    top = hv[0]
    size -= 1
    f, h, n, v = hf[size], hh[size], hn[size], hv[size]
    i = 0
    while True:
        child = 2 * i + 1
        if child >= size:
            break
        right = child + 1
        if right < size and _is_before(
            hf[right], hh[right], hn[right], hf[child], hh[child], hn[child]
        ):
            child = right
        if not _is_before(hf[child], hh[child], hn[child], f, h, n):
            break
        hf[i], hh[i], hn[i], hv[i] = hf[child], hh[child], hn[child], hv[child]
        i = child
    hf[i], hh[i], hn[i], hv[i] = f, h, n, v
    return top


@njit(cache=True, nogil=True)
def _lower_envelope_1d(f, n, out, v, z):
    """out[q] = min_p (q - p)^2 + f[p] (Felzenszwalb & Huttenlocher 2012); f[p] < 0: no site."""
    k = -1
    for q in range(n):
        if f[q] < 0:
            continue
        if k < 0:
            k = 0
            v[0] = q
            z[0] = -np.inf
            z[1] = np.inf
            continue
        fq = f[q] + q * q
        while True:
            p = v[k]
            s = (fq - (f[p] + p * p)) / (2.0 * (q - p))
            if s > z[k]:  # always true for k == 0 (z[0] = -inf)
                break
            k -= 1
        k += 1
        v[k] = q
        z[k] = s
        z[k + 1] = np.inf
    k = 0
    for q in range(n):
        while z[k + 1] < q:
            k += 1
        p = v[k]
        out[q] = (q - p) * (q - p) + f[p]


@njit(cache=True, nogil=True)
def goal_distance_transform(rows, cols, goal_r, goal_c, dist2):
    """dist2[i] = exact squared Euclidean distance from cell i to its nearest goal, obstacles
    ignored: Eq. 5 squared, for every cell at once, in O(rows * cols). Needs >= 1 goal."""
    far = rows + cols + 1  # more than any distance within a column
    for i in range(rows * cols):
        dist2[i] = far
    for j in range(goal_r.shape[0]):
        dist2[goal_r[j] * cols + goal_c[j]] = 0
    # Columns: distance to the nearest goal in the same column, then squared (-1 = none); swept
    # a row at a time so that memory is read in order.
    for r in range(1, rows):
        for i in range(r * cols, (r + 1) * cols):
            if dist2[i] != 0 and dist2[i - cols] < far:
                dist2[i] = dist2[i - cols] + 1
    for r in range(rows - 2, -1, -1):
        for i in range(r * cols, (r + 1) * cols):
            if dist2[i + cols] + 1 < dist2[i]:
                dist2[i] = dist2[i + cols] + 1
    for i in range(rows * cols):
        dist2[i] = -1 if dist2[i] >= far else dist2[i] * dist2[i]
    # Rows: lower envelope of the columns' parabolas.
    f = np.empty(cols, dtype=np.int64)
    out = np.empty(cols, dtype=np.int64)
    v = np.empty(cols, dtype=np.int64)
    z = np.empty(cols + 1, dtype=np.float64)
    for r in range(rows):
        base = r * cols
        for c in range(cols):
            f[c] = dist2[base + c]
        _lower_envelope_1d(f, cols, out, v, z)
        for c in range(cols):
            dist2[base + c] = out[c]


@njit(cache=True, nogil=True)
def _nearest_goal_d2(r, c, goal_r, goal_c):
    best = _NO_GOAL
    for j in range(goal_r.shape[0]):
        dr = goal_r[j] - r
        dc = goal_c[j] - c
        d2 = dr * dr + dc * dc
        if d2 < best:
            best = d2
    return best


@njit(cache=True, nogil=True)
def theta_star_search(
    passable,  # bool[rows*cols], C order
    rows,
    cols,
    start,  # flat index, passable
    goals,  # int64[k] flat indices inside the grid; repeated and non-passable ones are dropped
    mark,  # int32[>= n] stamps: 2*sid open, 2*sid+1 closed
    goal_mark,  # int32[>= n] stamps: sid = goal
    sid,
    g,  # float64[>= n]
    h,  # float64[>= n]
    parent,  # int64[>= n]
    dist2,  # int64[>= n] scratch for the distance transform
    edt_after,  # switch h to the distance transform after this many goal distances
):
    """Theta* (paper Alg. 1) from `start` until the first goal is popped; h = Eq. 5.

    Returns (goal, expanded, path, cost): goal = -1 when none is reachable; path holds flat
    indices start .. goal.
    """
    open_mark = 2 * sid
    closed_mark = open_mark + 1
    goal_r = np.empty(goals.shape[0], dtype=np.int64)
    goal_c = np.empty(goals.shape[0], dtype=np.int64)
    m = 0
    for j in range(goals.shape[0]):
        i = goals[j]
        if passable[i] and goal_mark[i] != sid:
            goal_mark[i] = sid
            goal_r[m] = i // cols
            goal_c[m] = i - goal_r[m] * cols
            m += 1
    if m == 0:
        return -1, 0, np.empty(0, dtype=np.int64), np.inf
    goal_r = goal_r[:m]
    goal_c = goal_c[:m]
    h_work = 0  # goal distances evaluated so far (brute force costs m per new cell)
    use_dt = False

    cap = 1024
    hf = np.empty(cap, dtype=np.float64)
    hh = np.empty(cap, dtype=np.float64)
    hn = np.empty(cap, dtype=np.int64)
    hv = np.empty(cap, dtype=np.int64)
    size = 0
    counter = 0

    sr0 = start // cols
    mark[start] = open_mark
    g[start] = 0.0
    h[start] = math.sqrt(float(_nearest_goal_d2(sr0, start - sr0 * cols, goal_r, goal_c)))
    h_work += m
    parent[start] = start
    _heap_push(hf, hh, hn, hv, size, h[start], h[start], counter, start)
    size += 1
    counter += 1

    found = -1
    expanded = 0
    while size > 0:
        s = _heap_pop(hf, hh, hn, hv, size)
        size -= 1
        if mark[s] == closed_mark:
            continue  # a stale entry: s was pushed again with a lower g (lazy decrease-key)
        if goal_mark[s] == sid:
            found = s
            break
        mark[s] = closed_mark
        expanded += 1
        sr = s // cols
        sc = s - sr * cols
        p = parent[s]
        pr = p // cols
        pc = p - pr * cols
        gs = g[s]
        gp = g[p]
        for k in range(8):
            nr = sr + _OFF_R[k]
            nc = sc + _OFF_C[k]
            if nr < 0 or nr >= rows or nc < 0 or nc >= cols:
                continue
            n = nr * cols + nc
            if not passable[n] or mark[n] == closed_mark:
                continue
            if k & 1 and not passable[sr * cols + nc] and not passable[nr * cols + sc]:
                continue  # diagonal squeeze between two blocked cells
            if mark[n] != open_mark:  # Alg. 1 step 6.2: first seen
                mark[n] = open_mark
                g[n] = np.inf
                if not use_dt and edt_after >= 0 and h_work >= edt_after:
                    goal_distance_transform(rows, cols, goal_r, goal_c, dist2)
                    use_dt = True
                if use_dt:
                    h[n] = math.sqrt(float(dist2[n]))
                else:
                    h[n] = math.sqrt(float(_nearest_goal_d2(nr, nc, goal_r, goal_c)))
                    h_work += m
            gn = g[n]
            via_s = gs + _STEP[k]  # step 6.5 candidate
            new_g = np.inf
            new_parent = s
            if p == s:  # the start: its parent is itself, and s -> s' is a valid move
                if via_s < gn:
                    new_g = via_s
            else:
                dpr = nr - pr
                dpc = nc - pc
                via_p = gp + math.sqrt(float(dpr * dpr + dpc * dpc))  # step 6.4 candidate
                if via_p >= gn and via_s >= gn:
                    continue  # neither step can improve g(s'): the line of sight is moot
                # Walk from s' (where new blockers are) back to parent(s), which s can see.
                if has_line_of_sight_flat(passable, cols, nr, nc, pr, pc):  # step 6.3
                    if via_p < gn:
                        new_g = via_p
                        new_parent = p
                elif via_s < gn:
                    new_g = via_s
            if new_g < gn:
                g[n] = new_g
                parent[n] = new_parent
                if size == cap:
                    cap *= 2
                    hf2 = np.empty(cap, dtype=np.float64)
                    hh2 = np.empty(cap, dtype=np.float64)
                    hn2 = np.empty(cap, dtype=np.int64)
                    hv2 = np.empty(cap, dtype=np.int64)
                    hf2[:size] = hf[:size]
                    hh2[:size] = hh[:size]
                    hn2[:size] = hn[:size]
                    hv2[:size] = hv[:size]
                    hf, hh, hn, hv = hf2, hh2, hn2, hv2
                _heap_push(hf, hh, hn, hv, size, new_g + h[n], h[n], counter, n)
                size += 1
                counter += 1

    if found < 0:
        return found, expanded, np.empty(0, dtype=np.int64), np.inf
    length = 1
    i = found
    while i != start:
        i = parent[i]
        length += 1
    path = np.empty(length, dtype=np.int64)
    i = found
    for j in range(length - 1, -1, -1):
        path[j] = i
        i = parent[i]
    return found, expanded, path, g[found]
