"""`python -m parlbm study SCENE --vary KEY=V1,V2,... [...]`: speed against accuracy.

Runs SCENE once per value (or combination of values) of the varied keys, each run a
subprocess ``python -m parlbm run SCENE --out DIR/runs/<run> --set KEY=V ...`` (under
``mpiexec -n N`` with ``--ranks N``), one after the other, and records per run:

- ``wall_seconds``: the wall time of the subprocess, start-up and kernel compilation included;
- ``core_seconds``: user + system CPU time of the run's processes (every rank, every thread);
- ``step_seconds``: the wall time of the time stepping alone (series.csv's last
  ``wall_seconds``: start-up and the first step, which compiles a new block shape's kernels,
  left out);
- ``peak_memory_mb``: the largest resident set of one of its processes (one rank), in MB;
- ``metric``: a series.csv column reduced over the rows (``COLUMN:final`` (default), ``:max``,
  ``:min``, ``:mean`` or ``:at=T``, linear in time between rows), or a field of the last
  snapshot reduced over its liquid cells (``field:NAME[.x|.y|.z]:max|min|mean``; a vector
  field without a component is its magnitude).

Each run's error is estimated (``error_method`` says how, per row):

- ``--reference VALUE``: relative to the exact value;
- otherwise, where at least three runs differ only in ``domain.dx`` (and the keys varied
  with it under ``--zip``): Richardson extrapolation of the three finest with the observed
  order p, solved from (f1 - f2)/(f2 - f3) = (h1^p - h2^p)/(h2^p - h3^p) (any ratios of dx);
  the error is relative to the extrapolated value;
- otherwise relative to the finest run (smallest dx, then the most cell updates, then float64
  storage; the last one given on a tie), whose own error is 0 by definition.

``observed_order``: with a reference value, log(e_i / e_j) / log(h_i / h_j) between a run and
the next finer run of its line (the finest has none); with Richardson, p of the line.

Varied keys combine as their product, or, with ``--zip``, value by value (every list of the
same length: e.g. ``domain.dx`` and ``time.dt`` together for diffusive scaling).

A run that fails (a refused scene, unstable parameters, a blow-up, a time-out) is a row with
its status and reason (exit code and the last line of its error output). A study is
resumable: a run folder with its marker (``study-run.json``, written when the run ended) and,
for a run that succeeded, its series.csv is not run again, nor is a run the scene's own
verdicts failed (refused, unstable, blew up; ``--rerun-failed`` runs those again too); a crash,
a time-out or a killed run is run again. A run's folder name carries a hash of the scene file, the overrides and the rank
count, so a changed scene or setting makes a new run.

The cost of a run (Pareto front, recommendation) is its ``--cost`` column: core_seconds
(default), wall_seconds or step_seconds.

Writes ``DIR/study.csv``, ``DIR/study.png`` (error against the cost, the Pareto front
marked) and ``DIR/study.txt`` (the table printed on stdout, with the recommendation: the
cheapest run within the tolerance). Not collective: run it on one process.
"""
from __future__ import annotations

import csv
import hashlib
import itertools
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from parlbm.errors import UserError

MARKER = "study-run.json"
# failures that a second try would repeat (the scene's own verdicts): kept by a resumed study;
# a crash (exit code 1), a time-out or a killed run is tried again
FINAL_FAILURES = ("refused", "unstable", "blew up")
REDUCERS = ("final", "max", "min", "mean")
FIELD_REDUCERS = ("max", "min", "mean")
# exit codes of `parlbm run` (README, "Exit codes") and of a killed run
EXIT_MEANING = {1: "error", 2: "refused (scene or usage error)", 3: "refused (unstable parameters)",
                4: "blew up", 5: "checkpoint error", 130: "interrupted"}
# lines of a launcher's own report after a rank aborted: not the reason
NOISE = re.compile(r"MPI_Abort|^=+$|BAD TERMINATION|^\s*(PID|EXIT CODE|CLEANING UP|YOUR APPLICATION|RUNNING AT)"
                   r"|^\s*$|^\[proxy:|^Abort\(")


