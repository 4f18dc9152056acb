"""`python -m parlbm check SCENE [--set KEY=VALUE ...] [--ranks N]`: lattice parameters,
memory per rank and stability verdict; and the checks `parlbm run` makes before it allocates.

Every rank loads and checks the scene (same answer everywhere); only rank 0 prints.

:func:`preflight` is what `run` asks before it builds anything (the process grid against the
rank count, the memory per rank against the memory of the node, a fluid cell for a scene with
[fluid], a writable output folder); `check` asks the same questions for the rank count it is
told (``--ranks N``, default: the ranks it runs on) and prints the figures. A refusal is a
UserError (exit code 2, one line).
"""
from __future__ import annotations

import math
import os
import re

import numpy as np

from parlbm.errors import StabilityError, UserError
from parlbm.scene import load_scene
from parlbm.units import LatticeParams, assess, fmt_bytes, memory_estimate

# Environment variable: the memory (bytes, or with a unit: 512MB, 2GB, 1.5GiB) the job may use
# on one node, when the machine's own figure is not the one that counts (tests, shared nodes).
MEMORY_ENV = "PARLBM_MEMORY_LIMIT"
FLUID_SCAN_CELLS = 4_000_000  # cells evaluated at a time when looking for a fluid cell


def _rank() -> int:
    try:
        from mpi4py import MPI
    except ImportError:  # pragma: no cover - mpi4py is a dependency; serial fallback
        return 0
    return MPI.COMM_WORLD.Get_rank()


def _size() -> int:
    try:
        from mpi4py import MPI
    except ImportError:  # pragma: no cover
        return 1
    return MPI.COMM_WORLD.Get_size()


# --------------------------------------------------------------------------- memory available

_UNITS = {"": 1, "b": 1, "kb": 1e3, "mb": 1e6, "gb": 1e9, "tb": 1e12, "kib": 2**10, "mib": 2**20, "gib": 2**30,
          "tib": 2**40, "k": 1e3, "m": 1e6, "g": 1e9, "t": 1e12}


def parse_bytes(text) -> int:
    """"2GB", "512 MiB", "1e9" -> bytes (ValueError otherwise)."""
    m = re.fullmatch(r"\s*([0-9.eE+]+)\s*([A-Za-z]*)\s*", str(text))
    if not m or m.group(2).lower() not in _UNITS:
        raise ValueError(f"not a memory size: {text!r} (e.g. 2GB, 512MiB, 1e9)")
    return int(float(m.group(1)) * _UNITS[m.group(2).lower()])


def _read(path):
    try:
        with open(path) as fh:
            return fh.read().strip()
    except OSError:
        return None


def available_memory():
    """(bytes, where the figure comes from, measured_now) of the memory this job may use on
    this node: the smallest of PARLBM_MEMORY_LIMIT, SLURM_MEM_PER_NODE, the cgroup's limit less
    its usage and MemAvailable of /proc/meminfo. measured_now: the figure is what is free now
    (so processes already running are not to be counted again). Not collective."""
    env = os.environ.get(MEMORY_ENV)
    if env:
        try:
            return parse_bytes(env), f"{MEMORY_ENV}={env}", False
        except ValueError as exc:
            raise UserError(f"{MEMORY_ENV}: {exc}") from None
    found = []
    slurm = os.environ.get("SLURM_MEM_PER_NODE")
    if slurm and slurm.isdigit() and int(slurm) > 0:
        found.append((int(slurm) * 2**20, f"SLURM_MEM_PER_NODE={slurm} MB", False))
    for limit_f, usage_f in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                             ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                              "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        lim, use = _read(limit_f), _read(usage_f)
        if lim and lim.isdigit() and int(lim) < 2**60:
            free = int(lim) - (int(use) if use and use.isdigit() else 0)
            found.append((max(free, 0), f"cgroup limit {fmt_bytes(int(lim))} less its usage", True))
            break
    mi = _read("/proc/meminfo")
    if mi:
        m = re.search(r"^MemAvailable:\s+(\d+)\s*kB", mi, re.M)
        if m:
            found.append((int(m.group(1)) * 1024, "MemAvailable of /proc/meminfo", True))
    if not found:
        return None, "unknown", False
    return min(found, key=lambda f: f[0])


