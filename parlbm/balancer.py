"""Dynamic load balancing of a Run: every `parallel.balance.every` steps the ranks' measured
work (waiting in halo exchanges left out) is compared; when max/mean exceeds
`parallel.balance.threshold`, the block extents are re-split along each axis of the process
grid to equalise the cost predicted by decomposition.balance.CostModel, and the run moves
onto the new blocks in memory (Run.resplit).

Cost model: seconds per step of each cell kind (the flags gas, fluid, interface, solid,
particle) and per particle, fitted from the measured work of the ranks over the last WINDOW
checks (the cost of a kind does not change during a run; a short window of 2 ranks' rows
could not tell the gas cells' cost from the fluid's: with 8 checks the fit gave gas 1.2-1.7
ns and fluid 16-18 ns on the bench's dam break and predicted the wrong rank as the slower).
The fallback weights before the first measurement (FALLBACK; what the fit finds on the
bench's 2-rank dam break, 2-core VM, 1 thread a rank): fluid 30 ns per cell and step
(stream-collide, wall links, lists), interface 100 ns (exchange, reconstruction,
conversions), gas 0.5 ns (flag scans), solid 3 ns (wall slots), a particle cell 20 ns
(until the coupling measures it), a particle 1 us per DEM step; fixed 0.3 ms per step.
The counts come from one pass over the flags (kernels.boundary.plane_kind_counts).

The first cuts of a balanced run (Run, initial_cuts) equalise the fallback cost of the
scene's initial liquid, so that the run starts balanced; a scene with particles starts on the
equal split.

A re-split is decided on the measured imbalance of the last two intervals on the current
cuts (one after a re-split): one interval in which a rank lost its core for a while does not
move the cuts on its own. The measure is the series column's: each rank's wall time in its
steps, the time in halo exchanges and in the DEM's particle exchanges left out
(Run.compute_seconds). The first
interval of a run (its first step loads or compiles the kernels) is not fitted, and the
first two steps after a re-split (the same for the new block shapes) are not counted.

Before the cuts are computed, the plane costs of each slab are scaled towards its measured
cost (Balancer._corrected, half-way in the logarithm): the fit sets how the cost is spread
over the planes, the measurement corrects how much each slab costs.

A re-split is done only when it pays: the predicted seconds saved over the next checks (at
most HORIZON of them, at most as many as the last re-split's cuts lasted, and not past the
run's end) must exceed its cost, the last re-split's seconds plus, for block widths the run
has not had, the compile of their kernels (the last one measured; COMPILE_SECONDS before).
And the re-splits with their first steps stay within RESPLIT_BUDGET of the run's wall time
(the time so far plus the steps left at the pace so far): a minute in which the VM takes a
rank's core for a while makes the measured imbalance swing, and re-splits chasing it would
cost more than they save.

Collective: maybe_rebalance must be called on every rank at the same step (a Simulation
callback on a step schedule).
"""
from __future__ import annotations

import math
import time as _time

import numpy as np

from decomposition import balance as B
from parlbm import flags

KINDS = ("gas", "fluid", "interface", "solid", "particle_cell", "particle")
FALLBACK = (0.5e-9, 30e-9, 100e-9, 3e-9, 20e-9, 1e-6)  # seconds per cell (particle) and step
FALLBACK_OVERHEAD = 3e-4                              # seconds per step and rank
MIN_FLUID_WIDTH = 4  # planes: the ghost layer and the free surface's band stay inside a block
MIN_GAIN = 0.97      # re-split only if the predicted imbalance drops below this times the current
WINDOW = 32          # checks the cost model is fitted over (see the module's doc)
HORIZON = 20         # checks over which a re-split must pay for itself (at most: the run's end)
RESPLIT_BUDGET = 0.02  # re-splits (and their first steps) spend at most this share of the run's predicted wall time
# the kernels of new block shapes, before a compile was measured: 1.7-6 s for the two
# stream-collide kernels of each rank's new block on the 2-core VM (2 ranks), by its load
COMPILE_SECONDS = 4.0