# --------------------------------------------------------------------------- parsing

def split_values(text: str) -> list[str]:
    """'0.1,[1, 2],"a,b"' -> ['0.1', '[1, 2]', '"a,b"']: commas outside brackets and quotes."""
    out, depth, quote, cur = [], 0, None, []
    for ch in text:
        if quote:
            cur.append(ch)
            if ch == quote:
                quote = None
            continue
        if ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append("".join(cur).strip())
            cur = []
            continue
        cur.append(ch)
    out.append("".join(cur).strip())
    return out


def parse_vary(item: str) -> tuple[str, list[str]]:
    """'domain.dx=0.002,0.001' -> ('domain.dx', ['0.002', '0.001']); each KEY=V is checked like
    a --set item (UserError otherwise)."""
    from parlbm.scene import parse_override

    if "=" not in item:
        raise UserError(f"study: --vary {item}: expected KEY=V1,V2,...")
    key, text = (s.strip() for s in item.split("=", 1))
    values = split_values(text)
    if not key or not values or any(v == "" for v in values):
        raise UserError(f"study: --vary {item}: expected KEY=V1,V2,... (a value is empty)")
    if len(set(values)) != len(values):
        raise UserError(f"study: --vary {item}: a value is given twice")
    for v in values:
        parse_override(f"{key}={v}")  # SceneError (exit 2) for a bad key path or TOML value
    return key, values


@dataclass(frozen=True)
class Metric:
    """What a run is measured by: a series.csv column with a reducer over its rows, or a field
    of the last snapshot with a reducer over the liquid cells."""

    text: str
    column: str | None = None
    reducer: str = "final"
    at: float | None = None
    field: str | None = None
    component: int | None = None  # 0, 1, 2; None: the magnitude of a vector field

    @classmethod
    def parse(cls, text: str) -> "Metric":
        t = text.strip()
        if t.startswith("field:"):
            parts = t[len("field:"):].split(":")
            if len(parts) > 2 or not parts[0]:
                raise UserError(f"study: --metric {text}: expected field:NAME[.x|.y|.z][:max|min|mean]")
            name, comp = parts[0], None
            m = re.fullmatch(r"(\w+)\.([xyz])", name)
            if m:
                name, comp = m.group(1), "xyz".index(m.group(2))
            red = parts[1] if len(parts) == 2 else "max"
            if red not in FIELD_REDUCERS or not re.fullmatch(r"\w+", name):
                raise UserError(f"study: --metric {text}: expected field:NAME[.x|.y|.z][:max|min|mean]")
            return cls(t, field=name, component=comp, reducer=red)
        col, _, red = t.partition(":")
        red = red or "final"
        if not col:
            raise UserError(f"study: --metric {text}: expected COLUMN[:final|max|min|mean|at=T]")
        if red.startswith("at="):
            try:
                at = float(red[3:])
            except ValueError:
                raise UserError(f"study: --metric {text}: at=T needs a time in seconds") from None
            return cls(t, column=col, reducer="at", at=at)
        if red not in REDUCERS:
            raise UserError(f"study: --metric {text}: reducer must be final, max, min, mean or at=T (s)")
        return cls(t, column=col, reducer=red)

    def measure(self, run_dir: Path) -> float:
        """The metric of a finished run (ValueError with the reason where it has none)."""
        return self._field(run_dir) if self.field else self._series(run_dir)

    def _series(self, run_dir: Path) -> float:
        path = run_dir / "series.csv"
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
        if not rows:
            raise ValueError("series.csv has no rows")
        if self.column not in rows[0]:
            raise KeyError(f"series.csv has no column {self.column!r} (columns: {', '.join(rows[0])})")

        def num(v):
            try:
                return float(v)
            except (TypeError, ValueError):
                return math.nan

        t = [num(r["time"]) for r in rows]
        v = [num(r[self.column]) for r in rows]
        if self.reducer == "final":
            return v[-1]
        if self.reducer == "max":
            return max(v)
        if self.reducer == "min":
            return min(v)
        if self.reducer == "mean":
            return sum(v) / len(v)
        T = self.at
        if not (t[0] - 1e-12 <= T <= t[-1] + 1e-12 * max(1.0, abs(t[-1]))):
            raise ValueError(f"at={T:g} s is outside the series ({t[0]:g} to {t[-1]:g} s)")
        for i in range(1, len(t)):
            if t[i] >= T:
                a = 0.0 if t[i] == t[i - 1] else (T - t[i - 1]) / (t[i] - t[i - 1])
                return v[i - 1] + a * (v[i] - v[i - 1])
        return v[-1]

    def _field(self, run_dir: Path) -> float:
        import h5py
        import numpy as np

        snaps = sorted((run_dir / "snapshots").glob("*.h5")) if (run_dir / "snapshots").is_dir() else []
        if not snaps:
            raise ValueError("no snapshot to measure the field in")
        with h5py.File(snaps[-1], "r") as f:
            if "fields" not in f or self.field not in f["fields"]:
                have = sorted(f["fields"]) if "fields" in f else []
                raise KeyError(f"the snapshots have no field {self.field!r} (fields: {', '.join(have)}; "
                               "set output.fields)")
            a = np.asarray(f["fields"][self.field][...], dtype=float)
            flag = np.asarray(f["fields"]["flag"][...]) if "flag" in f["fields"] else None
        if a.ndim == 4:
            a = a[..., self.component] if self.component is not None else np.sqrt((a * a).sum(axis=-1))
        elif self.component is not None:
            raise KeyError(f"field {self.field!r} is a scalar: no component .{'xyz'[self.component]}")
        if flag is not None:
            a = a[(flag == 1) | (flag == 2)]
        if a.size == 0:
            raise ValueError("no liquid cell in the last snapshot")
        return float({"max": np.max, "min": np.min, "mean": np.mean}[self.reducer](a))


