"""`python -m parlbm plot DIR ...`: PNG plots of series columns and snapshot field slices.

    python -m parlbm plot DIR --series kinetic_energy,max_velocity --out series.png
    python -m parlbm plot DIR --field velocity --slice z=0.01 [--step N] --out slice.png

Series columns are drawn against time (s), one panel per column.  A field slice shows the
plane of cells nearest to AXIS=VALUE (m) of one snapshot (default: the last); vector
fields show their magnitude.  With both --series and --field the figure has both.
matplotlib is imported only here (it is optional: pip install matplotlib).
"""
from __future__ import annotations

import csv
import math
import re
from pathlib import Path

import numpy as np

from parlbm.errors import UserError

_SNAP = re.compile(r"^(\d{8,})\.h5$")


def _matplotlib():
    try:
        import matplotlib
    except ImportError:
        raise UserError("plot: matplotlib is not installed (pip install matplotlib)") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def read_columns(run_dir, columns):
    """{column: float array} and the time array from DIR/series.csv (empty cells -> NaN)."""
    path = Path(run_dir) / "series.csv"
    if not path.exists():
        raise UserError(f"plot: {path} does not exist")
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    header = list(rows[0]) if rows else []
    for c in columns:
        if c not in header:
            raise UserError(f"plot: series.csv has no column {c!r} (columns: {', '.join(header)})")

    def num(v):
        try:
            return float(v)
        except (TypeError, ValueError):
            return math.nan

    t = np.array([num(r["time"]) for r in rows])
    return t, {c: np.array([num(r[c]) for r in rows]) for c in columns}


def field_slice(run_dir, name, plane, step=None, liquid_only=False):
    """(2-D array, extent, axis labels, step, time) of field `name` on the plane "AXIS=VALUE".
    liquid_only: cells that are not liquid (flag gas, solid, particle) become NaN (fields other
    than fill and flag, where the snapshot has the flag field)."""
    import h5py

    d = Path(run_dir) / "snapshots"
    snaps = sorted((int(m.group(1)), p) for p in d.glob("*.h5") if (m := _SNAP.match(p.name))) if d.is_dir() else []
    if not snaps:
        raise UserError(f"plot: no snapshots in {d}")
    if step is None:
        step, path = snaps[-1]
    else:
        found = dict(snaps)
        if step not in found:
            raise UserError(f"plot: no snapshot at step {step} (steps: {', '.join(str(s) for s, _ in snaps)})")
        path = found[step]
    m = re.fullmatch(r"\s*([xyz])\s*=\s*([-+0-9.eE]+)\s*", plane or "")
    if not m:
        raise UserError(f"plot: --slice must be AXIS=VALUE with AXIS x, y or z (m), got {plane!r}")
    axis, value = "xyz".index(m.group(1)), float(m.group(2))
    with h5py.File(path, "r") as f:
        if "fields" not in f or name not in f["fields"]:
            have = sorted(f["fields"]) if "fields" in f else []
            raise UserError(f"plot: snapshot {path.name} has no field {name!r} (fields: {', '.join(have)})")
        dset = f["fields"][name]
        dx, origin, t = float(f.attrs["dx"]), np.asarray(f.attrs["origin"], float), float(f.attrs["time"])
        n = dset.shape[axis]
        idx = int(math.floor((value - origin[axis]) / dx))
        if not 0 <= idx < n:
            lo, hi = origin[axis], origin[axis] + n * dx
            raise UserError(f"plot: --slice {plane}: outside the domain along {'xyz'[axis]} ([{lo:g}, {hi:g}] m)")
        sel = [slice(None)] * 3
        sel[axis] = idx
        a = dset[tuple(sel)]
        flag = f["fields"]["flag"][tuple(sel)] if liquid_only and name not in ("flag", "fill") \
            and "flag" in f["fields"] else None
    if a.ndim == 3:  # vector field: magnitude
        a = np.sqrt((a.astype(float) ** 2).sum(axis=-1))
    if flag is not None:  # only liquid cells (fluid, interface) have a value: the rest is left blank
        a = np.where((flag == 1) | (flag == 2), a.astype(float), np.nan)
    others = [i for i in range(3) if i != axis]
    extent = [origin[others[0]], origin[others[0]] + a.shape[0] * dx,
              origin[others[1]], origin[others[1]] + a.shape[1] * dx]
    return a, extent, ["xyz"[i] for i in others], step, t


# SI units of the snapshot fields (DESIGN.md, "Output directory")
FIELD_UNITS = {"fill": "-", "flag": "0 gas, 1 fluid, 2 interface, 3 solid, 4 particle", "velocity": "m/s",
               "density": "kg/m^3", "pressure": "Pa", "viscosity": "Pa s", "shear_rate": "1/s"}