def grid_for(scene, nranks, shape, cuts=None):
    """(process grid, z capacity) of a run on `nranks` ranks (ProcessGrid's `dims` and
    `z_capacity`). Without balancing: the scene's grid, no capacity. With it, the "auto" grid
    is slabs along z when z has at least 2 MIN_FLUID_WIDTH planes per rank (else the longest
    axis, ProcessGrid's rule), and the blocks of a grid with more than one rank along z get
    populations allocated for `parallel.balance.capacity` times the equal split's z planes
    (at most the lattice's, at least the widest of `cuts`): z is the slowest axis of the cell
    numbering, so moving its cuts within that capacity keeps the stream-collide kernels'
    layout (kernels.codegen.layout) and compiles nothing. Local."""
    from decomposition.cartesian import auto_dims

    b, dims = scene.parallel.balance, scene.parallel.grid
    if b is None or nranks < 2:
        return dims, None
    if dims == "auto":
        dims = (1, 1, nranks) if shape[2] >= 2 * MIN_FLUID_WIDTH * nranks else auto_dims(nranks, shape)
    pz = int(dims[2])
    if pz < 2:
        return tuple(dims), None
    cap = min(int(shape[2]), math.ceil(b.capacity * shape[2] / pz - 1e-9))
    if cuts is not None:
        cap = max(cap, max(int(hi) - int(lo) for lo, hi in zip(cuts[2], cuts[2][1:])))
    return tuple(dims), cap


