"""`python -m parlbm report DIR`: PNG plots and summary.md of a run (DIR/report/). Serial, read only
(except DIR/report/).

Works on a finished run and on one stopped at a checkpoint (what series.csv and the snapshots
hold so far). Plots, each left out with a line in summary.md when the run cannot have it:

* ``obstacle_forces.png``: force_x/_y/_z and |F| on each named obstacle against time;
* ``front.png``: front position (series column front_position_x) and front speed against time
  (a local least-squares slope over FRONT_WINDOW rows); a dry granular run uses the largest
  x + radius of its grains in each snapshot instead;
* ``flow_depth.png``: liquid column height (sum of fill times dx over z, averaged over the
  obstacle's width) in the column of cells just upstream (-x) of each obstacle, per snapshot;
* ``side_view.png``: fill averaged over y, with the grains as circles, at the first, middle and
  last snapshot.

Numbers in summary.md come straight from series.csv (and the last snapshot for grains retained);
tests/test_report.py checks them against it.
"""
from __future__ import annotations

import csv
import json
import math
import re
from pathlib import Path

import numpy as np

from parlbm.errors import UserError
from parlbm.plot import FIELD_UNITS, _matplotlib

_SNAP = re.compile(r"^(\d{8,})\.h5$")
_FORCE = re.compile(r"^obstacle\.(.+)\.force_([xyz])$")
STATIC_FRACTION = 0.10  # "static" force: mean over the last 10% of the rows (at least one row)
FRONT_WINDOW = 5        # rows in the local linear fit of the front speed


# --------------------------------------------------------------------------- reading

