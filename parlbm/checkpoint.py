"""Checkpoint / restart: everything needed to continue a run exactly, on any rank count.

Layout (DESIGN.md, "Output directory")::

    DIR/checkpoints/NNNNNNNN/state.h5    one HDF5 file, written collectively (driver mpio)
    DIR/checkpoints/NNNNNNNN/COMPLETE    written last: JSON {step, time, file, bytes}
    DIR/checkpoints/.NNNNNNNN.tmp/       a checkpoint being written (never read)

A checkpoint is written into the ``.tmp`` folder, flushed (fsync) and closed; then rank 0
renames the folder to its final name and writes ``COMPLETE`` last.  Only then are older
complete checkpoints removed (renamed to ``.NNNNNNNN.del`` first, so a crash while deleting
never leaves a folder that looks complete but is not).  The newest :data:`KEEP` complete
checkpoints stay.  A folder without ``COMPLETE`` is refused by :func:`read_checkpoint`.

State registry
--------------
``Run.state()`` returns ``{name: (kind, data)}``; ``Run.load_state(state)`` takes the same
dict back (read from a checkpoint, possibly written on another rank count and process grid)
and puts it in place; :func:`read_checkpoint` then calls ``run.restored()``.  ``name``
is an HDF5 path such as ``"fluid/f"`` (``/`` makes groups).  Kinds:

``"field"``
    ``data``: numpy array ``components + (lx, ly, lz)`` of this rank's INTERIOR block (the
    cell axes last, like ``Subdomain.zeros``).  Stored as one global dataset
    ``components + (nx, ny, nz)``; each rank writes its block at ``Subdomain.start``.
    On load, ``data`` is the new rank's interior block.
``"global"``
    ``data``: numpy array (any shape, numeric) identical on every rank (checked).  Written
    once by rank 0.  On load every rank gets the whole array.
``"particles"``
    ``data``: ``{column: array}`` of the items this rank owns, every column with the same
    first length, an integer ``"id"`` column (unique over all ranks).  Stored as datasets
    ``name/column`` sorted by id.  On load EVERY rank gets ALL rows (sorted by id) and keeps
    the ones it owns (e.g. by ``grid.owner_of_point``).

The clock (step), the output schedules (``Run.schedules``) and the step of the last series
row are not registry entries: they are root attributes handled here.
:data:`COVERAGE` lists every attribute of the Run's components that changes during a step,
with where it is kept or why it need not be; ``tests/test_checkpoint.py`` fails when an
attribute changes that is neither listed there nor declared by its class in
``CHECKPOINT_COVERAGE`` (a dict attribute {attribute: reason}).  New components: add state
entries in ``Run.state()/load_state()`` and lines to COVERAGE (or CHECKPOINT_COVERAGE).
"""
from __future__ import annotations

import csv
import errno
import json
import os
import re
import shutil
import signal
import sys
import time as _time
from pathlib import Path

import numpy as np

import parlbm
from parlbm.errors import UserError

from numba import njit

# Complete checkpoints kept per run.  `output.checkpoint_keep` is not in the scene schema
# (DESIGN.md); this constant stands in for it.
KEEP = 2
FORMAT = 2  # 2: every dataset carries a "checksum" attribute (verified on restart)
CHECKSUM_ATTR = "checksum"
STATE_FILE = "state.h5"
MARKER = "COMPLETE"
KINDS = ("field", "global", "particles")
_DIR_RE = re.compile(r"^(\d{8,})$")

# Scene keys that may differ between a checkpoint and the scene that restarts from it.
IGNORED_SCENE_KEYS = ("output", "parallel", "time.end")

