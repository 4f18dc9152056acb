"""The clock: steps, simulated time, schedules and callbacks, stability check, progress.

Schedules fire after a step when due: every N steps, every T simulated seconds, or every W
wall seconds (rank 0 decides, so all ranks agree). Callbacks receive the Simulation.
"""
from __future__ import annotations

import math
import sys
import time as _time


class Schedule:
    """When a callback runs. Use the constructors every_steps / every_time / every_wall."""

    def __init__(self, kind: str, interval: float):
        if not interval > 0:
            raise ValueError(f"schedule interval must be > 0, got {interval}")
        self.kind, self.interval = kind, interval
        self._last = 0.0

    @classmethod
    def every_steps(cls, n: int):
        return cls("steps", int(n))

    @classmethod
    def every_time(cls, seconds: float):
        return cls("time", float(seconds))

    @classmethod
    def every_wall(cls, seconds: float):
        return cls("wall", float(seconds))

    def reset(self, sim):
        self._last = {"steps": sim.step, "time": sim.time, "wall": _time.perf_counter()}[self.kind]

    def due(self, sim) -> bool:
        if self.kind == "steps":
            return sim.step % self.interval == 0
        if self.kind == "time":
            # Fires at the first step at or past each multiple of the interval.
            k = math.floor(sim.time / self.interval + 1e-9)
            if k * self.interval > self._last + 1e-12 * self.interval:
                self._last = k * self.interval
                return True
            return False
        now = _time.perf_counter()
        if now - self._last >= self.interval:
            self._last = now
            return True
        return False


class Simulation:
    """Owns the clock. `advance()` performs one step of all the physics (a callable).

    Collective: run() must be called on every rank; wall-clock schedules are decided on
    rank 0 and broadcast so every rank runs the same callbacks.
    """

    def __init__(self, comm, dt: float, advance, stop_step: int, step: int = 0, cells: int = 0,
                 progress: bool = True, progress_every: float = 10.0, unit: str = "MLUPS", before_first=None):
        self.comm, self.dt, self.advance = comm, dt, advance
        self.stop_step, self.step = stop_step, step
        # work per step for the rate on the progress line (a number, or a callable that rank 0
        # can call alone): active cells (unit "MLUPS") or particles ("particle-steps/s")
        self.cells = cells
        self.unit = unit
        self.callbacks: list[tuple[Schedule, object]] = []
        self.progress = progress and comm.Get_rank() == 0
        self.progress_every = progress_every  # wall seconds between progress lines, at most
        self.progress_fraction = 0.05  # and a line at least every 5% of the steps of this run
        # called on rank 0 before the first step when it prints progress; returns a callable
        # run after the first step (the kernels' compile message and its time), or None
        self.before_first = before_first
        self.wall_start = None
        self.callback_seconds = 0.0  # wall seconds in the callbacks (output, diagnostics, checkpoints)

    @property
    def time(self) -> float:
        return self.step * self.dt

    def add_callback(self, schedule: Schedule, fn):
        self.callbacks.append((schedule, fn))

    def _due(self) -> list:
        flags = [s.due(self) for s, _ in self.callbacks]
        if any(s.kind == "wall" for s, _ in self.callbacks) and self.comm.Get_size() > 1:
            flags = self.comm.bcast(flags, root=0)
        return [fn for (s, fn), f in zip(self.callbacks, flags) if f]

    def run(self):
        """Step until stop_step, running due callbacks after each step. Collective.

        Rank 0 prints a progress line after the first step, then at least every
        `progress_every` wall seconds and every 5% of the steps, and at the last step. The rate
        and the ETA leave the first step out (it compiles the kernels on a first run)."""
        for s, _ in self.callbacks:
            s.reset(self)
        self.wall_start = t0 = _time.perf_counter()
        start_step = self.step
        every = max(1, math.ceil(self.progress_fraction * (self.stop_step - start_step)))
        after_first = self.before_first() if (self.progress and self.before_first) else None
        last_print, t1 = t0, None
        while self.step < self.stop_step:
            self.advance()
            self.step += 1
            tc = _time.perf_counter()
            for fn in self._due():
                fn(self)
            self.callback_seconds += _time.perf_counter() - tc
            if self.progress:
                now = _time.perf_counter()
                done = self.step - start_step
                if t1 is None:
                    t1 = now
                    if after_first is not None:
                        after_first(now - t0)
                if (done == 1 or now - last_print >= self.progress_every or done % every == 0
                        or self.step == self.stop_step):
                    last_print = now
                    self._print_progress(done, now, t0, t1)
        return self

    def _print_progress(self, done, now, t0, t1):
        # the rate of the steps after the first (which may have compiled the kernels)
        n, dt = (done - 1, now - t1) if done > 1 else (done, now - t0)
        rate = n / dt if dt > 0 else 0.0
        work = self.cells() if callable(self.cells) else self.cells
        if self.unit == "MLUPS":
            speed = f"{rate * work / 1e6:.3g} MLUPS"
        else:
            speed = f"{rate * work:.3g} {self.unit}"
        eta = (self.stop_step - self.step) / rate if rate > 0 and done > 1 else float("inf")
        if self.step == self.stop_step:
            eta = 0.0
        print(f"step {self.step}/{self.stop_step}  t = {self.time:.4g} s  {speed}  ETA {_fmt_eta(eta)}",
              file=sys.stdout, flush=True)


def _fmt_eta(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"
