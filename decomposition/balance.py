"""Load balance: a cost model fitted from the ranks' measured work, and the re-split of the
block extents that equalises the predicted cost. No physics here: the caller says what
kinds of cells (and items, such as particles) there are and counts them.

Cost model. The work of a rank in one step is modelled as

    t = w_0 + sum_k w_k n_k

where n_k is the number of cells (or items) of kind k in its block and w_k the seconds per
cell of that kind and step; w_0 is a fixed time per step and rank (calls, launches), which
the same on every block does not change where the cuts go. The weights are fitted at run
time by least squares from the ranks' own measured work time (waiting for neighbours left
out) over the ranks and the last measurement intervals, with non-negative weights, and
pulled weakly towards the fallback weights (a ridge towards the prior), so that a kind the
data do not determine (say, no particle cells yet) keeps its fallback. Before the first
measurement the fallback weights are used.

Re-split. :func:`new_cuts` splits the planes of cells along one axis into contiguous blocks
with the smallest largest cost (bisection on that cost, a greedy fill, every block at least
`min_width` planes). A rectilinear re-split of a process grid applies it along each axis with
more than one block, to the plane costs summed over the other axes.

Everything here is local except :func:`global_plane_counts` (an Allreduce).
"""
from __future__ import annotations

import numpy as np


def plane_counts(codes, nkinds, axis, start, n):
    """Counts of each kind per global plane along `axis`: (n, nkinds) int64, zero outside
    this block. `codes`: int array of the block's cells (its interior, global index `start`
    along `axis` at index 0), each a kind in 0 .. nkinds - 1. Local."""
    codes = np.asarray(codes)
    width = codes.shape[axis]
    out = np.zeros((int(n), int(nkinds)), np.int64)
    flat = np.moveaxis(codes, axis, 0).reshape(width, -1).astype(np.int64)
    plane = np.arange(width, dtype=np.int64)[:, None] * int(nkinds)
    got = np.bincount((flat + plane).ravel(), minlength=width * int(nkinds)).reshape(width, int(nkinds))
    out[int(start):int(start) + width] = got
    return out


def item_plane_counts(positions, origin, dx, axis, n):
    """Items (particles) per global plane along `axis` from their positions (N, 3): (n,)
    int64; positions outside the domain are clipped onto its end planes. Local."""
    x = np.asarray(positions, float).reshape(-1, 3)[:, axis]
    i = np.clip(np.floor((x - float(origin)) / float(dx)).astype(np.int64), 0, int(n) - 1)
    return np.bincount(i, minlength=int(n)).astype(np.int64)


def global_plane_counts(comm, local):
    """Sum of every rank's :func:`plane_counts` (the whole domain's). Collective."""
    from mpi4py import MPI

    local = np.ascontiguousarray(local, np.int64)
    out = np.empty_like(local)
    comm.Allreduce(local, out, op=MPI.SUM)
    return out


class CostModel:
    """Seconds per step of each kind of cell or item, fitted from measured work.

    `names`: the kinds (columns of the counts); `fallback`: seconds per cell (item) and step
    of each, used before the first measurement and as the prior of the fit; `overhead`: the
    fallback fixed seconds per step and rank. `window`: measurement intervals kept for the
    fit (the newest). `prior`: how many measured rows the fallback weighs (each weight's
    relative deviation from it costs like that many rows missed by 100%). Local: each rank fits the same data to the same weights when it is
    given the same observations (the balancer gathers them).
    """

    def __init__(self, names, fallback, overhead=0.0, window=8, prior=1.0):
        self.names = tuple(str(n) for n in names)
        self.fallback = np.asarray(fallback, float)
        if self.fallback.shape != (len(self.names),) or np.any(self.fallback <= 0):
            raise ValueError(f"fallback weights: one positive value per kind {self.names}, got {fallback!r}")
        self.fallback_overhead = float(overhead)
        self.weights = self.fallback.copy()
        self.overhead = self.fallback_overhead
        self.window, self.prior = int(window), float(prior)
        self.rows = []        # [(counts (R, K) per step, seconds (R,) per step)]
        self.residual = None  # relative rms residual of the last fit (None: not fitted)
        self.fitted = False

    def observe(self, counts, steps, seconds):
        """One measurement interval: `counts` (R, K) cells (items) of each kind per rank
        (their mean over the interval), `seconds` (R,) each rank's measured work over `steps`
        steps. Intervals without steps or time are ignored."""
        counts = np.asarray(counts, float).reshape(-1, len(self.names))
        seconds = np.asarray(seconds, float).reshape(-1)
        if steps <= 0 or len(seconds) != len(counts) or not np.all(np.isfinite(seconds)) or seconds.sum() <= 0:
            return
        self.rows.append((counts, seconds / steps))
        del self.rows[:-self.window]

    def fit(self):
        """Least squares over the kept intervals and ranks: non-negative weights, pulled
        towards the fallback (a ridge of `prior` rows). Sets `weights`, `overhead` and
        `residual` (rms of the misfit over rms of the measured times); returns the weights."""
        if not self.rows:
            return self.weights
        A = np.concatenate([np.column_stack([np.ones(len(c)), c]) for c, _ in self.rows])
        y = np.concatenate([s for _, s in self.rows])
        prior = np.concatenate([[max(self.fallback_overhead, 1e-12)], self.fallback])
        # unknowns are multipliers theta of the prior: A diag(prior) theta = y, theta ~ 1
        M = A * prior
        # the prior weighs like `prior` measured rows whose time is off by the weight's
        # deviation: strong while there are few rows (one interval of 2 ranks cannot tell 6
        # weights apart), weak once there are many
        lam = self.prior * float(y @ y) / len(y)
        scale = np.sqrt(lam) * np.ones(M.shape[1])
        scale[0] = 0.0  # no prior on the fixed time: it is whatever the data say
        B = np.vstack([M, np.diag(scale)])
        z = np.concatenate([y, scale])
        theta = _nnls(B, z)
        w = theta * prior
        self.overhead, self.weights = float(w[0]), w[1:]
        fit = A @ w
        self.residual = float(np.sqrt(np.mean((fit - y) ** 2)) / max(np.sqrt(np.mean(y * y)), 1e-300))
        self.fitted = True
        return self.weights

    def costs(self, counts):
        """Predicted seconds per step of `counts` (..., K): the weighted sum (no fixed time)."""
        return np.asarray(counts, float) @ self.weights

    def describe(self):
        """One line: the weights (ns per cell and step) and the residual."""
        parts = [f"{n} {1e9 * w:.3g}" for n, w in zip(self.names, self.weights)]
        fit = f"residual {self.residual:.1%} over {sum(len(s) for _, s in self.rows)} rank-intervals" \
            if self.fitted else "fallback weights (not fitted yet)"
        return f"ns per step: {', '.join(parts)}, fixed {1e9 * self.overhead:.3g}; {fit}"