# Attributes that change during a step ("component.attr", component "" = the Run itself)
# and where the checkpoint keeps them, or why they are not needed.
COVERAGE = {
    "fluid.F": "state fluid/f: interior of the current copy; ghosts and solid slots are re-derived "
               "by Fluid.prepare(), the other copy is overwritten by the next step",
    "fluid.parity": "not needed: fluid/f is loaded into whichever copy is current",
    "fluid.boundary_inflow": "state fluid/boundary_inflow (global total, put on rank 0)",
    "fluid.pending_inflow": "derived: recomputed by Fluid.prepare()",
    "fluid.forces": "derived: recomputed by Fluid.obstacle_forces()",
    "fluid.links.obstacle_m": "scratch of Links.obstacle_forces_global (the obstacles' link momenta)",
    # rheology (non-Newtonian fluid)
    "fluid.relax.tau_field": "state fluid/tau (relaxation times: the Newton start of the next step)",
    "fluid.relax.clipped": "derived: counted anew in each step",
    # free surface (Run.fs), when the scene has gas
    "fluid.flag": "state fluid/flag (changes only with a free surface; ghosts re-exchanged)",
    "fs.mass": "state freesurface/mass",
    "fs.phi": "state freesurface/phi",
    "fluid.run_start": "derived from the flags: FreeSurface.rebuild()",
    "fluid.run_len": "derived from the flags: FreeSurface.rebuild()",
    "fluid.run_chunk": "derived from the flags: FreeSurface.rebuild()",
    "fluid.fluid_cells": "derived from the flags: FreeSurface.rebuild()",
    "fs.icells": "derived from the flags: FreeSurface.rebuild()",
    "fs.icells_buf": "derived from the flags: FreeSurface.rebuild()",
    "fs.flag64": "a view of fluid.flag",
    "fs.lone": "derived from the flags: FreeSurface.rebuild()",
    "fs.lone_buf": "derived from the flags: FreeSurface.rebuild()",
    "fs.joined": "derived from the flags: FreeSurface.rebuild()",
    "fs.joined_buf": "derived from the flags: FreeSurface.rebuild()",
    "fs.ghosts": "derived from the flags: FreeSurface.rebuild()",
    "fs.ghosts_buf": "derived from the flags: FreeSurface.rebuild()",
    "fs.live": "derived from the flags: FreeSurface.rebuild() (a restart scans every plane)",
    "fs.todo": "scratch of FreeSurface.rebuild()",
    "fluid.links.row_lo": "derived from the flags: FreeSurface.rebuild()",
    "fluid.links.row_hi": "derived from the flags: FreeSurface.rebuild()",
    "fs.conv_buf": "scratch of one step",
    "fs.nconv": "scratch of one step (mark -> the band)",
    "fs.band": "scratch of one step (a view of fs.band_buf)",
    "fs.run_start": "derived from the flags: FreeSurface.rebuild()",
    "fs.run_len": "derived from the flags: FreeSurface.rebuild()",
    "fs.band_buf": "scratch of one step",
    "fs.band_mark": "scratch of one step",
    "fs.mark_new": "scratch of one step",
    "fs.flag_tmp": "scratch of one step",
    "fs.share": "scratch of one step",
    "fs.h_flag.arr": "the halo exchange's view of fluid.flag",
    "fs.h_mass.arr": "the halo exchange's view of fs.mass",
    "fs.h_phi.arr": "the halo exchange's view of fs.phi",
    "fs.h_share.field": "the halo exchange's view of fs.share",
    "fs.h_share.flag": "the halo exchange's view of fluid.flag",
    "fs.x_fill.flag": "the exchange's view of fluid.flag",
    "fs.x_fill.mass": "the exchange's view of fs.mass",
    "fs.x_fill.phi": "the exchange's view of fs.phi",
    "fs.mom": "scratch of one step",
    "fs.rho_in": "scratch of one step (interface_exchange -> mark)",
    "fs.wall_dm": "derived from the populations and flags: Fluid.prepare() (Links.fill)",
    "fs.x_mom.mom": "the exchange's view of fs.mom",
    "fs.x_mom.flag": "the exchange's view of fluid.flag",
    "fluid.selected.field": "the population halo's view of fluid.F",
    "fluid.buffer": "holds fluid.F (a view of it at fluid.offset): state fluid/f",
    "fluid.selected.flag": "the population halo's view of fluid.flag",
    "sim.step": "clock: root attribute step",
    "sim.wall_start": "timing only",
    "sim.callback_seconds": "timing only (where the time went)",
    "timestep.laps.seconds": "timing only (where the time went)",
    "timestep.laps._t": "timing only (where the time went)",
    "timestep.exchange_seconds": "timing only (imbalance: the time in halo exchanges)",
    "fs.h_tau.arr": "the halo exchange's view of fluid.tau_field",
    "sim.stop_step": "a parameter of the restarted run: time.end (which may change) or --steps",
    "compute_seconds": "timing only (mlups, imbalance)",
    "active_cells": "derived: counted at each series row (the progress line's rate)",
    "particle_count": "derived: counted at each series row (the progress line's rate)",
    "_last_series": "step part: root attribute last_series_step; times are timing only",
    "checkpoint_seconds": "timing only",
    "last_checkpoint": "bookkeeping of this process",
}


class CheckpointError(UserError):
    """A checkpoint cannot be written or read (raised on every rank, one-line message)."""

    exit_code = 5


# --------------------------------------------------------------------------- paths

def checkpoint_name(step) -> str:
    return f"{int(step):08d}"


def is_complete(path) -> bool:
    """True if ``path`` has a COMPLETE marker and its state file has the recorded size."""
    return damage(path) is None


def damage(path):
    """None for a complete checkpoint folder, else why it is not (a phrase): no marker (the
    write was interrupted), an unreadable marker, a missing state file, or a state file whose
    size differs from the recorded one (damaged or truncated)."""
    path = Path(path)
    try:
        text = (path / MARKER).read_text()
    except FileNotFoundError:
        return (f"incomplete (no {MARKER} marker: it was being written when the run stopped, "
                f"or {MARKER} was removed)")
    except OSError as exc:
        return f"damaged (its {MARKER} marker cannot be read: {exc.strerror})"
    try:
        info = json.loads(text)
        name, size = info["file"], int(info["bytes"])
    except (ValueError, KeyError, TypeError):
        return f"damaged (its {MARKER} marker is not valid)"
    try:
        got = (path / name).stat().st_size
    except OSError:
        return f"damaged ({name} is missing)"
    if got != size:
        return (f"damaged or truncated ({name} has {got} bytes, its {MARKER} marker records {size}; "
                "a copy that did not finish, a full disk, or a changed file)")
    return None


def list_checkpoints(root):
    """``[(step, path, complete)]`` of the checkpoint folders in ``root`` (DIR/checkpoints),
    oldest first; temporary (``.NNNNNNNN.tmp``) and half-deleted folders are left out."""
    root = Path(root)
    out = []
    if root.is_dir():
        for p in root.iterdir():
            m = _DIR_RE.match(p.name)
            if m and p.is_dir():
                out.append((int(m.group(1)), p, is_complete(p)))
    return sorted(out)


