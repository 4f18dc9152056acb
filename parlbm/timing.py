"""Where the time of a run goes: wall seconds per named step of the physics, summed over the
steps of the run on each rank, and the table a run prints and keeps in run.json at its end
(also what a load balancer's cost model reads).

`Laps` is cheap (one perf_counter per lap): `begin()` at the start of a step, then
`lap(name)` after each piece of work, which books the time since the previous lap.
"""
from __future__ import annotations

import time as _time


class Laps:
    """Seconds per named piece of work (this rank), booked lap by lap."""

    def __init__(self):
        self.seconds: dict[str, float] = {}
        self._t = 0.0

    def begin(self):
        self._t = _time.perf_counter()

    def lap(self, name: str):
        now = _time.perf_counter()
        self.seconds[name] = self.seconds.get(name, 0.0) + (now - self._t)
        self._t = now

    def skip(self):
        """Start the next lap here without booking the time since the previous one."""
        self._t = _time.perf_counter()


def phase_table(comm, seconds: dict[str, float]):
    """Rows (name, max over ranks, mean over ranks, share of the summed mean) of this run's
    per-step timers, in the order rank 0 met them; every rank's names are included. Collective."""
    names = []
    for part in comm.allgather(list(seconds)):
        for n in part:
            if n not in names:
                names.append(n)
    size = comm.Get_size()
    rows = []
    for n in names:
        v = float(seconds.get(n, 0.0))
        rows.append((n, comm.allreduce(v, op=_max()), comm.allreduce(v) / size))
    total = sum(r[2] for r in rows) or 1.0
    return [(n, mx, mean, mean / total) for n, mx, mean in rows]


def format_table(rows, steps: int) -> str:
    width = max([len(r[0]) for r in rows] + [len("step")])
    out = [f"{'where the time went':<{width}}  {'max s':>9}  {'mean s':>9}  {'ms/step':>8}  share"]
    for n, mx, mean, share in rows:
        out.append(f"{n:<{width}}  {mx:9.3f}  {mean:9.3f}  {1e3 * mean / max(steps, 1):8.3f}  {share:5.1%}")
    return "\n".join(out)


def _max():
    from mpi4py import MPI

    return MPI.MAX