def parse_tolerance(text: str) -> float:
    """'5%' -> 0.05, '0.05' -> 0.05 (a relative error)."""
    t = str(text).strip()
    try:
        v = float(t[:-1]) / 100.0 if t.endswith("%") else float(t)
    except ValueError:
        raise UserError(f"study: --tolerance {text}: expected a relative error such as 5% or 0.05") from None
    if not v > 0:
        raise UserError(f"study: --tolerance {text}: must be > 0")
    return v


# --------------------------------------------------------------------------- one run

@dataclass
class Case:
    """One run of the study: its settings (key -> value text, in --vary order)."""

    index: int
    settings: dict
    folder: Path
    record: dict = field(default_factory=dict)   # the marker's content once it ran
    metric: float = math.nan
    error: float = math.nan
    method: str = ""
    order: float = math.nan
    pareto: bool = False

    @property
    def ok(self) -> bool:
        return self.record.get("status") == "ok" and math.isfinite(self.metric)

    @property
    def label(self) -> str:
        return " ".join(f"{k}={v}" for k, v in self.settings.items())

    def lattice(self, key, default=math.nan):
        return self.record.get("lattice", {}).get(key, default)

    cost_key: str = "core_seconds"

    @property
    def cost(self) -> float:
        v = self.record.get(self.cost_key)
        return math.nan if v is None else float(v)


def _slug(settings: dict) -> str:
    s = "_".join(f"{k.split('.')[-1]}={v}" for k, v in settings.items())
    s = re.sub(r"[^A-Za-z0-9.=+-]+", "-", s).strip("-")
    return s[:80] or "run"


def _run_id(scene_bytes: bytes, overrides: list[str], ranks: int) -> str:
    h = hashlib.sha256(scene_bytes)
    h.update(json.dumps([overrides, ranks]).encode())
    return h.hexdigest()[:8]