def resolve(path) -> Path:
    """The checkpoint folder meant by ``--restart PATH``: PATH itself if it is one (has a
    state file or a marker), else the newest complete checkpoint in PATH (DIR/checkpoints)
    or in PATH/checkpoints (DIR).  Serial; raises CheckpointError."""
    p = Path(path)
    if not p.exists():
        raise CheckpointError(f"--restart {path}: no such checkpoint folder")
    if (p / STATE_FILE).exists() or (p / MARKER).exists() or _DIR_RE.match(p.name):
        why = damage(p)
        if why is not None:
            raise CheckpointError(f"--restart {path}: the checkpoint is {why}; use an older one")
        return p
    for root in (p, p / "checkpoints"):
        all_ = list_checkpoints(root)
        found = [c for c in all_ if c[2]]
        if found:
            newer = [c for c in all_ if c[0] > found[-1][0] and (c[1] / MARKER).exists()]
            for step, q, _ in newer:  # a damaged newer one is skipped, not silently
                print(f"warning: checkpoint {q} is {damage(q)}: restarting from {found[-1][1]} instead",
                      file=sys.stderr, flush=True)
            return found[-1][1]
    raise CheckpointError(f"--restart {path}: no complete checkpoint found there")


# --------------------------------------------------------------------------- helpers

def _on_root(comm, fn, what):
    """Run fn() on rank 0; its result on every rank, or CheckpointError on every rank."""
    result = msg = None
    if comm.Get_rank() == 0:
        try:
            result = fn()
        except CheckpointError as exc:
            msg = str(exc)
        except Exception as exc:  # noqa: BLE001 - reported to every rank
            msg = f"{what}: {_describe(exc)}"
    msg, result = comm.bcast((msg, result), root=0)
    if msg is not None:
        raise CheckpointError(msg)
    return result


def _describe(exc):
    return f"{type(exc).__name__}: {exc}"


def _agree(comm, err, what):
    """Raise CheckpointError on every rank if any rank has a non-empty ``err``."""
    errs = [(r, e) for r, e in enumerate(comm.allgather(err)) if e]
    if errs:
        raise CheckpointError(f"{what}: " + "; ".join(f"rank {r}: {e}" for r, e in errs))