def initial_cuts(scene, comm, units, dims, zcap):
    """Cuts of the process grid `dims` that equalise the fallback cost (FALLBACK) of the
    scene's initial liquid, or None (the equal split) without a liquid fill to weigh or when
    they predict no gain (MIN_GAIN). The cells are weighed from the [[fluid.fill]] regions
    (boundaries.fill_fraction on this rank's block of the equal split): fluid where the
    fraction is 1 and no neighbour is empty, interface where it is mixed or a full cell has
    an empty neighbour, gas where it is 0. Walls, obstacles and particles are not counted
    (the first measured check corrects them). With a z capacity the cuts stay within it.
    Collective."""
    from decomposition.cartesian import ProcessGrid, Subdomain
    from parlbm import boundaries

    if (comm.Get_size() < 2 or isinstance(dims, str) or scene.fluid is None or not scene.fluid.fill
            or scene.has_particles or all(int(d) == 1 for d in dims)):
        return None
    shape = tuple(int(n) for n in units.shape)
    equal = ProcessGrid(comm, shape, scene.domain.periodic, dims, None, z_capacity=zcap)
    sub = Subdomain(equal)
    frac = boundaries.fill_fraction(scene, units, sub)
    full, empty = frac >= 1.0, frac <= 0.0
    near_empty = np.zeros_like(empty)
    for a in range(3):
        for s in (-1, 1):
            near_empty |= np.roll(empty, s, axis=a)
    codes = np.full(frac.shape, flags.GAS, np.int64)
    codes[~full & ~empty] = flags.INTERFACE
    codes[full] = np.where(near_empty[full], flags.INTERFACE, flags.FLUID)
    codes = codes[1:-1, 1:-1, 1:-1]
    model = B.CostModel(KINDS, FALLBACK, FALLBACK_OVERHEAD)
    cuts, gain = [], False
    for a in range(3):
        p = int(dims[a])
        if p == 1:
            cuts.append((0, shape[a]))
            continue
        local = np.zeros((shape[a], len(KINDS)), np.int64)
        local[:, :5] = B.plane_counts(codes, 5, a, int(sub.start[a]), shape[a])
        costs = model.costs(B.global_plane_counts(comm, local))
        cut = B.new_cuts(costs, p, min(MIN_FLUID_WIDTH, shape[a] // p), zcap if a == 2 else None)
        over = FALLBACK_OVERHEAD * (int(np.prod(dims)) // p)
        old = tuple(int(v) for v in equal.cuts[a])
        gain |= B.imbalance(B.block_costs(costs, cut) + over) < MIN_GAIN * B.imbalance(B.block_costs(costs, old) + over)
        cuts.append(cut)
    return [list(c) for c in cuts] if gain else None


class Balancer:
    """Watches `run` and re-splits it in place (Run.resplit).

    `every`, `threshold`: default from `run.scene.parallel.balance`. `force`: re-split at
    every check whatever the imbalance (tests). `propose(step, balancer)`: returns the cuts
    to use instead of the model's (tests; None: the model's). `log`: print the re-split lines
    (rank 0). The re-splits are kept in `history` (step, old and new cuts, measured and
    predicted imbalance, seconds), and in run.json as `rebalance` when the run has output.
    """

    def __init__(self, run, every=None, threshold=None, force=False, propose=None, log=True):
        b = run.scene.parallel.balance
        self.run = run
        self.every = int(every if every is not None else (b.every if b else 200))
        self.threshold = float(threshold if threshold is not None else (b.threshold if b else 1.15))
        self.force, self.propose, self.verbose = force, propose, log and run.comm.Get_rank() == 0
        self.model = B.CostModel(KINDS, FALLBACK, FALLBACK_OVERHEAD, window=WINDOW)
        self.history = []
        self.seconds = 0.0  # re-split wall seconds (max over ranks), all re-splits
        self.first_step_seconds = 0.0  # the first steps after them (kernel loads or compiles)
        self.checks = 0
        self.measured = []  # (steps, measured imbalance) of every interval, for the time average
        # the first interval holds the run's first step, which loads or compiles the kernels:
        # measured, but neither fitted nor averaged
        self._warmup = True
        self.skipped = 0  # re-splits not done: the predicted saving did not pay for their cost
        self.compile_seconds = COMPILE_SECONDS
        self._seen = self._widths(run.grid.cuts)  # block widths whose kernels this process has
        self.initial_cuts = [list(c) for c in run.grid.cuts]  # the run's first (initial_cuts or equal)
        self._pending_cold = False
        self._previous = None  # (seconds per rank, steps) of the last interval on the current cuts
        self._planes_cache = (None, None)  # ((step, axis), this block's plane counts)
        self._trend = {}  # axis -> [(step, plane counts)] of the last checks (look-ahead of the cuts)
        self._mark()
        self._clock = (_time.perf_counter(), run.sim.step)  # the run's pace, for the budget

    def attach(self):
        """Check on the run's clock every `every` steps."""
        from parlbm.simulation import Schedule

        self.run.sim.add_callback(Schedule.every_steps(self.every), lambda sim: self.maybe_rebalance(sim.step))
        return self

    # -- measurement ---------------------------------------------------------------------
    # the kind of each flag value: the transient conversion states count as interface
    _KIND_OF = np.array([f if f <= flags.PARTICLE else flags.INTERFACE for f in range(256)], np.int64)

    def _block_planes(self, axis):
        """Cells of each kind (the flags) in every interior plane of this block along `axis`:
        (width, 5) int64 (None without a fluid). One pass over the flags (a kernel, ~1 ms for
        600k cells), once per axis and step (a check reads them several times)."""
        fl = self.run.fluid
        if fl is None:
            return None
        from parlbm.kernels.boundary import plane_kind_counts

        key = (self.run.sim.step, int(axis))
        if self._planes_cache[0] != key:
            out = np.zeros((int(self.run.sub.shape[axis]), 5), np.int64)
            plane_kind_counts(fl.flag, self._KIND_OF, int(axis), out)
            self._planes_cache = (key, out)
        return self._planes_cache[1]

    def _positions(self):
        g = self.run.granular
        return g.store.x[:g.store.n] if g is not None else np.zeros((0, 3))

    def _counts(self):
        """This rank's cells of each kind and particles."""
        axes = [a for a in range(3) if self.run.grid.dims[a] > 1]
        planes = self._block_planes(axes[0] if axes else 2)  # the planes a check counts anyway
        c = np.zeros(len(KINDS))
        if planes is not None:
            c[:5] = planes.sum(axis=0)
        c[5] = len(self._positions())
        return c

    def _mark(self):
        run = self.run
        self._last = (run.sim.step, run.excluded_steps, run.compute_seconds, self._counts())

    def plane_counts(self, axis):
        """Cells of each kind and particles in every plane of cells along `axis` (whole
        domain; (planes, kinds)). Collective."""
        run = self.run
        n = run.grid.global_shape[axis]
        planes = self._block_planes(axis)
        local = np.zeros((n, len(KINDS)), np.int64)
        if planes is not None:
            lo = int(run.sub.start[axis])
            local[lo:lo + len(planes), :5] = planes
        local[:, 5] = B.item_plane_counts(self._positions(), 0.0, run.scene.domain.dx, axis, n)
        return B.global_plane_counts(run.comm, local)

    def plane_costs(self, axis):
        """Predicted seconds per step of every plane of cells along `axis` (whole domain).
        Collective."""
        return self.model.costs(self.plane_counts(axis))

    def ahead(self, axis, step, counts, steps_ahead):
        """The plane counts `steps_ahead` steps on, extrapolated linearly (at least 0) along
        their trend over as many steps back: from the counts of the newest check at least
        that long ago (the oldest kept, HORIZON checks, if none is). The flow moves the load
        on, so cuts made for the middle of the next interval stay balanced about twice as
        long as cuts for now; a trend over a span as long as the look-ahead does not carry
        one interval's swing (a surge hitting a wall) that far. `counts` are kept for the
        next checks. Local (the counts are the whole domain's)."""
        history = self._trend.setdefault(axis, [])
        then = [h for h in history if h[0] < step]
        history.append((step, counts))
        del history[:-(HORIZON + 1)]
        if not then or steps_ahead <= 0:
            return counts
        old = [h for h in then if h[0] <= step - steps_ahead]
        s0, c0 = old[-1] if old else then[0]
        rate = (counts - c0) / float(step - s0)
        return np.maximum(counts + rate * steps_ahead, 0.0)

    def _widths(self, cuts):
        """The block widths that set the kernels' layout (kernels.codegen.layout): along x and
        y, and along z without a z capacity (ProcessGrid.z_capacity)."""
        axes = (0, 1) if self.run.grid.z_capacity is not None else (0, 1, 2)
        return {(a, b - c) for a, cut in enumerate(cuts) if a in axes for c, b in zip(cut, cut[1:])}

    def worth(self, step, new, step_seconds, pred_old, pred_new):
        """(predicted seconds saved, predicted seconds spent) by re-splitting to `new` now.
        Saved: the slowest rank's work per step (`step_seconds`) times the predicted drop of
        max/mean, over the steps to the end of the run, at most HORIZON checks and at most the
        steps the last re-split's cuts lasted (the load keeps changing). Spent: the last
        re-split's seconds and those of its first steps, plus the compile of the kernels of
        block widths this run has not had yet (the last such compile, COMPILE_SECONDS before
        one was measured; a width whose kernels are in numba's disk cache costs less, which
        this does not know). Local (every rank has the same numbers)."""
        run = self.run
        # how long a re-split pays: the steps the last one's cuts lasted (the flow moves the
        # load on at about that pace), at most HORIZON checks
        lasted = step - self.history[-1]["step"] if self.history else HORIZON * self.every
        horizon = max(0, min(run.sim.stop_step - step, HORIZON * self.every, lasted))
        saved = step_seconds * max(0.0, 1.0 - pred_new / pred_old) * horizon
        last = self.history[-1] if self.history else {"seconds": 0.1}
        spent = last["seconds"] + last.get("first_step_seconds", 0.0)
        if run.fluid is not None and not self._widths(new) <= self._seen:
            spent += self.compile_seconds
        return saved, spent

    def within_budget(self, step, cost):
        """Whether the re-splits so far, their first steps and one more costing `cost` seconds
        stay within RESPLIT_BUDGET of the run's predicted wall time: the seconds since this
        balancer started (the largest over the ranks) plus the steps left at the pace of
        those. Collective."""
        t0, s0 = self._clock
        elapsed = self.run.comm.allreduce(_time.perf_counter() - t0, op=_max())
        done = max(step - s0, 1)
        total = elapsed + max(self.run.sim.stop_step - step, 0) * elapsed / done
        return self.seconds + self.first_step_seconds + cost <= RESPLIT_BUDGET * total

    def _cold_shape(self):
        """This rank's block shape ("nx x ny x nz") if its generated kernels are not in numba's
        disk cache yet (the next steps compile them), else None."""
        from parlbm.kernels.codegen import on_disk

        generated = [k for ph in self.run.phases for k in ph.kernels()[0]]
        if all(on_disk(k) for k in generated):
            return None
        return " x ".join(str(int(n)) for n in self.run.sub.shape)

    def _corrected(self, costs, axis, per_step):
        """The factor of each plane along `axis` that scales `costs`, slab by slab of the
        current cuts, so that each slab's predicted cost is its measured one (`per_step`:
        seconds per step of each rank): what the fitted weights miss (a kind of cell that costs
        more in one place than in another, cache effects) is then corrected by the measurement
        itself, by half (the square root of measured / predicted, kept within [1/4, 4])."""
        grid = self.run.grid
        p = grid.dims[axis]
        others = grid.size // p
        pred = B.block_costs(costs, grid.cuts[axis]) / others  # per rank of each slab, fixed time left out
        slab = np.array([grid.coords_of(r)[axis] for r in range(grid.size)])
        meas = np.array([per_step[slab == c].mean() for c in range(p)]) - self.model.overhead
        factor = np.ones(p)
        ok = pred > 0
        # half the correction (a geometric mean of model and measurement): one interval's
        # measurement is noisy, and the full correction made the cuts swing back and forth
        factor[ok] = np.sqrt(np.clip(np.maximum(meas[ok], 0.0) / pred[ok], 1 / 16, 16.0))
        planes = np.repeat(np.arange(p), np.diff(grid.cuts[axis]))
        return factor[planes]

    def min_width(self):
        """Planes every block keeps: the fluid's ghost layer and free-surface band, and the
        particles' ghost range (two bounding radii of the largest)."""
        run = self.run
        w = MIN_FLUID_WIDTH if run.fluid is not None else 1
        if run.granular is not None:
            w = max(w, math.ceil(run.granular.width / run.scene.domain.dx - 1e-9))
        return w

    # -- the check ---------------------------------------------------------------------------
    def maybe_rebalance(self, step):
        """Measure the last interval, fit the model, and re-split when the measured
        imbalance exceeds the threshold (or `force`) and the new cuts predict a gain.
        Returns the history entry of a re-split, or None. Collective."""
        run, comm = self.run, self.run.comm
        step0, excl0, comp0, counts0 = self._last
        steps = (step - step0) - (run.excluded_steps - excl0)
        seconds = run.compute_seconds - comp0
        counts = 0.5 * (counts0 + self._counts())
        gathered = comm.allgather((counts, seconds))
        C = np.array([g[0] for g in gathered])
        S = np.array([g[1] for g in gathered])
        self.checks += 1
        measured = B.imbalance(S)
        if self.history and "first_step_seconds" not in self.history[-1]:
            # the first steps on the new blocks load (or compile) their kernels
            first = comm.allreduce(run.first_step_seconds, op=_max())
            self.history[-1]["first_step_seconds"] = first
            self.first_step_seconds += first
            if self._pending_cold:  # the estimate of a compile for the next decisions
                self.compile_seconds = first
            if self.verbose:
                print(f"first {run.EXCLUDED_AFTER_RESPLIT} steps after the re-split at step "
                      f"{self.history[-1]['step']}: {first:.2f} s "
                      "(kernels of the new block shapes loaded or compiled)", flush=True)
        usable = steps > 0 and not self._warmup
        if usable:
            self.model.observe(C, steps, S)
            self.measured.append((steps, measured))
        self._warmup = False
        # the decision reads the last two intervals on these cuts: a rank that lost its core
        # for a while in one interval (this VM's neighbours) does not move the cuts alone
        S1, steps1 = S, steps
        if usable and self._previous is not None:
            S1, steps1 = S + self._previous[0], steps + self._previous[1]
            measured = B.imbalance(S1)
        self._previous = (S, steps) if usable else None
        self.model.fit()
        self._mark()
        self._record()
        # the plane counts of every check (the trend the cuts look ahead along)
        counts_now = {a: self.plane_counts(a) for a in range(3) if run.grid.dims[a] > 1}
        if not (self.force or measured > self.threshold):
            for a, c in counts_now.items():
                self.ahead(a, step, c, 0)
            return None
        old = run.grid.cuts
        new, pred_old, pred_new = list(old), 1.0, 1.0
        # cuts for the middle of the next interval: half as many steps as the last cuts
        # lasted (the first: since the start; at most HORIZON checks, not past the run's end)
        lasted = step - (self.history[-1]["step"] if self.history else 0)
        half = 0.5 * max(0, min(run.sim.stop_step - step, HORIZON * self.every, lasted))
        for a in range(3):
            p = run.grid.dims[a]
            if p == 1:
                continue
            now = self.model.costs(counts_now[a])
            costs = self.model.costs(self.ahead(a, step, counts_now[a], half))
            if usable:
                costs = costs * self._corrected(now, a, S1 / steps1)
            zcap = run.grid.z_capacity if a == 2 else None
            cut = B.new_cuts(costs, p, min(self.min_width(), run.grid.global_shape[a] // p), zcap)
            new[a] = cut
            over = self.model.overhead * (run.grid.size // p)  # per slab: its blocks' fixed time
            pred_old = max(pred_old, B.imbalance(B.block_costs(costs, old[a]) + over))
            pred_new = max(pred_new, B.imbalance(B.block_costs(costs, cut) + over))
        if self.propose is not None:
            got = self.propose(step, self)
            new = list(got) if got is not None else new
        new = tuple(tuple(int(v) for v in c) for c in new)
        if new == tuple(old) or not (self.force or pred_new < MIN_GAIN * pred_old):
            return None
        # the saving from the measured imbalance (the model's prediction of the current cuts
        # is diluted by its fixed time) to the predicted one
        gain, cost = self.worth(step, new, S1.max() / steps1 if usable else 0.0, max(measured, pred_old), pred_new)
        if not self.force and (gain <= cost or not self.within_budget(step, cost)):
            self.skipped += 1
            return None
        secs = run.resplit(new)
        self.seconds += secs
        self._previous = None
        self._planes_cache = (None, None)  # the old block's
        cold = comm.allgather(self._cold_shape())
        self._seen.update(self._widths(new))
        self._pending_cold = any(cold)
        self._mark()
        entry = {"step": int(step), "time": run.sim.time, "old_cuts": [list(c) for c in old],
                 "new_cuts": [list(c) for c in new], "measured_imbalance": measured,
                 "predicted_imbalance_before": pred_old, "predicted_imbalance_after": pred_new,
                 "seconds": secs, "model": self.model.describe()}
        self.history.append(entry)
        if self.verbose:
            axes = [a for a in range(3) if run.grid.dims[a] > 1]
            bounds = "; ".join(f"{'xyz'[a]} {list(old[a])} -> {list(new[a])}" for a in axes)
            print(f"re-split at step {step}: {bounds}; imbalance measured {measured:.3f}, predicted "
                  f"{pred_old:.3f} -> {pred_new:.3f}; {secs:.2f} s; cost model {self.model.describe()}",
                  flush=True)
            shapes = sorted({c for c in cold if c})
            if shapes:
                print(f"compiling the kernels of block {', '.join(shapes)} (first run of this block shape) ...",
                      flush=True)
        info = getattr(run, "_run_info", None)
        if info is not None and run.out_dir is not None:
            from parlbm import output

            info.setdefault("rebalance", []).append(entry)
            self._record()
            output.write_run_json(comm, run.out_dir, info)
        return entry

    def _record(self):
        """The totals in run.json's `load_balance` (written with the run's timings at its end)."""
        info = getattr(self.run, "_run_info", None)
        if info is not None:
            info["load_balance"] = {"every": self.every, "threshold": self.threshold, "checks": self.checks,
                                    "rebalance_count": len(self.history), "not_worth_it": self.skipped,
                                    "resplit_seconds": self.seconds,
                                    "first_step_seconds": self.first_step_seconds,
                                    "mean_imbalance": self.mean_imbalance(),
                                    "cost_model": self.model.describe(),
                                    "initial_cuts": self.initial_cuts,
                                    "cuts": [list(c) for c in self.run.grid.cuts]}

    def summary(self):
        """One line for the end of a run."""
        m = self.mean_imbalance()
        imb = f"time-averaged imbalance {m:.3f}" if m is not None else "no interval measured"
        return (f"load balance: {len(self.history)} re-split(s) in {self.checks} checks ({self.skipped} not worth "
                f"their cost), {self.seconds:.2f} s "
                f"moving and rebuilding, {self.first_step_seconds:.2f} s in the first steps after them; {imb}; "
                f"cost model {self.model.describe()}")

    def mean_imbalance(self):
        """Time-averaged measured imbalance over the checked intervals (weighted by steps)."""
        if not self.measured:
            return None
        w = np.array([m[0] for m in self.measured], float)
        return float((w * np.array([m[1] for m in self.measured])).sum() / w.sum())


def _max():
    from mpi4py import MPI

    return MPI.MAX