def env_ranks_per_node():
    """Ranks per node as the launcher tells it (SLURM, MPICH hydra, Open MPI), or None."""
    for name in ("SLURM_NTASKS_PER_NODE", "MPI_LOCALNRANKS", "OMPI_COMM_WORLD_LOCAL_SIZE"):
        v = os.environ.get(name, "")
        m = re.match(r"^(\d+)", v)
        if m and int(m.group(1)) > 0:
            return int(m.group(1))
    return None


def memory_refusal(est, params, scene, node_ranks, limit, source, measured_now=False):
    """UserError when `node_ranks` ranks of `est` (units.MemoryEstimate) do not fit in `limit`
    bytes, else None. measured_now: the limit is what is free while the ranks run (their
    process memory, est.base, is already taken)."""
    if limit is None:
        return None
    per = est.per_rank - (est.base if measured_now else 0)
    need = node_ranks * per
    if need <= limit:
        return None
    arrays = est.persistent + est.transient
    fits = int(limit // per)  # ranks of this size that fit on a node
    room = limit / node_ranks - (0 if measured_now else est.base)  # per rank, for its arrays
    hints = []
    if room > 0:
        f = (room / arrays) ** (1.0 / 3.0) * 0.95
        dx = scene.domain.dx / f
        dx = float(f"{dx:.2g}") if float(f"{dx:.2g}") >= dx else float(f"{dx * 1.05:.2g}")
        hints.append(f"a coarser domain.dx (about {dx:g} m instead of {scene.domain.dx:g} m)")
        total = math.ceil(est.ranks * arrays / room)
        nodes = math.ceil(total / node_ranks)
        hints.append(f"more ranks over more nodes (about {total} ranks, {node_ranks} per node: {nodes} node(s))")
    else:
        hints.append(f"fewer ranks per node (each rank's process alone takes {fmt_bytes(est.base)})")
    where = f"{node_ranks} rank(s) on this node" if node_ranks > 1 else "1 rank on this node"
    return UserError(
        f"memory: the run needs {fmt_bytes(est.per_rank)} per rank on {est.ranks} rank(s) "
        f"({est.summary()}; process grid {list(est.dims)}, largest block {' x '.join(map(str, est.block))} cells), "
        f"{fmt_bytes(need)} for {where}, but only {fmt_bytes(limit)} are available ({source})"
        + (f"; {fits} such rank(s) would fit" if 0 < fits < node_ranks else "")
        + ": use " + " or ".join(hints))


# --------------------------------------------------------------------------- other refusals

def grid_estimate(scene, params, ranks):
    """units.memory_estimate for `ranks` ranks, or UserError when parallel.grid does not fit
    the rank count or the lattice."""
    dims = scene.parallel.grid
    if dims != "auto" and math.prod(dims) != ranks:
        raise UserError(
            f"parallel.grid = {list(dims)} has {math.prod(dims)} blocks but the job has {ranks} rank(s): "
            f"run it on {math.prod(dims)} ranks (mpiexec -n {math.prod(dims)}; `check --ranks {math.prod(dims)}`) "
            f'or set parallel.grid = "auto"')
    try:
        return memory_estimate(scene, params, ranks, dims)
    except ValueError as exc:
        what = f"parallel.grid = {list(dims)}" if dims != "auto" else f'parallel.grid = "auto" on {ranks} rank(s)'
        raise UserError(f"{what}: {exc} (lattice {' x '.join(map(str, params.shape))} cells): "
                        "use fewer ranks or another process grid") from None


def _bbox(region, size):
    """Bounding box (lo, hi) of a fill region (m), or the whole domain where not simple."""
    if region.shape == "box":
        return np.asarray(region.min, float), np.asarray(region.max, float)
    if region.shape == "sphere":
        c = np.asarray(region.center, float)
        return c - region.radius, c + region.radius
    return np.zeros(3), np.asarray(size, float)


def has_fluid_cell(scene, params) -> bool:
    """True when at least one cell centre is outside every obstacle (and, with
    [[fluid.fill]], inside a fill body): a scene with [fluid] has something to simulate.
    Scans the lattice in slabs and stops at the first such cell. Not collective."""
    from parlbm import geometry

    dx, shape = params.dx, params.shape
    up = int(np.argmax(np.abs(scene.domain.gravity))) if any(scene.domain.gravity) else 2
    fills = scene.fluid.fill
    boxes = [_bbox(r, scene.domain.size) for r in fills] if fills else [(np.zeros(3), np.asarray(scene.domain.size))]
    for lo, hi in boxes:
        a = [max(0, int(math.floor(lo[k] / dx))) for k in range(3)]
        b = [min(shape[k], int(math.ceil(hi[k] / dx)) + 1) for k in range(3)]
        if any(b[k] <= a[k] for k in range(3)):
            continue
        c = [(np.arange(a[k], b[k]) + 0.5) * dx for k in range(3)]
        step = max(1, FLUID_SCAN_CELLS // max(1, len(c[1]) * len(c[2])))
        for i in range(0, len(c[0]), step):
            X, Y, Z = np.ix_(c[0][i:i + step], c[1], c[2])
            free = np.ones(np.broadcast(X, Y, Z).shape, bool)
            for o in scene.obstacles:
                free &= ~geometry.contains(o.region, X, Y, Z, up_axis=up)
            if fills:
                inside = np.zeros_like(free)
                for r in fills:
                    inside |= geometry.contains(r, X, Y, Z, up_axis=up)
                free &= inside
            if free.any():
                return True
    return False


def fluid_refusal(scene, params):
    """UserError for a scene with [fluid] without a single fluid cell, else None."""
    if scene.fluid is None or has_fluid_cell(scene, params):
        return None
    if scene.fluid.fill:
        return UserError("fluid: no cell centre of the [[fluid.fill]] bodies lies outside the obstacles: "
                         "the run would have no liquid (fluid mass 0); move the fill or the obstacles")
    return UserError("fluid: the obstacles cover every cell of the domain: the run would have no fluid cell "
                     "(fluid mass 0); make the obstacles smaller or remove [fluid] for a dry run")


def output_refusal(out, create=True):
    """UserError when the output folder `out` cannot be written, else None. create: make it
    and write a probe file (what `run` does); else look at the nearest existing folder."""
    path = os.path.abspath(out)
    try:
        if create:
            os.makedirs(path, exist_ok=True)
            probe = os.path.join(path, f".parlbm-write-test-{os.getpid()}")
            with open(probe, "w") as fh:
                fh.write("ok\n")
            os.unlink(probe)
            return None
        p = path
        while not os.path.exists(p):
            p = os.path.dirname(p)
        if not os.path.isdir(p):
            raise NotADirectoryError(20, "Not a directory", p)
        if not os.access(p, os.W_OK | os.X_OK) or os.statvfs(p).f_flag & os.ST_RDONLY:
            raise PermissionError(13, "Permission denied (or a read-only file system)", p)
        return None
    except OSError as exc:
        why = exc.strerror or str(exc)
        at = f" ({exc.filename})" if exc.filename and os.path.abspath(str(exc.filename)) != path else ""
        return UserError(f"--out {out}: cannot write the output folder: {why}{at}; choose a folder you can write to")


def preflight(scene, comm, out_dir=None):
    """The refusals `run` makes before it allocates anything: the process grid against the
    ranks, the memory of every node (each rank's block summed over the ranks that share the
    node, against the node's available memory), a fluid cell, a writable output folder.
    Raises the same UserError on every rank. COLLECTIVE (over comm)."""
    params = LatticeParams.from_scene(scene)
    ranks = comm.Get_size()
    err = None
    try:
        est = grid_estimate(scene, params, ranks)
    except UserError as exc:
        est, err = None, str(exc)
    if err is None:
        from mpi4py import MPI

        node = comm.Split_type(MPI.COMM_TYPE_SHARED, key=comm.Get_rank())
        try:
            node_ranks = node.Get_size()
            node_rank = node.Get_rank()
        finally:
            node.Free()
        if node_rank == 0:
            limit, source, now = available_memory()
            refusal = memory_refusal(est, params, scene, node_ranks, limit, source, measured_now=now)
            err = str(refusal) if refusal else None
    if err is None and comm.Get_rank() == 0:
        refusal = fluid_refusal(scene, params)
        if refusal is None and out_dir is not None:
            refusal = output_refusal(out_dir, create=True)
        err = str(refusal) if refusal else None
    errs = [e for e in comm.allgather(err) if e]
    if errs:
        raise UserError(errs[0])
    return est


def preflight_run(args):
    """`parlbm run`'s checks before main_run builds the Run (see preflight). COLLECTIVE."""
    from mpi4py import MPI

    comm = MPI.COMM_WORLD
    scene = load_scene(args.scene, args.set)
    refusal = _unsupported(scene)
    if refusal is not None:
        raise refusal
    out = args.out if args.out else (None if args.restart else os.path.join("runs", scene.name))
    preflight(scene, comm, out)
    if comm.Get_rank() == 0 and scene.particles is not None and scene.particles.relaxed \
            and not getattr(args, "quiet", False):
        print(scene.particles.relaxed, flush=True)
    return scene


def _unsupported(scene):
    from parlbm.runner import unsupported

    return unsupported(scene)


# --------------------------------------------------------------------------- check

def memory_rows(est, scene) -> list[tuple[str, str]]:
    """Check-table rows: the memory of each phase per interior cell of the largest block and
    per particle it owns (every array the phase allocates, parlbm.phases; a test compares
    them with the arrays of a built run)."""
    from parlbm.units import particle_count

    cells = math.prod(est.block)
    ph = est.phases
    rows = []
    per_cell = [(k, v) for k, v in ph.items() if k != "granular"]
    if per_cell:
        rows.append(("memory per cell (B)", ", ".join(f"{k} {v / cells:.0f}" for k, v in per_cell)
                     + f"  (total {sum(v for _, v in per_cell) / cells:.0f})"))
    n = particle_count(scene)
    if "granular" in ph and n:
        owned = -(-n // est.ranks)
        rows.append(("memory per grain (B)", f"granular {ph['granular'] / owned:.0f}  ({owned} per rank)"))
    return rows


def report(scene, params: LatticeParams, verdicts, memory=None) -> list[str]:
    """The lines of the check table, the verdict lines and the final verdict.
    memory: (units.MemoryEstimate, ranks on the node, limit bytes or None, source) or None."""
    rows = [
        ("scene", scene.name),
        ("cells per axis", " x ".join(str(n) for n in params.shape)),
        ("total cells", f"{params.cells:,}"),
        ("dx (m)", f"{params.dx:g}"),
        ("dt (s)", f"{params.dt:.6g}  ({params.dt_source})"),
        ("steps to time.end", f"{params.steps}  (time.end = {scene.time.end:g} s)"),
        ("velocity scale U (m/s)", f"{params.velocity_scale:.4g}  ({params.velocity_source})"),
    ]
    if params.tau is not None:
        f = scene.fluid
        rows += [
            ("fluid", f"{f.rheology}, {f.collision}" + (", free surface" if scene.free_surface else "")),
            ("tau", f"{params.tau:.6g}"),
            ("lattice viscosity", f"{params.nu_lattice:.6g}"),
        ]
    else:
        rows.append(("fluid", "none (dry granular run)"))
    g = ", ".join(f"{x:.4g}" for x in params.gravity_lattice)
    rows += [
        ("lattice velocity", f"{params.u_lattice:.4g}"),
        ("lattice Mach", f"{params.mach:.4g}"),
        ("gravity (lattice)", f"[{g}]"),
    ]
    if memory is None:
        rows.append(("memory estimate (MB)", f"{params.memory_bytes / 1e6:.1f}  ({params.precision})"))
    else:
        est, node_ranks, limit, source = memory
        rows += [
            ("process grid", f"{list(est.dims)} on {est.ranks} rank(s), largest block "
                             f"{' x '.join(map(str, est.block))} cells"),
            ("memory estimate (MB)", f"{est.per_rank / 1e6:.1f} per rank  ({params.precision}; {est.summary()}, "
                                     f"process {fmt_bytes(est.base)})"),
            ("memory on a node (MB)", f"{node_ranks * est.per_rank / 1e6:.1f} for {node_ranks} rank(s), "
                                      + (f"{limit / 1e6:.1f} available ({source})" if limit else "available: unknown")),
        ]
        rows += memory_rows(est, scene)
    if scene.particles is not None:
        p = scene.particles
        rows.append(("particles", f"{len(p.groups)} group(s), {len(p.particles)} explicit"))
    width = max(len(k) for k, _ in rows)
    lines = [f"{k:<{width}}  {v}" for k, v in rows]
    if scene.particles is not None and scene.particles.relaxed:
        lines.append(f"note: {scene.particles.relaxed}")
    prefix = {"ok": "ok", "warn": "warning", "error": "error"}
    lines += [f"{prefix[v.level]}: {v.message}" for v in verdicts]
    levels = {v.level for v in verdicts}
    final = "UNSTABLE" if "error" in levels else "stable, with warnings" if "warn" in levels else "stable"
    lines.append(f"verdict: {final}")
    return lines


def main_check(scene_path, overrides=(), ranks=None, ranks_per_node=None, out=None) -> int:
    """Load the scene, print its lattice parameters, the memory per rank for `ranks` ranks
    (default: the ranks check runs on), and the verdicts (rank 0), return 0.

    Raises SceneError for a bad scene or override (exit code 2), UserError for what `run`
    would refuse (process grid, memory, no fluid cell, unwritable `out`; exit code 2) and
    StabilityError with the first error's message when a stability limit is broken (exit
    code 3). ranks_per_node: ranks sharing a node's memory (default: the launcher's figure,
    else all `ranks`). Not collective."""
    from parlbm.runner import unsupported

    scene = load_scene(scene_path, list(overrides or ()))
    refusal = unsupported(scene)
    if refusal is not None:  # the same verdict as `parlbm run`
        raise refusal
    params = LatticeParams.from_scene(scene)
    ranks = int(ranks) if ranks else _size()
    if ranks < 1:
        raise UserError(f"--ranks {ranks}: must be >= 1")
    est = grid_estimate(scene, params, ranks)
    node_ranks = int(ranks_per_node) if ranks_per_node else min(ranks, env_ranks_per_node() or ranks)
    if node_ranks < 1:
        raise UserError(f"--ranks-per-node {node_ranks}: must be >= 1")
    node_ranks = min(node_ranks, ranks)
    limit, source, _ = available_memory()
    refusal = memory_refusal(est, params, scene, node_ranks, limit, source)
    if refusal is None:
        refusal = fluid_refusal(scene, params)
    if refusal is None and out is not None:
        refusal = output_refusal(out, create=False)
    if refusal is not None:
        raise refusal
    verdicts = assess(params, scene)
    if _rank() == 0:
        print("\n".join(report(scene, params, verdicts, (est, node_ranks, limit, source))), flush=True)
    errors = [v for v in verdicts if v.level == "error"]
    if errors:
        raise StabilityError(errors[0].message)
    return 0