def _nnls(A, b, iters=None):
    """Non-negative least squares min |A x - b|, x >= 0 (Lawson and Hanson's active set; the
    problems here have a handful of unknowns)."""
    m, n = A.shape
    x = np.zeros(n)
    passive = np.zeros(n, bool)
    w = A.T @ (b - A @ x)
    tol = 1e-12 * max(1.0, float(np.abs(A).max()) * float(np.abs(b).max() if b.size else 1.0))
    for _ in range(iters or 3 * n + 10):
        if passive.all() or not np.any(w[~passive] > tol):
            break
        j = int(np.argmax(np.where(passive, -np.inf, w)))
        passive[j] = True
        while True:
            s = np.zeros(n)
            s[passive] = np.linalg.lstsq(A[:, passive], b, rcond=None)[0]
            if np.all(s[passive] > 0):
                x = s
                break
            neg = passive & (s <= 0)
            alpha = np.min(x[neg] / np.maximum(x[neg] - s[neg], 1e-300))
            x = x + alpha * (s - x)
            passive &= x > tol
            x[~passive] = 0.0
            if not passive.any():
                break
        w = A.T @ (b - A @ x)
    return x


def new_cuts(costs_per_plane, ranks_along_axis, min_width=1, max_width=None):
    """Cut positions (0, c_1, ..., n) of the planes along one axis into `ranks_along_axis`
    contiguous blocks, each at least `min_width` and at most `max_width` planes (None: no
    bound), with the smallest largest block cost (found by bisection on that cost with a
    greedy fill from the low end; the cost of a block is the sum of its planes'). Ties keep
    the blocks as equal in width as the costs allow. Raises ValueError when the planes cannot
    give every block a width within the bounds. Local."""
    c = np.maximum(np.asarray(costs_per_plane, float).reshape(-1), 0.0)
    n, p, mw = len(c), int(ranks_along_axis), max(1, int(min_width))
    xw = n if max_width is None else int(max_width)
    if p < 1 or n < p * mw or n > p * xw or xw < mw:
        raise ValueError(f"cannot split {n} planes into {p} blocks of {mw} to {xw} planes")
    if p == 1:
        return (0, n)
    if not c.sum() > 0:  # nothing to weigh: the equal split (within the bounds: n <= p xw)
        return tuple(int(v) for v in np.linspace(0, n, p + 1).round())
    # a tiny cost per plane, so that zero-cost stretches are shared evenly, not all given away
    c = c + 1e-9 * c.sum() / n
    P = np.concatenate([[0.0], np.cumsum(c)])

    def fill(bound):
        cuts, s = [0], 0
        for k in range(p - 1):
            room = min(n - (p - 1 - k) * mw, s + xw)  # the last cut this block may end at
            least = max(s + mw, n - (p - 1 - k) * xw)  # the first
            e = int(np.searchsorted(P, P[s] + bound * (1 + 1e-12), side="right")) - 1
            e = min(max(e, least), room)
            if P[e] - P[s] > bound * (1 + 1e-12):
                return None
            cuts.append(e)
            s = e
        if P[n] - P[s] > bound * (1 + 1e-12):
            return None
        return cuts + [n]

    lo = max(P[n] / p, 0.0)
    hi = P[n]
    best = fill(hi)
    assert best is not None
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        got = fill(mid)
        if got is None:
            lo = mid
        else:
            hi, best = mid, got
        if hi - lo <= 1e-9 * P[n]:
            break
    return tuple(int(v) for v in best)


def block_costs(costs_per_plane, cuts):
    """Cost of each block of `cuts` (sum of its planes)."""
    P = np.concatenate([[0.0], np.cumsum(np.asarray(costs_per_plane, float))])
    cuts = np.asarray(cuts, np.int64)
    return P[cuts[1:]] - P[cuts[:-1]]


def imbalance(costs):
    """max / mean of block costs (1.0 for no cost)."""
    costs = np.asarray(costs, float)
    mean = costs.mean() if costs.size else 0.0
    return float(costs.max() / mean) if mean > 0 else 1.0