def _mpiexec() -> str:
    local = Path(sys.executable).parent / "mpiexec"
    if local.exists():
        return str(local)
    found = shutil.which("mpiexec")
    if not found:
        raise UserError("study: --ranks > 1 needs mpiexec (not next to the Python executable nor on PATH)")
    return found


def _child_env(ranks: int) -> dict:
    """The environment of a run: ours, less what would tie it to a launcher we run under."""
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("PMI_", "PMIX_", "HYDRA_", "MPI_LOCAL", "OMPI_"))}
    env.setdefault("NUMBA_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // max(1, ranks))))
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _reason(code: int, stderr_text: str, timed_out: float | None) -> str:
    if timed_out is not None:
        return f"timed out after {timed_out:g} s (--timeout)"
    lines = [ln.strip() for ln in stderr_text.splitlines() if not NOISE.search(ln)]
    last = lines[-1] if lines else ""
    if code < 0:
        what = f"killed by signal {-code}"
    else:
        what = f"exit code {code}" + (f", {EXIT_MEANING[code]}" if code in EXIT_MEANING else "")
    return f"{what}: {last}" if last else what


def execute(cmd: list[str], folder: Path, env: dict, timeout: float | None) -> dict:
    """Run cmd with stdout/stderr into folder/{stdout,stderr}.log; return the record: exit
    code, wall seconds, core seconds (user + system of the process tree), peak memory of one
    process (MB) and, on a time-out, its limit. Kills the whole process group on a time-out or
    on Ctrl-C."""
    with open(folder / "stdout.log", "wb") as out, open(folder / "stderr.log", "wb") as err:
        t0 = time.perf_counter()
        p = subprocess.Popen(cmd, stdout=out, stderr=err, env=env, start_new_session=True)
        fired = []

        def kill():
            fired.append(True)
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass

        timer = threading.Timer(timeout, kill) if timeout else None
        if timer:
            timer.start()
        try:
            _, status, usage = os.wait4(p.pid, 0)
        except BaseException:
            kill()
            p.wait()
            raise
        finally:
            if timer:
                timer.cancel()
        wall = time.perf_counter() - t0
        p.returncode = os.waitstatus_to_exitcode(status)
    try:  # a rank left behind by a launcher that died: the group goes with it
        os.killpg(p.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    return {"exit_code": p.returncode, "wall_seconds": wall, "core_seconds": usage.ru_utime + usage.ru_stime,
            "peak_memory_mb": usage.ru_maxrss * 1024 / 1e6, "timed_out": timeout if fired else None}


# --------------------------------------------------------------------------- error estimates

def richardson(h: list[float], f: list[float]):
    """(p, f_extrapolated) from three runs at spacings h1 > h2 > h3 with values f1, f2, f3
    (f = f* + C h^p), or None where the differences do not shrink monotonically."""
    (h1, h2, h3), (f1, f2, f3) = h, f
    d12, d23 = f1 - f2, f2 - f3
    if d23 == 0 or d12 == 0 or d12 / d23 <= 1.0:
        return None
    r = d12 / d23
    a, b = h1 / h3, h2 / h3

    def g(p):
        return (a**p - b**p) / (b**p - 1.0)

    lo, hi = 1e-3, 12.0
    if not g(lo) <= r <= g(hi):
        return None
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if g(mid) < r:
            lo = mid
        else:
            hi = mid
    p = 0.5 * (lo + hi)
    return p, f3 - d23 / (b**p - 1.0)


def _rel(x, ref):
    return abs(x - ref) / abs(ref) if ref != 0 else abs(x - ref)


def _finest_key(c: Case):
    return (-c.lattice("dx"), c.lattice("cells", 0) * c.lattice("steps", 0),
            1 if c.lattice("precision") == "float64" else 0, c.index)


def estimate_errors(cases: list[Case], dx_keys: set, reference: float | None):
    """Fill error, method and order of the cases that have a metric. dx_keys: the keys that
    vary with domain.dx (a line of runs along dx holds the other keys fixed)."""
    good = [c for c in cases if c.ok]
    if not good:
        return
    lines: dict = {}
    for c in good:
        lines.setdefault(tuple((k, v) for k, v in c.settings.items() if k not in dx_keys), []).append(c)
    if reference is not None:
        for c in good:
            c.error, c.method = _rel(c.metric, reference), f"reference value {reference:g}"
        for line in lines.values():
            line.sort(key=lambda c: -c.lattice("dx"))
            for a, b in zip(line, line[1:]):
                if a.lattice("dx") > b.lattice("dx") and a.error > 0 and b.error > 0:
                    a.order = math.log(a.error / b.error) / math.log(a.lattice("dx") / b.lattice("dx"))
        return
    finest = max(good, key=_finest_key)
    for line in lines.values():
        by_dx = {}
        for c in sorted(line, key=_finest_key):  # the finest of equal dx last: it stays
            by_dx[c.lattice("dx")] = c
        chain = sorted(by_dx.values(), key=lambda c: -c.lattice("dx"))
        fit = richardson([c.lattice("dx") for c in chain[-3:]], [c.metric for c in chain[-3:]]) \
            if len(chain) >= 3 else None
        for c in line:
            if fit is not None:
                p, fstar = fit
                c.error, c.order = _rel(c.metric, fstar), p
                c.method = f"richardson (p = {p:.3g}, extrapolated {fstar:.6g})"
            else:
                c.error = _rel(c.metric, finest.metric)
                c.method = f"against the finest run #{finest.index}"


def mark_pareto(cases: list[Case]):
    pts = [c for c in cases if c.ok and math.isfinite(c.error) and math.isfinite(c.cost)]
    for c in pts:
        c.pareto = not any((o.cost <= c.cost and o.error <= c.error) and (o.cost < c.cost or o.error < c.error)
                           for o in pts if o is not c)


def recommend(cases: list[Case], tol: float):
    """(the cheapest case within tol or None, the most accurate case or None)."""
    pts = [c for c in cases if c.ok and math.isfinite(c.error)]
    within = [c for c in pts if c.error <= tol]
    best = min(within, key=lambda c: (c.cost, c.error)) if within else None
    most = min(pts, key=lambda c: (c.error, c.cost)) if pts else None
    return best, most


# --------------------------------------------------------------------------- output

def _g(x, fmt=".4g"):
    return "" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)


def write_csv(path: Path, cases: list[Case], keys: list[str], best):
    cols = ["run", "key", "value", *keys, "status", "reason", "exit_code", "wall_seconds", "core_seconds",
            "step_seconds", "peak_memory_mb", "dx", "steps", "cells", "metric", "error_estimate", "error_method", "observed_order",
            "pareto", "recommended", "dir"]
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for c in cases:
            r = c.record
            w.writerow([c.index, ";".join(keys), ";".join(c.settings[k] for k in keys),
                        *(c.settings[k] for k in keys), r.get("status", ""), r.get("reason", ""),
                        r.get("exit_code", ""), _g(r.get("wall_seconds"), ".6g"), _g(r.get("core_seconds"), ".6g"),
                        _g(r.get("step_seconds"), ".6g"), _g(r.get("peak_memory_mb"), ".6g"), _g(c.lattice("dx"), ".6g"),
                        _g(c.lattice("steps", None), "d"), _g(c.lattice("cells", None), "d"),
                        _g(c.metric, ".10g"), _g(c.error, ".6g"), c.method, _g(c.order, ".4g"),
                        int(c.pareto), int(c is best), str(c.folder)])


def table(cases: list[Case], keys: list[str], metric: Metric, tol: float, best, most) -> str:
    head = ["#", *keys, "status", "wall s", "core s", "step s", "MB", "steps", "metric", "error", "order", ""]
    rows = []
    for c in cases:
        r = c.record
        status = r.get("status", "?") if r.get("status") == "ok" else r.get("status", "?")
        flags = ("P" if c.pareto else "") + (" <- recommended" if c is best else "")
        rows.append([str(c.index), *(c.settings[k] for k in keys), status, _g(r.get("wall_seconds"), ".3g"),
                     _g(r.get("core_seconds"), ".3g"), _g(r.get("step_seconds"), ".3g"), _g(r.get("peak_memory_mb"), ".0f"),
                     _g(c.lattice("steps", None), "d"), _g(c.metric, ".6g"),
                     (f"{100 * c.error:.3g}%" if math.isfinite(c.error) else ""), _g(c.order, ".3g"), flags])
    width = [max(len(x) for x in col) for col in zip(head, *rows)]
    fmt = "  ".join(f"{{:<{w}}}" for w in width)
    lines = [fmt.format(*head).rstrip(), fmt.format(*("-" * w for w in width)).rstrip()]
    lines += [fmt.format(*r).rstrip() for r in rows]
    lines.append("")
    cost = cases[0].cost_key if cases else "core_seconds"
    lines.append(f"metric: {metric.text}; error: relative; P: on the Pareto front (error against {cost}); "
                 "step s: time stepping (start-up and the first step's kernel compilation left out)")
    methods = list(dict.fromkeys(c.method for c in cases if c.method))
    for m in methods:
        runs = ", ".join(f"#{c.index}" for c in cases if c.method == m)
        note = " (its own error is 0 by definition)" if m.startswith("against the finest") else ""
        lines.append(f"error of {runs}: {m}{note}")
    for c in cases:
        if c.record.get("status") not in ("ok", None):
            lines.append(f"run #{c.index} ({c.label}): {c.record.get('reason', '')}")
        elif c.record.get("status") == "ok" and not math.isfinite(c.metric):
            lines.append(f"run #{c.index} ({c.label}): no metric: {c.record.get('metric_error', 'not a number')}")
    if best is not None:
        finest = max((c for c in cases if c.ok), key=_finest_key)
        gain = (f"; {finest.cost / best.cost:.3g}x cheaper than the finest run #{finest.index}"
                if best is not finest and best.cost > 0 else "")
        lines.append(f"recommended: {best.label} (run #{best.index}): error {100 * best.error:.3g}% within "
                     f"{100 * tol:.3g}%, {best.cost:.3g} {best.cost_key}{gain}")
    elif most is not None:
        lines.append(f"no run is within the tolerance {100 * tol:.3g}%: the most accurate is {most.label} "
                     f"(run #{most.index}, error {100 * most.error:.3g}%); refine further")
    else:
        lines.append("no run gave the metric: nothing to recommend")
    return "\n".join(lines)


def plot(path: Path, cases: list[Case], metric: Metric, tol: float, best, title: str):
    try:
        import matplotlib
    except ImportError:
        return None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = [c for c in cases if c.ok and math.isfinite(c.error) and math.isfinite(c.cost)]
    fig, ax = plt.subplots(figsize=(7.0, 4.8))
    if pts:
        positive = [c.error for c in pts if c.error > 0]
        floor = min(positive) / 10 if positive else tol / 100
        ys = {c.index: (c.error if c.error > 0 else floor) for c in pts}
        ax.scatter([c.cost for c in pts], [ys[c.index] for c in pts], c="tab:blue", zorder=3, label="runs")
        front = sorted((c for c in pts if c.pareto), key=lambda c: c.cost)
        ax.plot([c.cost for c in front], [ys[c.index] for c in front], "o--", color="tab:orange", mfc="none", ms=12,
                zorder=2, label="Pareto front")
        for c in pts:
            ax.annotate(f"#{c.index} {c.label}" + (" (reference)" if c.error == 0 else ""),
                        (c.cost, ys[c.index]), textcoords="offset points", xytext=(5, 4), fontsize=7)
        if best is not None:
            ax.scatter([best.cost], [ys[best.index]], marker="*", s=220, c="tab:green", zorder=4,
                       label="recommended")
        ax.axhline(tol, color="tab:red", lw=1, ls=":", label=f"tolerance {100 * tol:.3g}%")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.margins(x=0.25, y=0.15)
    failed = [c for c in cases if not c.ok]
    if failed:
        ax.text(0.01, 0.01, "failed: " + ", ".join(f"#{c.index}" for c in failed), transform=ax.transAxes,
                fontsize=7, color="tab:red", va="bottom")
    ax.set_xlabel(f"{cases[0].cost_key if cases else 'core_seconds'} per run")
    ax.set_ylabel(f"relative error of {metric.text}")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3, which="both")
    if pts:
        ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------- the study