def read_series(run_dir):
    """(header, {column: float array}) of DIR/series.csv; empty or bad cells are NaN."""
    path = Path(run_dir) / "series.csv"
    if not path.exists():
        return [], {}
    with open(path, newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        rows = list(reader)
        header = list(reader.fieldnames or [])

    def num(v):
        try:
            return float(v)
        except (TypeError, ValueError):
            return math.nan

    return header, {c: np.array([num(r.get(c)) for r in rows], dtype=float) for c in header}


def snapshots(run_dir):
    """[(step, path)] of DIR/snapshots/*.h5, oldest first."""
    d = Path(run_dir) / "snapshots"
    if not d.is_dir():
        return []
    return sorted((int(m.group(1)), p) for p in d.glob("*.h5") if (m := _SNAP.match(p.name)))


def obstacle_names(header):
    """Named obstacles with force columns, in series.csv order."""
    names = []
    for c in header:
        m = _FORCE.match(c)
        if m and m.group(1) not in names:
            names.append(m.group(1))
    return names


def obstacle_box(obst):
    """(lo, hi) bounding box (m) of a scene obstacle table (box, sphere or cylinder), or None."""
    shape = obst.get("shape")
    try:
        if shape == "box":
            return np.asarray(obst["min"], float), np.asarray(obst["max"], float)
        if shape == "sphere":
            c, r = np.asarray(obst["center"], float), float(obst["radius"])
            return c - r, c + r
        if shape == "cylinder":
            b, r, h = np.asarray(obst["base"], float), float(obst["radius"]), float(obst["height"])
            a = "xyz".index(obst.get("axis", "z"))
            lo, hi = b - r, b + r
            lo[a], hi[a] = min(b[a], b[a] + h), max(b[a], b[a] + h)
            return lo, hi
    except (KeyError, TypeError, ValueError):
        return None
    return None


def static_rows(n):
    """Number of rows in the "static" mean: the last 10% of n rows, at least one."""
    return max(1, int(math.ceil(STATIC_FRACTION * n)))


def peak(values):
    """(index, value) of the largest magnitude among the finite values (signed), or (None, nan)."""
    v = np.asarray(values, float)
    ok = np.isfinite(v)
    if not ok.any():
        return None, math.nan
    i = int(np.argmax(np.where(ok, np.abs(v), -1.0)))
    return i, float(v[i])


def static(values):
    """Mean of the last 10% of the rows (finite values only)."""
    v = np.asarray(values, float)
    tail = v[-static_rows(len(v)):] if len(v) else v
    tail = tail[np.isfinite(tail)]
    return float(tail.mean()) if tail.size else math.nan


def front_speed(t, x, window=FRONT_WINDOW):
    """Front speed (m/s): slope of a least-squares line through `window` rows centred on each
    row (fewer at the ends). NaN where fewer than two finite points."""
    t, x = np.asarray(t, float), np.asarray(x, float)
    n, h = len(t), window // 2
    out = np.full(n, math.nan)
    for i in range(n):
        s = slice(max(0, i - h), min(n, i + h + 1))
        tt, xx = t[s], x[s]
        ok = np.isfinite(tt) & np.isfinite(xx)
        if ok.sum() >= 2 and np.ptp(tt[ok]) > 0:
            out[i] = np.polyfit(tt[ok], xx[ok], 1)[0]
    return out


def wall_intervals(wall):
    """Wall seconds of each row's interval. wall_seconds restarts at 0 after a restart: an
    interval that goes backwards counts from 0."""
    w = np.nan_to_num(np.asarray(wall, float))
    d = np.diff(w, prepend=0.0)
    return np.where(d < 0, w, d)


def mean_mlups(wall, mlups):
    """Wall-time-weighted mean of mlups (= cell updates / wall seconds of the stepping rows)."""
    dw, m = wall_intervals(wall), np.asarray(mlups, float)
    ok = np.isfinite(m) & (dw > 0)
    return float((m[ok] * dw[ok]).sum() / dw[ok].sum()) if ok.any() else math.nan


class Snap:
    """Metadata of one snapshot file."""

    def __init__(self, step, path):
        import h5py

        self.step, self.path = step, path
        with h5py.File(path, "r") as f:
            self.time = float(f.attrs["time"])
            self.dx = float(f.attrs["dx"])
            self.origin = np.asarray(f.attrs["origin"], float)
            self.fields = sorted(f["fields"]) if "fields" in f else []
            self.shape = tuple(f["fields"]["fill"].shape) if "fill" in self.fields else None
            self.has_particles = "particles" in f and "position" in f["particles"]

    def particles(self):
        """(position (n, 3), radius (n,)) of the grains, or None."""
        import h5py

        if not self.has_particles:
            return None
        with h5py.File(self.path, "r") as f:
            g = f["particles"]
            pos = np.asarray(g["position"][...], float).reshape(-1, 3)
            rad = np.asarray(g["radius"][...], float) if "radius" in g else np.zeros(len(pos))
        return pos, rad

    def fill_yavg(self):
        """fill averaged over y, shape (nx, nz), read in x slabs."""
        import h5py

        with h5py.File(self.path, "r") as f:
            d = f["fields"]["fill"]
            nx = d.shape[0]
            out = np.empty((nx, d.shape[2]))
            step = max(1, int(32e6 // max(1, d.shape[1] * d.shape[2] * 8)))
            for i in range(0, nx, step):
                out[i:i + step] = np.asarray(d[i:i + step], float).mean(axis=1)
        return out

    def column_depth(self, lo, hi):
        """Liquid column height (m) just upstream of the box [lo, hi]: sum over z of fill * dx in
        the cells whose centres lie in the x cell before lo[0], averaged over the y cells within
        [lo[1], hi[1]]. None when that column is outside the snapshot."""
        import h5py

        if self.shape is None:
            return None
        nx, ny, _ = self.shape
        i = int(math.floor((lo[0] - 0.5 * self.dx - self.origin[0]) / self.dx))
        yc = self.origin[1] + (np.arange(ny) + 0.5) * self.dx
        js = np.nonzero((yc >= lo[1]) & (yc <= hi[1]))[0]
        if not 0 <= i < nx:
            return None
        if js.size == 0:  # an obstacle thinner than a cell: the nearest column
            js = np.array([int(np.clip(np.argmin(np.abs(yc - 0.5 * (lo[1] + hi[1]))), 0, ny - 1))])
        with h5py.File(self.path, "r") as f:
            col = np.asarray(f["fields"]["fill"][i, js[0]:js[-1] + 1, :], float)
        return float(col.sum(axis=1).mean() * self.dx)


# --------------------------------------------------------------------------- the report

def _fmt(v, unit=""):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    s = f"{v:.6g}"
    return f"{s} {unit}".strip()


def make_report(run_dir, out_dir=None):
    """Write DIR/report/ (or out_dir): the PNGs the run can have and summary.md. Returns
    {"dir": path, "plots": [names], "omitted": {plot: reason}, "numbers": {...}}."""
    d = Path(run_dir)
    if not d.is_dir():
        raise UserError(f"report: {run_dir} is not a directory")
    header, cols = read_series(d)
    snaps_all = snapshots(d)
    if not header and not snaps_all:
        raise UserError(f"report: {run_dir} has neither series.csv nor snapshots (not a run directory?)")
    info = {}
    if (d / "run.json").exists():
        try:
            info = json.loads((d / "run.json").read_text())
        except ValueError:
            info = {}
    scene = info.get("scene", {}) or {}
    out = Path(out_dir) if out_dir is not None else d / "report"
    out.mkdir(parents=True, exist_ok=True)
    plt = _matplotlib()
    plots, omitted, numbers = [], {}, {}
    lines = [f"# Report of {d.resolve().name}", ""]
    lines.append(f"scene: {scene.get('name', '?')}; run directory `{d}`")
    t = cols.get("time", np.array([]))
    nrows = len(t)
    if nrows:
        lines.append(f"series.csv: {nrows} rows, t = {_fmt(float(t[0]), 's')} to {_fmt(float(t[-1]), 's')}"
                     f" (step {int(cols['step'][-1]) if 'step' in cols and np.isfinite(cols['step'][-1]) else '?'})")
    else:
        lines.append("series.csv: missing or empty")
    snaps = []
    for step, p in snaps_all:
        try:
            snaps.append(Snap(step, p))
        except (OSError, KeyError) as exc:
            lines.append(f"snapshot {p.name} unreadable ({exc}): left out")
    lines.append(f"snapshots: {len(snaps)}")
    lines.append("")

    # obstacles: geometry from the scene, forces from the series
    names = obstacle_names(header)
    boxes = {}
    for o in scene.get("obstacle", []) or []:
        if isinstance(o, dict) and "name" in o:
            b = obstacle_box(o)
            if b is not None:
                boxes[o["name"]] = b
    for n in boxes:
        if n not in names:
            names.append(n)

    # ---- forces
    lines += ["## Obstacle forces", ""]
    force_names = [n for n in names if f"obstacle.{n}.force_x" in cols]
    if not force_names or not nrows:
        why = "the run has no named obstacle" if not names else "series.csv has no obstacle force columns"
        omitted["obstacle_forces.png"] = why
        lines.append(f"No obstacle force plot: {why}.")
    else:
        ns = static_rows(nrows)
        lines.append(f"Peak: the value of largest magnitude (signed) and its time; static: mean of the last "
                     f"{ns} of {nrows} rows (10%). magnitude: |F| of (force_x, force_y, force_z).")
        lines += ["", "| obstacle | component | peak (N) | at t (s) | static (N) | final (N) |",
                  "|---|---|---|---|---|---|"]
        fig, axes = plt.subplots(len(force_names), 1, figsize=(7.0, 2.6 * len(force_names) + 0.6), squeeze=False)
        for ax, n in zip(axes[:, 0], force_names):
            comps = {a: cols.get(f"obstacle.{n}.force_{a}", np.full(nrows, np.nan)) for a in "xyz"}
            comps["|F|"] = np.sqrt(sum(np.nan_to_num(comps[a]) ** 2 for a in "xyz"))
            for key, v in comps.items():
                i, pk = peak(v)
                st = static(v)
                numbers[f"{n}.{key}.peak"], numbers[f"{n}.{key}.static"] = pk, st
                lines.append(f"| {n} | {'force_' + key if key != '|F|' else 'magnitude'} | {_fmt(pk)} | "
                             f"{_fmt(float(t[i])) if i is not None else 'n/a'} | {_fmt(st)} | {_fmt(float(v[-1]))} |")
                ax.plot(t, v, lw=1.2 if key == "|F|" else 1, color="k" if key == "|F|" else None,
                        label=key if key == "|F|" else f"force_{key}")
            ax.set_xlabel("time (s)")
            ax.set_ylabel("force (N)")
            ax.set_title(f"obstacle {n}", fontsize=10)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8, loc="best")
        fig.suptitle(f"{d.resolve().name}: obstacle forces")
        _save(plt, fig, out / "obstacle_forces.png", plots)
        shares = [n for n in force_names if f"obstacle.{n}.grain_force_x" in cols]
        if shares:  # a fluid and grains: the grains' contacts are a part of the total
            lines += ["", "The grains' contact share of the force along the flow (force_x): at the peak of the "
                      "total, and static (mean of the same rows).", "",
                      "| obstacle | grains at the peak (N) | share | grains static (N) | share |", "|---|---|---|---|---|"]
            for n in shares:
                tot, gr = cols[f"obstacle.{n}.force_x"], cols[f"obstacle.{n}.grain_force_x"]
                i, pk = peak(tot)
                st, gst = static(tot), static(gr)
                gpk = float(gr[i]) if i is not None else math.nan
                numbers[f"{n}.grain_x.at_peak"], numbers[f"{n}.grain_x.static"] = gpk, gst
                frac = (lambda a, b: f"{a / b:.0%}" if b and math.isfinite(a) and math.isfinite(b) else "n/a")
                lines.append(f"| {n} | {_fmt(gpk)} | {frac(gpk, pk)} | {_fmt(gst)} | {frac(gst, st)} |")
    lines.append("")

    # ---- front position and speed
    lines += ["## Front and run-out", ""]
    front_t = front_x = None
    how = ""
    if "front_position_x" in cols and nrows and np.isfinite(cols["front_position_x"]).any():
        front_t, front_x = t, cols["front_position_x"]
        how = "front_position_x of series.csv (largest x with fill >= 0.5)"
    elif any(s.has_particles for s in snaps):
        ps = [(s.time, s.particles()) for s in snaps if s.has_particles]
        front_t = np.array([a for a, _ in ps])
        front_x = np.array([float((p[0][:, 0] + p[1]).max()) if len(p[0]) else math.nan for _, p in ps])
        how = "largest x + radius of a grain in each snapshot (no front_position_x in series.csv)"
    if front_x is None or len(front_x) < 1:
        why = "series.csv has no front_position_x values and no snapshot has particles"
        omitted["front.png"] = why
        lines.append(f"No front plot: {why}.")
    else:
        speed = front_speed(front_t, front_x)
        i = int(np.nanargmax(front_x))
        numbers["runout"], numbers["runout_time"] = float(front_x[i]), float(front_t[i])
        numbers["front_speed_max"] = float(np.nanmax(speed)) if np.isfinite(speed).any() else math.nan
        lines.append(f"Front: {how}.")
        lines.append(f"- run-out (largest front position): {_fmt(numbers['runout'], 'm')} at t = "
                     f"{_fmt(numbers['runout_time'], 's')}")
        lines.append(f"- largest front speed: {_fmt(numbers['front_speed_max'], 'm/s')} (slope of a least-squares "
                     f"line through {FRONT_WINDOW} rows)")
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(7.0, 5.8), sharex=True)
        a1.plot(front_t, front_x, marker=".", lw=1)
        for n, (lo, _hi) in boxes.items():  # the obstacles' upstream faces
            a1.axhline(lo[0], color="0.5", ls="--", lw=0.8)
            a1.annotate(n, (front_t[0], lo[0]), fontsize=8, color="0.35", va="bottom")
        a1.set_ylabel("front position x (m)")
        a2.plot(front_t, speed, marker=".", lw=1)
        a2.set_ylabel("front speed (m/s)")
        a2.set_xlabel("time (s)")
        for a in (a1, a2):
            a.grid(alpha=0.3)
        fig.suptitle(f"{d.resolve().name}: front")
        _save(plt, fig, out / "front.png", plots)
    lines.append("")

    # ---- flow depth at each obstacle
    lines += ["## Flow depth at the obstacles", ""]
    fill_snaps = [s for s in snaps if s.shape is not None]
    depth = {}
    if not boxes:
        why = "the run has no obstacle with a known shape"
    elif not fill_snaps:
        why = "no snapshot has the fill field" if snaps else "the run has no snapshots"
    else:
        why = None
        for n, (lo, hi) in boxes.items():
            vals = [s.column_depth(lo, hi) for s in fill_snaps]
            if all(v is not None for v in vals):
                depth[n] = np.array(vals)
            else:
                lines.append(f"No flow depth at {n}: the column upstream of it is outside the snapshots.")
        if not depth:
            why = "the columns upstream of the obstacles are outside the snapshots"
    if why:
        omitted["flow_depth.png"] = why
        lines.append(f"No flow depth plot: {why}.")
    else:
        ts = np.array([s.time for s in fill_snaps])
        lines.append("Liquid column height (sum of fill x dx over z, averaged over the obstacle's width) in the "
                     "cells just upstream (-x) of each obstacle, from each snapshot:")
        fig, ax = plt.subplots(figsize=(7.0, 3.4))
        for n, v in depth.items():
            i = int(np.argmax(v))
            numbers[f"{n}.depth_max"] = float(v[i])
            lines.append(f"- {n}: largest {_fmt(float(v[i]), 'm')} at t = {_fmt(float(ts[i]), 's')}, "
                         f"last {_fmt(float(v[-1]), 'm')}")
            ax.plot(ts, v, marker=".", lw=1, label=n)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("flow depth upstream (m)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        ax.set_title(f"{d.resolve().name}: flow depth at the obstacles", fontsize=10)
        _save(plt, fig, out / "flow_depth.png", plots)
    lines.append("")

    # ---- side view
    lines += ["## Side view", ""]
    view = [s for s in snaps if s.shape is not None or s.has_particles]
    if not view:
        why = "the run has no snapshots" if not snaps else "no snapshot has the fill field or particles"
        omitted["side_view.png"] = why
        lines.append(f"No side view: {why}.")
    else:
        picks = sorted({0, (len(view) - 1) // 2, len(view) - 1})
        _side_view(plt, d, [view[i] for i in picks], boxes, scene, out / "side_view.png", plots)
        lines.append("side_view.png: fill averaged over y" + (" and the grains (circles, x-z projection)"
                     if any(view[i].has_particles for i in picks) else "") +
                     ", at t = " + ", ".join(_fmt(view[i].time, "s") for i in picks) + ".")
    lines.append("")

    # ---- grains retained
    lines += ["## Grains", ""]
    last_p = next((s for s in reversed(snaps) if s.has_particles), None)
    if last_p is None:
        lines.append("No grain counts: " + ("the run has no particles." if not snaps else
                                            "no snapshot has particles."))
    else:
        pos, _ = last_p.particles()
        numbers["grains_total"] = int(len(pos))
        lines.append(f"Last snapshot with particles: t = {_fmt(last_p.time, 's')}, {len(pos)} grains.")
        if not boxes:
            lines.append("No obstacle: no grains retained to count.")
        for n, (lo, _hi) in boxes.items():
            k = int((pos[:, 0] < lo[0]).sum())
            numbers[f"{n}.grains_upstream"] = k
            share = 100.0 * k / len(pos) if len(pos) else math.nan
            lines.append(f"- upstream of {n} (centre x < {_fmt(float(lo[0]), 'm')}): {k} grains ({_fmt(share)}%)")
    lines.append("")

    # ---- mass budget
    lines += ["## Mass budget", ""]
    if "fluid_mass" in cols and nrows and np.isfinite(cols["fluid_mass"]).any():
        m = cols["fluid_mass"]
        m0, m1 = float(m[0]), float(m[-1])
        inflow = float(cols["boundary_mass_in"][-1]) if "boundary_mass_in" in cols else 0.0
        inflow = inflow if math.isfinite(inflow) else 0.0
        numbers.update(fluid_mass_first=m0, fluid_mass_last=m1, boundary_mass_in=inflow)
        c = cols.get("coupling_mass_in")
        coupled = c is not None and np.isfinite(c[[0, -1]]).all()
        moved = float(c[-1] - c[0]) if coupled else 0.0  # the grains' cells and moving links since the first row
        rel = (m1 - m0) / m0 if m0 else math.nan
        err = (m1 - m0 - inflow - moved) / m0 if m0 else math.nan
        numbers.update(mass_relative_change=rel, mass_balance_error=err, coupling_mass_in=moved)
        lines.append(f"- fluid_mass first: {_fmt(m0, 'kg')}, last: {_fmt(m1, 'kg')}")
        lines.append(f"- boundary_mass_in (net inflow through the boundaries, last row): {_fmt(inflow, 'kg')}")
        if coupled:
            lines.append(f"- coupling_mass_in (liquid the grains displaced and gave back, last - first row): "
                         f"{_fmt(moved, 'kg')}")
        lines.append(f"- relative change (last - first) / first: {_fmt(rel)}")
        what = "inflow - coupling" if coupled else "inflow"
        lines.append(f"- balance error (last - first - {what}) / first: {_fmt(err)}")
    else:
        lines.append("No fluid mass: the run has no fluid (or series.csv is missing).")
    lines.append("")

    # ---- cost
    lines += ["## Cost", ""]
    if "wall_seconds" in cols and nrows:
        wall = float(wall_intervals(cols["wall_seconds"]).sum())
        numbers["wall_seconds"] = wall
        lines.append(f"- wall time: {_fmt(wall, 's')} (sum of the rows' intervals of wall_seconds, over every "
                     "job segment of a restarted run)")
    if "mlups" in cols and "wall_seconds" in cols and nrows:
        numbers["mean_mlups"] = mean_mlups(cols["wall_seconds"], cols["mlups"])
        lines.append(f"- mean MLUPS: {_fmt(numbers['mean_mlups'])} (mlups weighted by each row's wall seconds)")
    else:
        lines.append("- mean MLUPS: n/a (no mlups column: the run has no fluid)")
    lines.append(f"- ranks: {info.get('ranks', '?')}, process grid {info.get('process_grid', '?')}")
    lines.append("")

    if omitted:
        lines += ["## Plots left out", ""]
        lines += [f"- {k}: {v}" for k, v in omitted.items()]
        lines.append("")
    lines += ["## Plots", ""] + [f"![{p}]({p})" for p in plots] + [""]
    (out / "summary.md").write_text("\n".join(lines), encoding="utf-8")
    return {"dir": str(out), "plots": plots, "omitted": omitted, "numbers": numbers}


def _save(plt, fig, path, plots):
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    plots.append(path.name)


def _side_view(plt, d, picks, boxes, scene, path, plots):
    from matplotlib.collections import EllipseCollection
    from matplotlib.patches import Rectangle

    size = (scene.get("domain", {}) or {}).get("size")
    rows = []
    for s in picks:
        if s.shape is not None:
            ext = [s.origin[0], s.origin[0] + s.shape[0] * s.dx, s.origin[2], s.origin[2] + s.shape[2] * s.dx]
        elif size:
            ext = [0.0, float(size[0]), 0.0, float(size[2])]
        else:
            p = s.particles()
            ext = [float(p[0][:, 0].min()), float(p[0][:, 0].max()), float(p[0][:, 2].min()),
                   float(p[0][:, 2].max())] if len(p[0]) else [0, 1, 0, 1]
        rows.append(ext)
    aspect = max((e[3] - e[2]) / max(e[1] - e[0], 1e-300) for e in rows)
    h = min(max(5.6 * aspect, 1.4), 5.0) + 0.8
    fig, axes = plt.subplots(len(picks), 1, figsize=(7.5, h * len(picks) + 0.5), squeeze=False, layout="constrained")
    cmap = plt.get_cmap("Blues").copy()
    im = None
    for ax, s, ext in zip(axes[:, 0], picks, rows):
        if s.shape is not None:
            im = ax.imshow(s.fill_yavg().T, origin="lower", extent=ext, aspect="equal", cmap=cmap, vmin=0.0,
                           vmax=1.0, interpolation="nearest")
        for n, (lo, hi) in boxes.items():
            ax.add_patch(Rectangle((lo[0], lo[2]), hi[0] - lo[0], hi[2] - lo[2], fc="0.55", ec="k", lw=0.6))
        if s.has_particles:
            pos, rad = s.particles()
            if len(pos):
                ax.add_collection(EllipseCollection(2 * rad, 2 * rad, 0.0, units="xy", offsets=pos[:, [0, 2]],
                                                    offset_transform=ax.transData, facecolors="#c8782a",
                                                    edgecolors="k", linewidths=0.3, alpha=0.8))
        ax.set_xlim(ext[0], ext[1])
        ax.set_ylim(ext[2], ext[3])
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("z (m)")
        ax.set_title(f"t = {s.time:.4g} s (step {s.step})", fontsize=10)
    if im is not None:
        fig.colorbar(im, ax=list(axes[:, 0]), label=f"fill, mean over y ({FIELD_UNITS['fill']})", shrink=0.8)
    fig.suptitle(f"{d.resolve().name}: side view")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    plots.append(path.name)


def main_report(args) -> int:
    from mpi4py import MPI

    if MPI.COMM_WORLD.Get_rank() == 0:
        res = make_report(args.dir, getattr(args, "out", None))
        print(f"wrote {res['dir']}/summary.md and {', '.join(res['plots']) or 'no plots'}", flush=True)
        for k, v in res["omitted"].items():
            print(f"  left out {k}: {v}", flush=True)
    return 0