def _fsync_path(path, directory=False):
    fd = os.open(path, os.O_RDONLY | (os.O_DIRECTORY if directory else 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_text_durably(path, text):
    tmp = Path(str(path) + ".tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    _fsync_path(Path(path).parent, directory=True)


def _scene_json(raw):
    return json.dumps(raw, sort_keys=True, default=_json_default)


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return str(obj)


def scene_key(raw) -> dict:
    """The part of a resolved scene dict that a restart must match (JSON round-tripped)."""
    d = json.loads(_scene_json(raw))
    for key in IGNORED_SCENE_KEYS:
        *parents, last = key.split(".")
        node = d
        for k in parents:
            node = node.get(k, {}) if isinstance(node, dict) else {}
        if isinstance(node, dict):
            node.pop(last, None)
    return d


def _flat(d, prefix=""):
    if isinstance(d, dict):
        out = {}
        for k, v in d.items():
            out.update(_flat(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def scene_differences(a_raw, b_raw):
    """Dotted keys (with both values) where two resolved scenes differ for a restart."""
    fa, fb = _flat(scene_key(a_raw)), _flat(scene_key(b_raw))
    return [(k, fa.get(k, "(absent)"), fb.get(k, "(absent)"))
            for k in sorted(set(fa) | set(fb)) if fa.get(k, "(absent)") != fb.get(k, "(absent)")]


# --------------------------------------------------------------------------- registry checks

def _local_plan(run):
    """This rank's validated entries and a picklable schema. Never raises: (plan, error)."""
    try:
        state = run.state()
        plan = []
        lshape = tuple(int(n) for n in run.sub.shape)
        for name, entry in state.items():
            kind, data = entry
            if kind not in KINDS:
                raise ValueError(f"state {name!r}: unknown kind {kind!r} (one of {KINDS})")
            if kind == "field":
                a = np.asarray(data)
                if a.shape[-3:] != lshape or a.ndim < 3:
                    raise ValueError(f"state {name!r}: field block of shape {a.shape} does not end in "
                                     f"the interior shape {lshape}")
                plan.append((name, kind, np.ascontiguousarray(a), (a.shape[:-3], a.dtype.str)))
            elif kind == "global":
                a = np.ascontiguousarray(np.asarray(data))
                if a.dtype.kind not in "biufc":
                    raise ValueError(f"state {name!r}: global data must be numeric, not {a.dtype}")
                plan.append((name, kind, a, (a.shape, a.dtype.str, a.tobytes())))
            else:
                cols = {str(k): np.ascontiguousarray(np.asarray(v)) for k, v in dict(data).items()}
                if "id" not in cols or (cols["id"].size and cols["id"].dtype.kind not in "iu"):
                    raise ValueError(f"state {name!r}: particles need an integer 'id' column")
                cols["id"] = cols["id"].astype(np.int64)
                n = len(cols["id"])
                bad = [k for k, v in cols.items() if v.ndim < 1 or len(v) != n]
                if bad:
                    raise ValueError(f"state {name!r}: columns {bad} do not have {n} rows like 'id'")
                schema = sorted((k, v.shape[1:], v.dtype.str) for k, v in cols.items())
                plan.append((name, kind, cols, (schema, cols["id"])))
        return plan, None
    except Exception as exc:  # noqa: BLE001 - reported collectively
        return None, _describe(exc)


def _check_plans(comm, plan, err, what):
    """Every rank has the same names/kinds/schemas; globals equal. Returns per-entry info."""
    summary = None if plan is None else [(n, k, s) for n, k, _, s in plan]
    gathered = comm.allgather((summary, err))
    _agree(comm, err, what)
    ref = gathered[0][0]
    errors = []
    for r, (s, _) in enumerate(gathered):
        if [(n, k) for n, k, _ in s] != [(n, k) for n, k, _ in ref]:
            errors.append(f"rank {r}: state names differ from rank 0's")
    if errors:
        raise CheckpointError(f"{what}: " + "; ".join(errors))
    infos = []
    for e, (name, kind, s0) in enumerate(ref):
        if kind == "field":
            if any(s[e][2] != s0 for s, _ in gathered):
                errors.append(f"state {name!r}: components/dtype differ between ranks")
            infos.append(None)
        elif kind == "global":
            if any(s[e][2] != s0 for s, _ in gathered):
                errors.append(f"state {name!r}: global data differ between ranks")
            infos.append(None)
        else:
            schemas = [s[e][2][0] for s, _ in gathered]
            ids = [s[e][2][1] for s, _ in gathered]
            counts = [len(i) for i in ids]
            ref_schema = next((sc for sc, c in zip(schemas, counts) if c > 0), schemas[0])
            if any(sorted(k for k, _, _ in sc) != sorted(k for k, _, _ in ref_schema) for sc in schemas) or \
                    any(c > 0 and sc != ref_schema for sc, c in zip(schemas, counts)):
                errors.append(f"state {name!r}: particle columns differ between ranks")
            all_ids = np.concatenate([np.zeros(0, np.int64)] + ids)
            if len(np.unique(all_ids)) != len(all_ids):
                errors.append(f"state {name!r}: particle ids are not unique across ranks")
            order = np.argsort(all_ids, kind="stable")
            pos = np.empty(len(all_ids), np.int64)
            pos[order] = np.arange(len(all_ids))
            start = sum(counts[:comm.Get_rank()])
            mine = pos[start:start + counts[comm.Get_rank()]]
            local_order = np.argsort(mine, kind="stable")
            infos.append({"schema": ref_schema, "total": len(all_ids), "local_order": local_order,
                          "positions": mine[local_order]})
    if errors:
        raise CheckpointError(f"{what}: " + "; ".join(errors))
    return infos


# --------------------------------------------------------------------------- checksums
#
# Each dataset carries the attribute "checksum": sum over its elements of (element's bits as an
# unsigned integer) x mix(global element index), mod 2^64, as 16 hex digits. mix (splitmix64,
# made odd) depends on the element's place in the global dataset only, so the sum of the
# ranks' partial sums is the same on any decomposition (written on 4 ranks, verified on 2),
# and any change of one element changes it (an odd factor is invertible mod 2^64).

_M64 = (1 << 64) - 1


@njit(cache=True)
def _checksum_rows(words, grow, rowlen, off):
    """Partial checksum of `words` (2-D unsigned array: local rows of a dataset viewed as
    words) whose row r starts at global word grow[r] * rowlen + off. Reads: all arguments."""
    h = np.uint64(0)
    for r in range(words.shape[0]):
        base = np.uint64(grow[r]) * np.uint64(rowlen) + np.uint64(off)
        for w in range(words.shape[1]):
            z = base + np.uint64(w) + np.uint64(0x9E3779B97F4A7C15)
            z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
            z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
            z = (z ^ (z >> np.uint64(31))) | np.uint64(1)
            h += np.uint64(words[r, w]) * z
    return h


def _words(a):
    """Contiguous array `a` as unsigned words and the words per element."""
    a = np.ascontiguousarray(a)
    size = a.dtype.itemsize
    for w, t in ((8, np.uint64), (4, np.uint32), (2, np.uint16), (1, np.uint8)):
        if size % w == 0:
            return a.reshape(-1).view(t), size // w
    raise AssertionError(size)


def partial_checksum(kind, data, start=None, gshape=None, positions=None) -> int:
    """This rank's part of a dataset's checksum (see above). field: `data` is the block
    comps + (lx, ly, lz) at cell `start` of the global cells `gshape`; particles: a column
    whose rows are the global rows `positions`; global: the whole array. Local."""
    a = np.ascontiguousarray(data)
    if a.size == 0:
        return 0
    flat, k = _words(a)
    if kind == "field":
        comps = a.shape[:-3]
        C = int(np.prod(comps)) if comps else 1
        lx, ly, lz = a.shape[-3:]
        nx, ny, nz = gshape
        c, i, j = np.meshgrid(np.arange(C), np.arange(lx) + start[0], np.arange(ly) + start[1], indexing="ij")
        grow = ((c * nx + i) * ny + j).ravel().astype(np.int64)
        return int(_checksum_rows(flat.reshape(len(grow), lz * k), grow, nz * k, start[2] * k))
    rows = a.shape[0] if a.ndim else 1
    width = (a.size // rows) * k
    grow = np.asarray(positions, np.int64) if kind == "particles" else np.arange(rows, dtype=np.int64)
    return int(_checksum_rows(flat.reshape(rows, width), grow, width, 0))


def _hex(h) -> str:
    return f"{int(h) & _M64:016x}"


def _plan_checksums(comm, plan, infos, start, gshape):
    """{dataset path: checksum hex} of every dataset the plan writes. COLLECTIVE."""
    names, parts = [], []
    for (name, kind, data, _), info in zip(plan, infos):
        if kind == "field":
            names.append(name)
            parts.append(partial_checksum(kind, data, start, gshape))
        elif kind == "global":
            names.append(name)
            parts.append(partial_checksum(kind, data) if comm.Get_rank() == 0 else 0)
        else:
            for col, tail, dt in info["schema"]:
                rows = data.get(col, np.zeros((0,) + tuple(tail), dt))[info["local_order"]]
                names.append(f"{name}/{col}")
                parts.append(partial_checksum("particles", rows.astype(np.dtype(dt), copy=False),
                                              positions=info["positions"]))
    total = [sum(v) for v in zip(*comm.allgather(parts))] if comm.Get_size() > 1 else parts
    return {n: _hex(t) for n, t in zip(names, total)}


# --------------------------------------------------------------------------- write

def write_checkpoint(run, out_dir=None) -> str:
    """Write ``DIR/checkpoints/NNNNNNNN`` (NNNNNNNN = run.sim.step) atomically and keep the
    newest KEEP complete ones; returns the folder's path (same on every rank).  COLLECTIVE.

    Any failure (also an I/O error on one rank) raises CheckpointError on every rank and
    leaves the earlier checkpoints as they were.
    """
    import h5py

    from parlbm.output import _runs, _write_collective

    comm = run.comm
    step = int(run.sim.step)
    out_dir = Path(out_dir if out_dir is not None else run.out_dir)
    root = out_dir / "checkpoints"
    final = root / checkpoint_name(step)
    tmp = root / f".{checkpoint_name(step)}.tmp"
    what = f"checkpoint {final} failed"
    plan, err = _local_plan(run)
    infos = _check_plans(comm, plan, err, what)
    attrs = _root_attrs(run)
    # Attribute values must be identical on all ranks (parallel HDF5 metadata).
    attrs["git_revision"], attrs["created_unix"] = comm.bcast(
        (attrs["git_revision"], attrs["created_unix"]), root=0)

    def make_tmp():
        root.mkdir(parents=True, exist_ok=True)
        for p in root.iterdir():  # stale temporary folders of crashed writes
            if p.name.startswith(".") and (p.name.endswith(".tmp") or p.name.endswith(".del")):
                shutil.rmtree(p, ignore_errors=True)
        tmp.mkdir()

    start = tuple(int(s) for s in run.sub.start)
    gshape = tuple(int(n) for n in run.grid.global_shape)
    sums = _plan_checksums(comm, plan, infos, start, gshape)
    _on_root(comm, make_tmp, what)
    path = tmp / STATE_FILE
    f = None
    try:
        f = h5py.File(path, "w", driver="mpio", comm=comm)
        _fault("open", comm, step)
        err = None
    except Exception as exc:  # noqa: BLE001
        err = _describe(exc)
    _agree(comm, err, what)
    rank0 = comm.Get_rank() == 0
    # Every rank runs the same sequence of collective steps; after each one all ranks agree
    # on success, so a failure on one rank never leaves the others waiting.
    steps = [lambda: _set_attrs(f, attrs)]
    for (name, kind, data, _), info in zip(plan, infos):
        if kind == "field":
            def op(name=name, data=data):
                comps = data.shape[:-3]
                d = f.create_dataset(name, comps + gshape, dtype=data.dtype)
                d.attrs["kind"] = "field"
                d.attrs[CHECKSUM_ATTR] = sums[name]
                _write_collective(d, data, [((0,) * len(comps) + start, data.shape)])
        elif kind == "global":
            def op(name=name, data=data):
                d = f.create_dataset(name, data.shape, dtype=data.dtype)
                d.attrs["kind"] = "global"
                d.attrs[CHECKSUM_ATTR] = sums[name]
                if rank0 and data.size:
                    d[...] = data
        else:
            def op(name=name, data=data, info=info):
                g = f.create_group(name)
                g.attrs["kind"] = "particles"
                boxes = _runs(info["positions"])
                for col, tail, dt in info["schema"]:
                    d = g.create_dataset(col, (info["total"],) + tuple(tail), dtype=np.dtype(dt))
                    d.attrs[CHECKSUM_ATTR] = sums[f"{name}/{col}"]
                    rows = data.get(col, np.zeros((0,) + tuple(tail), dt))[info["local_order"]]
                    _write_collective(d, rows, [((s,) + (0,) * len(tail), (n,) + tuple(tail))
                                                for s, n in boxes])
        steps.append(op)
    steps.append(lambda: _fault("h5", comm, step))
    for op in steps:
        try:
            op()
            err = None
        except Exception as exc:  # noqa: BLE001
            err = _describe(exc)
        _agree(comm, err, what)
    try:
        f.close()
        err = None
    except Exception as exc:  # noqa: BLE001
        err = _describe(exc)
    _agree(comm, err, what)
    time_s = float(run.sim.time)

    def finish():
        _fsync_path(path)
        _fsync_path(tmp, directory=True)
        old = None
        if final.exists():  # the same step again (e.g. a restart that ends where it began)
            old = root / f".{final.name}.del"
            os.rename(final, old)
        os.rename(tmp, final)
        _fsync_path(root, directory=True)
        info = {"step": step, "time": time_s, "file": STATE_FILE, "bytes": (final / STATE_FILE).stat().st_size,
                "version": parlbm.__version__}
        _write_text_durably(final / MARKER, json.dumps(info) + "\n")
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        _prune(root, keep_step=step)
        return str(final)

    return _on_root(comm, finish, what)


def _prune(root, keep_step, keep=None):
    """Remove complete checkpoints beyond the newest ``keep`` (never ``keep_step``)."""
    keep = KEEP if keep is None else keep
    complete = [(s, p) for s, p, c in list_checkpoints(root) if c]
    newest = {s for s, _ in (complete[-keep:] if keep > 0 else [])} | {keep_step}
    for s, p in complete:
        if s not in newest:
            trash = root / f".{p.name}.del"
            os.rename(p, trash)  # atomic: never a half-deleted folder that looks complete
            shutil.rmtree(trash, ignore_errors=True)
    # Incomplete folders older than the newest complete one are leftovers of crashes.
    if complete:
        for s, p, c in list_checkpoints(root):
            if not c and s < complete[-1][0]:
                shutil.rmtree(p, ignore_errors=True)


_GIT = []


def _git_revision():
    if not _GIT:
        from parlbm.output import git_revision

        _GIT.append(git_revision())
    return _GIT[0]


def _root_attrs(run):

    sched = {name: {"kind": s.kind, "interval": s.interval, "last": s._last}
             for name, s in getattr(run, "schedules", {}).items() if s.kind != "wall"}
    last_series = getattr(run, "_last_series", (0,))[0]
    return {
        "format": FORMAT,
        "step": np.int64(run.sim.step),
        "time": float(run.sim.time),
        "dt": float(run.units.dt),
        "version": parlbm.__version__,
        "git_revision": _git_revision() if run.comm.Get_rank() == 0 else "",
        "scene": _scene_json(run.scene.raw),
        "lattice": json.dumps(run.units.to_dict(), sort_keys=True, default=_json_default),
        "ranks": np.int64(run.comm.Get_size()),
        "process_grid": np.asarray(run.grid.dims, dtype=np.int64),
        "schedules": json.dumps(sched, sort_keys=True),
        "last_series_step": np.int64(last_series),
        "created_unix": float(_time.time()),
    }


def _set_attrs(f, attrs):
    for k, v in attrs.items():
        f.attrs[k] = v


# --------------------------------------------------------------------------- read

def read_attrs(path) -> dict:
    """Root attributes of a checkpoint folder's state file (serial)."""
    import h5py

    with h5py.File(Path(path) / STATE_FILE, "r") as f:
        return {k: (v.item() if isinstance(v, np.generic) else v) for k, v in f.attrs.items()}


def check_scene(path, scene):
    """CheckpointError unless the checkpoint was written for ``scene`` (resolved scene,
    ignoring IGNORED_SCENE_KEYS). Serial."""
    stored = json.loads(read_attrs(path)["scene"])
    diff = scene_differences(stored, scene.raw)
    if diff:
        shown = ", ".join(f"{k} = {a!r} in the checkpoint, {b!r} now" for k, a, b in diff[:3])
        more = f" and {len(diff) - 3} more" if len(diff) > 3 else ""
        raise CheckpointError(f"--restart {path}: the checkpoint is from a different scene ({shown}{more})")


def read_checkpoint(path, run) -> int:
    """Load the checkpoint folder ``path`` into a freshly built ``run`` (any rank count and
    process grid), then ``run.restored()``; returns the step.  COLLECTIVE."""
    import h5py

    comm = run.comm
    path = Path(path)
    what = f"reading checkpoint {path} failed"

    def check():
        why = damage(path)
        if why is not None:
            raise CheckpointError(f"--restart {path}: the checkpoint is {why}; use an older one")
        check_scene(path, run.scene)

    _on_root(comm, check, what)
    plan, err = _local_plan(run)  # what this run expects: names, kinds, component shapes
    _agree(comm, err, what)
    f = None
    try:
        f = h5py.File(path / STATE_FILE, "r", driver="mpio", comm=comm)
        err = None
    except Exception as exc:  # noqa: BLE001
        err = _describe(exc)
    _agree(comm, err, f"--restart {path}: the checkpoint is damaged or truncated: {STATE_FILE} cannot be opened")
    sums = []  # (dataset, stored checksum, partial checksum, kind) to verify
    try:
        state, attrs, err = {}, {k: f.attrs[k] for k in f.attrs}, None
        stored = []
        f.visititems(lambda n, o: stored.append(n) if "kind" in o.attrs else None)
        expected = [n for n, _, _, _ in plan]
        missing, extra = sorted(set(expected) - set(stored)), sorted(set(stored) - set(expected))
        if missing or extra:
            raise CheckpointError(f"{what}: state entries differ from this build's (missing {missing}, "
                                  f"unknown {extra})")
        gshape = tuple(int(n) for n in run.grid.global_shape)
        for name, kind, data, _ in plan:
            obj = f[name]
            if obj.attrs["kind"] != kind:
                raise CheckpointError(f"{what}: state {name!r} is {obj.attrs['kind']!r}, expected {kind!r}")
            if kind == "field":
                comps = data.shape[:-3]
                if obj.shape != comps + gshape:
                    raise CheckpointError(f"{what}: state {name!r} has shape {obj.shape}, expected "
                                          f"{comps + gshape}")
                sel = (slice(None),) * len(comps) + run.sub.global_slices()
                block = obj[sel]
                if CHECKSUM_ATTR in obj.attrs:
                    sums.append((name, obj.attrs[CHECKSUM_ATTR], partial_checksum(
                        "field", block, tuple(int(v) for v in run.sub.start), gshape), "field"))
                state[name] = (kind, block.astype(data.dtype, copy=False))
            elif kind == "global":
                state[name] = (kind, obj[()])
                if CHECKSUM_ATTR in obj.attrs:
                    sums.append((name, obj.attrs[CHECKSUM_ATTR], partial_checksum("global", state[name][1]), "whole"))
            else:
                cols = {col: d[()] for col, d in obj.items()}
                for col, d in obj.items():
                    if CHECKSUM_ATTR in d.attrs:
                        sums.append((f"{name}/{col}", d.attrs[CHECKSUM_ATTR], partial_checksum(
                            "particles", cols[col], positions=np.arange(len(cols[col]))), "whole"))
                state[name] = (kind, cols)
    except Exception as exc:  # noqa: BLE001
        err = str(exc) if isinstance(exc, CheckpointError) else \
            f"--restart {path}: the checkpoint is damaged: {STATE_FILE} cannot be read ({_describe(exc)})"
    errs = [e for e in comm.allgather(err) if e]
    try:
        f.close()
    except Exception:  # noqa: BLE001
        pass
    if errs:
        raise CheckpointError(errs[0])
    # every rank read the same datasets: sum the fields' partial checksums over the ranks
    parts = [p if k == "field" else 0 for _, _, p, k in sums]
    total = [sum(v) for v in zip(*comm.allgather(parts))] if comm.Get_size() > 1 else parts
    for (name, stored, p, k), t in zip(sums, total):
        got = _hex(t if k == "field" else p)
        if str(stored) != got:
            raise CheckpointError(f"--restart {path}: the checkpoint is damaged: dataset {name} does not match "
                                  f"its checksum (recorded {stored}, read {got}); use an older checkpoint")
    step = int(attrs["step"])
    err = None
    try:
        run.load_state(state)
    except Exception as exc:  # noqa: BLE001
        err = _describe(exc)
    _agree(comm, err, what)
    run.restored()
    run.sim.step = step
    sched = json.loads(attrs["schedules"])
    for name, s in getattr(run, "schedules", {}).items():
        got = sched.get(name)
        if got and got["kind"] == s.kind:
            _restore_schedule(s, got["last"])
    if hasattr(run, "_last_series"):
        run._last_series = (int(attrs["last_series_step"]), _time.perf_counter(), run.compute_seconds)
    run.last_checkpoint = (step, str(path))
    return step


def _restore_schedule(s, last):
    """Set a schedule's state; keep it through the reset of the next Simulation.run()."""
    s._last = last

    def reset(sim, _s=s):
        del _s.reset  # one shot: later runs reset as usual

    s.reset = reset


# --------------------------------------------------------------------------- restart of a run

class Restart:
    """What main_run needs between resolving --restart and building the Run."""

    def __init__(self, path, step, rows, backup, out):
        self.path, self.step, self.rows, self.backup, self.out = path, step, rows, backup, out


def begin_restart(comm, path, scene, out_dir) -> Restart:
    """Resolve ``--restart path``, check it matches ``scene``, collect the series rows up to
    its step (the Run's SeriesWriter truncates series.csv; :func:`finish_restart` writes them
    back) and remove snapshots written after it.  ``out_dir`` None: the run directory of the
    checkpoint (DIR of DIR/checkpoints/NNNNNNNN).  Call BEFORE building the Run.  COLLECTIVE."""

    def work():
        ckpt = resolve(path)
        check_scene(ckpt, scene)
        step = int(read_attrs(ckpt)["step"])
        src = ckpt.parent.parent  # DIR of DIR/checkpoints/NNNNNNNN
        out = Path(out_dir) if out_dir is not None else src
        rows = []
        backup = out / "series.csv.restart"
        for cand in (out / "series.csv.restart", src / "series.csv.restart", src / "series.csv"):
            if cand.exists():  # a .restart copy is left by a restart that died before finishing
                with open(cand, newline="", encoding="utf-8") as fh:
                    rows = [r for r in csv.DictReader(fh) if r.get("step") and int(r["step"]) <= step]
                if cand.name == "series.csv" and cand.parent == out:
                    shutil.copyfile(cand, backup)
                break
        snaps = out / "snapshots"
        if snaps.is_dir():
            for p in snaps.iterdir():
                m = re.match(r"^(\d{8,})\.h5(\.tmp)?$", p.name)
                if m and int(m.group(1)) > step:
                    p.unlink()
        return str(ckpt), step, rows, str(backup), str(out)

    return Restart(*_on_root(comm, work, f"--restart {path}"))


def finish_restart(run, restart: Restart) -> int:
    """Load the checkpoint into the freshly built ``run`` and put back the series rows up
    to its step.  COLLECTIVE."""
    step = read_checkpoint(restart.path, run)
    if getattr(run, "series", None) is not None:
        for row in restart.rows:
            run.series.append({k: v for k, v in row.items() if k in run.series.columns})
    _on_root(run.comm, lambda: Path(restart.backup).unlink(missing_ok=True), "restart")
    return step


# --------------------------------------------------------------------------- stopping

class StopRequest:
    """SIGTERM / SIGUSR1 handlers that only set a flag, and the wall-time limit.

    After every step the Run asks :meth:`due`; when due, :meth:`check` makes every rank
    agree with one small Allreduce and returns the reason to stop or None.  The interval
    adapts so that a check comes about every CHECK_SECONDS of stepping (measured cost of a
    check: ~15 us on 2 ranks here, ~1 us on 1), agreed by all ranks in that same Allreduce.
    """

    SIGNALS = ("SIGTERM", "SIGUSR1", "SIGINT")
    EXIT_CODES = {"SIGINT": 130}  # a stop by Ctrl-C exits 128 + SIGINT, as a shell expects
    last = None  # the StopRequest installed last (the command line reads its exit code)
    CHECK_SECONDS = 0.02  # stepping time between two checks (the delay of a stop)
    MAX_EVERY = 1000
    EXIT_SECONDS = 1.0  # kept free for the exit after the last checkpoint (MPI finalize)

    def __init__(self, wall_time=None, wall_start=None):
        self.received = None
        self.wall_time = wall_time
        self.wall_start = process_start() if wall_start is None else wall_start
        self.previous = {}
        self.every = 1
        self.per_step = 0.0
        self._last = None  # (step, monotonic time) of the last check
        self._buf = np.zeros(3, dtype=np.int64)
        self._out = np.zeros(3, dtype=np.int64)
        self.reason = None  # the stop reason every rank agreed on (check)
        self.interrupts = 0

    @property
    def exit_code(self) -> int:
        """Exit code of a run stopped by this request: 130 after Ctrl-C (SIGINT), else 0."""
        return self.EXIT_CODES.get(self.reason, 0)

    def install(self):
        StopRequest.last = self
        for name in self.SIGNALS:
            sig = getattr(signal, name)
            self.previous[sig] = signal.signal(sig, self._handler)
            # Restart interrupted system calls (SA_RESTART): a signal arriving during a
            # write of MPI-IO/HDF5 must not turn into an I/O error.
            signal.siginterrupt(sig, False)
        return self

    def uninstall(self):
        for sig, old in self.previous.items():
            signal.signal(sig, old)
        self.previous = {}

    def _handler(self, signum, frame):
        name = signal.Signals(signum).name
        if name == "SIGINT":
            self.interrupts += 1
            if self.interrupts > 1:  # a second Ctrl-C: end now, no checkpoint
                os.write(2, b"second interrupt (SIGINT): stopping at once, without a checkpoint\n")
                os._exit(130)
        if self.received is None:
            self.received = name

    def margin(self, run):
        """Seconds kept free before the wall-time limit: 2x the checkpoint time (the last
        one measured, or estimated before the first one), the steps until the next check
        plus 3, and EXIT_SECONDS."""
        ck = getattr(run, "checkpoint_seconds", None)
        if not ck:  # before the first checkpoint: 0.2 s + this rank's state at 100 MB/s
            nbytes = run.fluid.F.nbytes / 2 if run.fluid is not None else 1e6
            ck = 0.2 + nbytes / 100e6
        return 2.0 * ck + (self.every + 3) * self.per_step + self.EXIT_SECONDS

    def due(self, step) -> bool:
        """True when check() must be called after this step (the same on every rank)."""
        return self._last is None or step - self._last[0] >= self.every

    def check(self, run):
        """The agreed reason to stop ("SIGTERM", "SIGUSR1", "wall time") or None. COLLECTIVE."""
        from mpi4py import MPI

        now, step = _time.monotonic(), int(run.sim.step)
        if self._last is not None and step > self._last[0]:
            self.per_step = (now - self._last[1]) / (step - self._last[0])
        self._last = (step, now)
        every = self.MAX_EVERY if self.per_step <= 0 else int(self.CHECK_SECONDS / self.per_step)
        self._buf[0] = 0 if self.received is None else 1 + self.SIGNALS.index(self.received)
        self._buf[1] = 0
        if self.wall_time is not None:
            self._buf[1] = now - self.wall_start + self.margin(run) >= self.wall_time
        self._buf[2] = -min(max(every, 1), self.MAX_EVERY) if self.per_step > 0 else -1
        if run.comm.Get_size() > 1:
            run.comm.Allreduce(self._buf, self._out, op=MPI.MAX)
        else:
            self._out[:] = self._buf
        self.every = int(-self._out[2])  # the smallest proposal
        if self._out[0]:
            self.reason = self.SIGNALS[int(self._out[0]) - 1]
            return self.reason
        if self._out[1]:
            return "wall time"
        return None


def process_start():
    """time.monotonic() value at which this process started (Linux /proc; else now)."""
    try:
        with open("/proc/self/stat") as fh:
            ticks = int(fh.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/uptime") as fh:
            uptime = float(fh.read().split()[0])
        age = uptime - ticks / os.sysconf("SC_CLK_TCK")
        return _time.monotonic() - max(age, 0.0)
    except (OSError, ValueError, IndexError):
        return _time.monotonic()


# --------------------------------------------------------------------------- fault injection

def _fault(where, comm, step):
    """Testing hook: PARLBM_CHECKPOINT_FAULT="RANK:WHERE[:STEP]" raises an I/O error on that
    rank while writing a checkpoint (WHERE = open: the collective open returned an error on that rank only; h5: after the
    data were written), at the given step or any."""
    spec = os.environ.get("PARLBM_CHECKPOINT_FAULT")
    if not spec:
        return
    parts = spec.split(":")
    if int(parts[0]) != comm.Get_rank() or parts[1] != where:
        return
    if len(parts) > 2 and int(parts[2]) != step:
        return
    raise OSError(errno.ENOSPC, "No space left on device (fault injected by PARLBM_CHECKPOINT_FAULT)")