def _in_mpi_job() -> bool:
    for k in ("PMI_SIZE", "OMPI_COMM_WORLD_SIZE", "PMIX_SIZE"):
        v = os.environ.get(k, "")
        if v.isdigit() and int(v) > 1:
            return True
    return False


def main_study(args) -> int:
    if _in_mpi_job():
        raise UserError("study: run it on one process (it starts the runs itself; --ranks N runs each under mpiexec)")
    scene_path = Path(args.scene)
    try:
        scene_bytes = scene_path.read_bytes()
    except OSError as exc:
        raise UserError(f"study: cannot read {scene_path}: {exc.strerror}") from None
    if not args.vary:
        raise UserError("study: give at least one --vary KEY=V1,V2,...")
    varies = [parse_vary(v) for v in args.vary]
    keys = [k for k, _ in varies]
    if len(set(keys)) != len(keys):
        raise UserError("study: a key is given to --vary twice")
    fixed = list(args.set or [])
    from parlbm.scene import load_scene, parse_override

    for s in fixed:
        parse_override(s)
    fixed_keys = {s.split("=", 1)[0].strip() for s in fixed}
    if fixed_keys & set(keys):
        raise UserError(f"study: {', '.join(sorted(fixed_keys & set(keys)))} is both varied and --set")
    metric = Metric.parse(args.metric)
    tol = parse_tolerance(args.tolerance)
    ranks = int(args.ranks)
    if ranks < 1:
        raise UserError(f"study: --ranks {ranks}: must be >= 1")
    if args.timeout is not None and not args.timeout > 0:
        raise UserError(f"study: --timeout {args.timeout:g}: must be > 0")
    if args.zip:
        n = {len(v) for _, v in varies}
        if len(n) != 1:
            raise UserError("study: --zip needs the same number of values for every --vary ("
                            + ", ".join(f"{k}: {len(v)}" for k, v in varies) + ")")
        combos = list(zip(*(v for _, v in varies)))
    else:
        combos = list(itertools.product(*(v for _, v in varies)))
    base = load_scene(scene_path, fixed)  # a bad scene or --set is refused before any run
    out = Path(args.out) if args.out else Path("runs") / f"study-{base.name}"
    try:
        (out / "runs").mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"study: cannot create {out}: {exc.strerror}") from None
    dx_keys = {"domain.dx"} | (set(keys) if args.zip and "domain.dx" in keys else set())

    cases = []
    for i, combo in enumerate(combos):
        settings = dict(zip(keys, combo))
        overrides = fixed + [f"{k}={v}" for k, v in settings.items()]
        folder = out / "runs" / f"{_slug(settings)}-{_run_id(scene_bytes, overrides, ranks)}"
        cases.append(Case(i, settings, folder, record={"overrides": overrides}, cost_key=args.cost))

    cmd0 = [sys.executable, "-m", "parlbm", "run", str(scene_path.resolve()), "--quiet"]
    if ranks > 1:
        cmd0 = [_mpiexec(), "-n", str(ranks), *cmd0]
    env = _child_env(ranks)
    print(f"parlbm study {base.name}: {len(cases)} run(s) of {scene_path} on {ranks} rank(s) "
          f"(NUMBA_NUM_THREADS={env['NUMBA_NUM_THREADS']}); output in {out}", flush=True)
    ran = 0
    for c in cases:
        marker = c.folder / MARKER
        if marker.exists():
            rec = json.loads(marker.read_text())
            done = rec.get("status") == "ok" and (c.folder / "series.csv").exists()
            if done or (rec.get("status") in FINAL_FAILURES and not args.rerun_failed):
                c.record = rec
                print(f"[{c.index + 1}/{len(cases)}] {c.label}: done before ({rec.get('status')}), not run again",
                      flush=True)
                _measure(c, metric)
                if c.record.get("metric_missing"):
                    raise UserError(f"study: --metric {metric.text}: {c.record['metric_error']}")
                continue
        if c.folder.exists():
            shutil.rmtree(c.folder)  # an unfinished run (no marker): start it again
        c.folder.mkdir(parents=True)
        print(f"[{c.index + 1}/{len(cases)}] {c.label}: running ...", flush=True)
        cmd = cmd0 + ["--out", str(c.folder)] + [a for s in c.record["overrides"] for a in ("--set", s)]
        rec = execute(cmd, c.folder, env, args.timeout)
        ran += 1
        err_text = (c.folder / "stderr.log").read_text(errors="replace")
        ok = rec["exit_code"] == 0 and (c.folder / "series.csv").exists()
        rec["status"] = "ok" if ok else ("timeout" if rec["timed_out"] else
                                        {2: "refused", 3: "unstable", 4: "blew up"}.get(rec["exit_code"], "failed"))
        rec["reason"] = "" if ok else _reason(rec["exit_code"], err_text, rec["timed_out"])
        if rec["exit_code"] == 0 and not ok:
            rec["reason"] = "exit code 0 but no series.csv"
        rec["overrides"], rec["command"] = c.record["overrides"], cmd
        try:
            rec["lattice"] = json.loads((c.folder / "run.json").read_text()).get("lattice", {})
        except (OSError, ValueError):
            rec["lattice"] = {}
        rec["step_seconds"] = _step_seconds(c.folder) if ok else None
        c.record = rec
        (c.folder / MARKER).write_text(json.dumps(rec, indent=1))
        _measure(c, metric)
        print(f"    {rec['status']}: {rec['wall_seconds']:.3g} s wall, {rec['core_seconds']:.3g} core-s, "
              f"{rec['peak_memory_mb']:.0f} MB, {metric.text} = {_g(c.metric, '.6g') or '-'}"
              + (f"; {rec['reason']}" if rec["reason"] else ""), flush=True)
        if c.record.get("metric_missing"):
            raise UserError(f"study: --metric {metric.text}: {c.record['metric_error']}")

    estimate_errors(cases, dx_keys, args.reference)
    mark_pareto(cases)
    best, most = recommend(cases, tol)
    write_csv(out / "study.csv", cases, keys, best)
    title = f"{base.name}: {metric.text} against cost ({ranks} rank(s))"
    png = plot(out / "study.png", cases, metric, tol, best, title)
    text = table(cases, keys, metric, tol, best, most)
    (out / "study.txt").write_text(text + "\n")
    print(text)
    print(f"{ran} run(s) made, {len(cases) - ran} reused; wrote {out / 'study.csv'}"
          + (f", {png}" if png else " (no PNG: matplotlib is not installed)") + f", {out / 'study.txt'}", flush=True)
    return 0


def _step_seconds(folder: Path):
    """Wall seconds of the time stepping (series.csv's last wall_seconds: start-up and the
    first step, which compiles the kernels of a new block shape, left out), or None."""
    try:
        return float(Metric("wall_seconds", column="wall_seconds").measure(folder))
    except (OSError, KeyError, ValueError):
        return None


def _measure(c: Case, metric: Metric):
    if c.record.get("status") != "ok":
        return
    try:
        c.metric = metric.measure(c.folder)
        c.record.pop("metric_error", None)
        if not math.isfinite(c.metric):
            c.record["metric_error"] = f"{metric.text} is {c.metric}"
    except KeyError as exc:
        c.record["metric_error"], c.record["metric_missing"] = exc.args[0], True
    except (ValueError, OSError) as exc:
        c.record["metric_error"] = str(exc)