# Colour scale of a field slice: the 1st-99th percentile of its finite cells, so that a few
# extreme cells (a moving lid's corners) do not make the interior one colour. Fields with a
# fixed range keep it.
PERCENTILES = (1.0, 99.0)
FIXED_RANGES = {"fill": (0.0, 1.0), "flag": (0.0, 4.0)}


SERIES_UNITS = {"time": "s", "fluid_mass": "kg", "boundary_mass_in": "kg", "kinetic_energy": "J",
                "max_velocity": "m/s", "front_position_x": "m", "wall_seconds": "s", "mlups": "MLUPS",
                "particle_kinetic_energy": "J"}


def series_unit(column) -> str:
    """SI unit of a series.csv column ("" for counts and ratios)."""
    if column.startswith("obstacle.") and ".force_" in column:
        return "N"
    return SERIES_UNITS.get(column, "")


def color_range(a, field):
    """(vmin, vmax, description) of the colour scale of slice `a` of `field`."""
    if field in FIXED_RANGES:
        lo, hi = FIXED_RANGES[field]
        return lo, hi, f"full range {lo:g} to {hi:g}"
    v = a[np.isfinite(a)]
    if v.size == 0:
        return 0.0, 1.0, "no finite values"
    lo, hi = np.percentile(v, PERCENTILES)
    full = (float(v.min()), float(v.max()))
    if hi <= lo:
        lo, hi = full
        if hi <= lo:
            lo, hi = lo - 0.5, hi + 0.5
        return lo, hi, f"full range {full[0]:.3g} to {full[1]:.3g}"
    return float(lo), float(hi), (f"1st-99th percentile (cells range {full[0]:.3g} to {full[1]:.3g})")


def plot(run_dir, out, series=None, field=None, plane=None, step=None):
    """Write the PNG `out`; returns its path."""
    columns = [c.strip() for c in series.split(",") if c.strip()] if series else []
    if not columns and not field:
        raise UserError("plot: give --series COLUMN[,COLUMN] and/or --field NAME --slice AXIS=VALUE")
    if field and not plane:
        raise UserError("plot: --field needs --slice AXIS=VALUE (e.g. z=0.01)")
    data = read_columns(run_dir, columns) if columns else None
    sl = field_slice(run_dir, field, plane, step, liquid_only=True) if field else None
    plt = _matplotlib()
    panels = len(columns) + (1 if sl else 0)
    heights = [2.6] * len(columns)
    width = 7.0
    if sl:  # the slice panel takes the figure's width, its height from the plane's aspect
        ext = sl[1]
        aspect = (ext[3] - ext[2]) / max(ext[1] - ext[0], 1e-300)
        heights.append(min(max(5.6 * aspect, 1.6), 7.0) + 0.9)
    fig, axes = plt.subplots(panels, 1, figsize=(width, sum(heights) + 0.6), squeeze=False,
                             gridspec_kw={"height_ratios": heights})
    axes = list(axes[:, 0])
    if data:
        t, cols = data
        for ax, c in zip(axes, columns):
            ax.plot(t, cols[c], marker=".", lw=1)
            ax.set_xlabel("time (s)")
            ax.set_ylabel(f"{c} ({series_unit(c)})" if series_unit(c) else c)
            ax.grid(alpha=0.3)
    if sl:
        a, extent, labels, s, t = sl
        ax = axes[-1]
        a = np.asarray(a, dtype=float)
        vmin, vmax, how = color_range(a, field)
        cmap = plt.get_cmap("viridis").copy()
        cmap.set_bad("0.85")  # cells without liquid (gas, solid): light grey
        im = ax.imshow(a.T, origin="lower", extent=extent, aspect="auto", cmap=cmap, vmin=vmin, vmax=vmax,
                       interpolation="nearest")
        label = field + (" magnitude" if field == "velocity" else "") + f" ({FIELD_UNITS.get(field, '-')})"
        fig.colorbar(im, ax=ax, label=f"{label}\n{how}", extend="both" if how.startswith("1st") else "neither")
        ax.set_xlabel(f"{labels[0]} (m)")
        ax.set_ylabel(f"{labels[1]} (m)")
        ax.set_title(f"{field} at {plane}, step {s}, t = {t:.4g} s")
    if data:
        fig.suptitle(Path(run_dir).name)
    else:
        axes[-1].set_title(f"{Path(run_dir).name}: {axes[-1].get_title()}", fontsize=10)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return str(out)


def main_plot(args) -> int:
    from mpi4py import MPI

    if MPI.COMM_WORLD.Get_rank() == 0:
        path = plot(args.dir, args.out, args.series, args.field, args.slice, args.step)
        print(f"wrote {path}", flush=True)
    return 0
