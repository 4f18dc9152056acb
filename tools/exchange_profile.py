"""Where a balanced 2-rank dam break waits: per-step timers of the exchanges of the bench's
case `balance_on` (parlbm.bench.time_balance), for docs/performance.md#load-balancer.

    NUMBA_NUM_THREADS=1 mpiexec -n 2 python tools/exchange_profile.py [n]

For each group of exchanges of the step (phases.TimeStep joins those that follow each
other), per rank and step in us: the time to start them (packing, posting), the time until
the other rank had started them too (waiting for its work), and the time from both started
to this rank's finish (the messages and unpacking); then the work of the ranks' long
stretch of the step (from the joined exchange at the end of the conversions to the first one
after the marks) as a difference between the two ranks, averaged over windows of 100 steps:
the load the flow moves between re-splits. Both ranks read the same clock (one machine).
Developer tool: it wraps TimeStep.advance, so the run is a little slower than the bench's.
"""
import sys
import time

import numpy as np
from mpi4py import MPI

from parlbm import bench, phases


def main():
    comm = MPI.COMM_WORLD
    if comm.Get_size() != 2:
        raise SystemExit("run on 2 ranks: mpiexec -n 2 python tools/exchange_profile.py")
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 128
    rows = []
    pc = time.perf_counter

    def advance(self):
        row, t = [], pc()
        for work, exchanges, _ in self._plan:
            if work is not None:
                work()
            if exchanges:
                t0 = pc()
                for h in exchanges:
                    h.start()
                t1 = pc()
                for h in exchanges:
                    h.finish()
                t2 = pc()
                self.exchange_seconds += t2 - t0
                row.append((t, t0, t1, t2))
                t = t2
        rows.append(row)

    phases.TimeStep.advance = advance
    res = bench.time_balance("balance_on", n, comm)  # parallel.balance: bench.balance_setting()
    both = comm.gather(np.array(rows))
    if comm.rank:
        return
    a0, a1 = both
    m = min(len(a0), len(a1))
    a0, a1 = a0[:m], a1[:m]
    print(f"balanced dam break n = {n}: {res['seconds']:.2f} s, {m} steps, {res['rebalance_count']} re-splits")
    print("group  rank  start  other later  after both started (median)   [us a step]")
    for g in range(a0.shape[1]):
        for r, (a, b) in enumerate(((a0, a1), (a1, a0))):
            start = a[:, g, 2] - a[:, g, 1]
            late = np.maximum(b[:, g, 2] - a[:, g, 2], 0.0)
            post = a[:, g, 3] - np.maximum(a[:, g, 2], b[:, g, 2])
            print(f"{g:5d} {r:5d} {1e6 * start.mean():6.1f} {1e6 * late.mean():12.1f} "
                  f"{1e6 * post.mean():12.1f} ({1e6 * np.median(post):.1f})")
    # the long stretch: from the last group's finish to the first group's start of the next step
    s0 = a0[1:, 0, 1] - a0[:-1, -1, 3]
    s1 = a1[1:, 0, 1] - a1[:-1, -1, 3]
    d = s0 - s1
    w = len(d) // 100 * 100
    win = d[:w].reshape(-1, 100).mean(axis=1)
    print(f"long stretch: rank 0 {1e6 * s0.mean():.0f} us, rank 1 {1e6 * s1.mean():.0f} us a step; "
          f"difference: mean |d| {1e6 * np.abs(d).mean():.0f} us, of 100-step means {1e6 * np.abs(win).mean():.0f} us")
    print("100-step means of the difference (us):", " ".join(f"{1e6 * v:.0f}" for v in win))


if __name__ == "__main__":
    main()
