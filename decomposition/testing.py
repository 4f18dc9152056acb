"""Reference answers for halo exchanges, for tests (serial and under mpiexec).

Written from the definitions only (global index arithmetic on the ghosted box), not from
:mod:`decomposition.halo`'s buffers and regions. Blocks are given as (start, shape) of their
interior, so one rank can predict what any other rank must hold.
"""
from __future__ import annotations

import functools

import numpy as np


def _all(masks):
    """Logical and of broadcastable masks."""
    return functools.reduce(np.logical_and, masks)


def ghost_box(start, shape, global_shape, periodic):
    """Per-axis broadcastable arrays of a ghosted box: raw and wrapped global indices, side, has-image.

    side is -1 / +1 on the low / high ghost layer, 0 inside; has-image is True where the raw
    index lies in the domain or the axis is periodic.
    """
    raw, wrapped, side, ok = [], [], [], []
    for a in range(3):
        n, bshape = global_shape[a], [1, 1, 1]
        bshape[a] = shape[a] + 2
        g = np.arange(start[a] - 1, start[a] + shape[a] + 1).reshape(bshape)
        s = np.zeros(bshape, dtype=int)
        s.flat[0], s.flat[-1] = -1, 1
        raw.append(g)
        wrapped.append(g % n if periodic[a] else g)
        side.append(s)
        ok.append(((g >= 0) & (g < n)) | bool(periodic[a]))
    return raw, wrapped, side, ok


def _selected(stencil, q, side, sign):
    """Mask of cells whose message carries component q: c_q[a] == sign*side[a] wherever side[a] != 0."""
    if stencil is None:
        return np.ones((1, 1, 1), dtype=bool)
    return _all([(s == 0) | (int(stencil[q][a]) == sign * s) for a, s in enumerate(side)])


def expected_exchange(start, shape, global_shape, periodic, f, ncomp, stencil=None, sentinel=0, dtype=float):
    """Field (ncomp, ghosted) a block holds after a forward exchange.

    Interior (and every filled ghost) holds ``f(i, j, k, q)`` at the (wrapped) global index;
    ghosts without an image, or whose message does not carry q, hold ``sentinel``.
    """
    raw, wrapped, side, ok = ghost_box(start, shape, global_shape, periodic)
    interior = _all([s == 0 for s in side])
    has_src = _all(ok)
    out = np.empty((ncomp,) + tuple(int(n) + 2 for n in shape), dtype=dtype)
    for q in range(ncomp):
        filled = has_src & _selected(stencil, q, side, -1)
        out[q] = np.where(interior, f(*raw, q), np.where(filled, f(*wrapped, q), sentinel))
    return out


def expected_reverse(blocks, arrays, global_shape, periodic, stencil=None):
    """Fields (ncomp, ghosted) of all blocks after a reverse exchange of ``arrays``.

    ``blocks`` is a list of (start, shape) and ``arrays`` the matching (ncomp, ghosted) fields
    before the call. Interiors get their own value plus every ghost image of them (in the
    components that ghost sends), added in the order of the ghost sides in OFFSETS; sent
    ghosts become zero, the others keep their values.
    """
    from decomposition.halo import OFFSETS

    ncomp = arrays[0].shape[0]
    total = np.zeros((ncomp,) + tuple(global_shape), dtype=np.result_type(*arrays))
    masks, boxes = [], []
    for (start, shape), arr in zip(blocks, arrays):  # every interior its own value first
        raw, wrapped, side, ok = ghost_box(start, shape, global_shape, periodic)
        interior = _all([s == 0 for s in side])
        idx = np.broadcast_arrays(*wrapped)
        sl = tuple(slice(int(s), int(s) + int(n)) for s, n in zip(start, shape))
        total[(slice(None),) + sl] = arr[:, 1:-1, 1:-1, 1:-1]
        mq = [~interior & _all(ok) & _selected(stencil, q, side, +1) for q in range(ncomp)]
        masks.append(mq)
        boxes.append((idx, side))
    # then the ghost images, added in the order of the ghost side d they lie on (OFFSETS):
    # the order HaloExchange.reverse promises, so float sums can be compared to the bit
    for d in OFFSETS:
        for (idx, side), mq, arr in zip(boxes, masks, arrays):
            on_d = _all([np.broadcast_to(s == int(da), mq[0].shape) for s, da in zip(side, d)])
            for q in range(ncomp):
                take = mq[q] & on_d
                np.add.at(total[q], tuple(i[take] for i in idx), arr[q][take])
    out = []
    for (start, shape), arr, mq in zip(blocks, arrays, masks):
        res = arr.copy()
        sl = tuple(slice(int(s), int(s) + int(n)) for s, n in zip(start, shape))
        res[:, 1:-1, 1:-1, 1:-1] = total[(slice(None),) + sl]
        for q in range(ncomp):
            res[q][mq[q]] = 0
        out.append(res)
    return out
