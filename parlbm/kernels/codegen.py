"""Generated D3Q19 stream-collide kernels, specialised to one block layout.

Why generated: LLVM vectorises the fused pull stream-collide only when every population
address is one base pointer plus a compile-time constant (so it can prove that the 19 reads
and 19 writes of one cell never overlap across iterations). Both population copies live in
one flat array F of length 2 * 19 * G (G, the copy stride: the cells of the ghosted block,
or more when the array is allocated at a capacity of z planes); copy `p` holds population q
of flat cell n at F[(p * 19 + q) * G + n]. A kernel depends on nx, ny and G only (`layout`):
the z planes of a block are a run-time bound. Cells are numbered with x fastest
(Fortran order of [i, j, k]: n = i + nx (j + ny k)), so runs of fluid cells follow the flow
direction of typical scenes (long in x, thin in z). Each parity (read copy 0 and write 1,
or the reverse) is its own kernel with constant offsets. Measured on the 2-core VM, 128^3:
runtime strides gave scalar code (~40 MLUPS fp64), constants give AVX code (60-69 fp64,
~150 fp32).

The source is written to a cache folder and imported, so numba's on-disk cache
(cache=True) makes the second run of the same layout free of compile time.
"""
from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
import tempfile

import numpy as np

from parlbm.lattice import C, PAIRS, W

_LOADED: dict = {}


def _cache_dir() -> str:
    d = os.environ.get("PARLBM_KERNEL_CACHE") or os.path.join(
        os.path.expanduser("~"), ".cache", "parlbm", "kernels"
    )
    os.makedirs(d, exist_ok=True)
    return d


def on_disk(dispatcher) -> bool:
    """Whether numba's on-disk cache holds a compiled version of `dispatcher` (an njit
    function with cache=True): its index file exists. True when that cannot be told."""
    try:
        return os.path.exists(dispatcher._cache._cache_file._index_path)
    except AttributeError:  # another numba's layout: assume compiled (only a message depends on it)
        return True


def cell_strides(shape) -> tuple[int, int, int]:
    """Flat-index strides (in cells) of i, j, k in a ghosted block: x fastest."""
    nx, ny, _ = (int(v) for v in shape)
    return 1, nx, nx * ny


def layout(shape, copy_cells=None) -> tuple[int, int, int]:
    """What a generated kernel is specialised to: (nx, ny, copy stride) of a ghosted block
    `shape`, the copy stride (cells between population copies q and q + 1 in F) being
    `copy_cells` (at least the block's cells; default: them). The number of z planes is not
    in it: blocks that differ only along z, the slowest axis, with the same copy stride (a
    population array allocated at a capacity of z planes), share their kernels, so a load
    balancer that moves z cuts compiles nothing (parlbm.balancer)."""
    nx, ny, nz = (int(v) for v in shape)
    G = nx * ny * nz if copy_cells is None else int(copy_cells)
    if G < nx * ny * nz:
        raise ValueError(f"copy stride {G} below the {nx * ny * nz} cells of block {nx} x {ny} x {nz}")
    return nx, ny, G


def _dot(q: int, v: tuple[str, str, str]) -> str:
    s = "".join(("+" if c == 1 else "-") + x for c, x in zip(C[q], v) if c != 0)
    return "(" + s + ")"


def _axis_sum(ax: int) -> str:
    pos = " + ".join(f"f{q}" for q in range(19) if C[q][ax] == 1)
    neg = " + ".join(f"f{q}" for q in range(19) if C[q][ax] == -1)
    return f"(({pos}) - ({neg}))"


def moments_lines(indent: str = "            ", g=("gx", "gy", "gz")) -> list[str]:
    """Kernel body lines: from the locals f0..f18, rho, the force rho g (Fx, Fy, Fz; `g`: the
    names of the acceleration), irho and the Guo velocity ux, uy, uz. The one definition of
    the moments every collision uses (bulk, rheology and interface kernels)."""
    out = [indent + "rho = " + " + ".join(f"f{q}" for q in range(19))]
    out += [f"{indent}F{v} = rho * {gv}" for v, gv in zip("xyz", g)]
    out.append(indent + "irho = 1.0 / rho")
    out += [f"{indent}u{v} = ({_axis_sum(ax)} + 0.5 * F{v}) * irho" for ax, v in enumerate("xyz")]
    return out


def pull_and_moments_lines(lay, src: int) -> list[str]:
    """Kernel body lines (12-space indent, cell index `n`): pull the 19 populations f0..f18
    of copy `src` with constant offsets, then moments_lines. Shared by the constant-tau and
    the rheology generators. `lay`: the layout (nx, ny, copy stride)."""
    G = lay[2]
    sx, sy, sz = cell_strides(lay)
    out = []
    for q in range(19):
        o = int(C[q][0] * sx + C[q][1] * sy + C[q][2] * sz)
        out.append(f"            f{q} = F[n + np.uint64({(src * 19 + q) * G - o})]")
    return out + moments_lines()


def next_run_prefetch_lines(lay, src: int, dst: int) -> list[str]:
    """Kernel body lines (8-space indent, in the loop over runs r of chunk c): prefetch every
    cache line the next run reads (19 pull streams of copy `src`) and writes (19 streams of
    copy `dst`), unless it starts within 8 cells of this run's end (the hardware prefetcher
    then already streams it: fluid boxes). Measured on the 2-core VM, 3-D dam break 256 x 64 x
    128 at step 200 (runs of 65 cells, 190 cells apart): stream-collide 26.8 -> 20.0 ns per
    cell; from the cache (the 128 tank) 5-10% slower, hence wants_prefetch. `lay`: layout."""
    G = lay[2]
    sx, sy, sz = cell_strides(lay)
    out = ["        if r + 1 < chunk[c + 1]:",
           "            m0 = np.uint64(run_start[r + 1])",
           "            if m0 > n0 + np.uint64(run_len[r] + 8):",
           "                for s in range(0, np.uint64(run_len[r + 1]) + np.uint64(7), 8):",
           "                    m = m0 + np.uint64(s)"]
    for q in range(19):
        o = int(C[q][0] * sx + C[q][1] * sy + C[q][2] * sz)
        out.append(f"                    prefetch_read(F, m + np.uint64({(src * 19 + q) * G - o}))")
    for q in range(19):
        out.append(f"                    prefetch_write(F, m + np.uint64({(dst * 19 + q) * G}))")
    return out


def collide_lines(G: int, dst: int, indent: str = "            ", rates=("omp", "omm", "sp", "sm"),
                  store=None) -> list[str]:
    """Kernel body lines: TRT collision with Guo forcing from the locals of moments_lines and
    the rates named by `rates` (omega+, omega-, and 1 - omega / 2 of each), written to copy
    `dst` at cell `n` (or where `store(q)`, source text, says). BGK is TRT with omega- =
    omega+. The one source of the collision: the constant-tau, rheology and free-surface
    interface kernels are generated from it, so a cell collides to the same bits whichever
    kernel takes it."""
    wp, wm, sp, sm = rates
    if store is None:
        store = lambda q: f"n + np.uint64({(dst * 19 + q) * G})"  # noqa: E731
    i = indent
    out = [f"{i}usq = 1.5 * (ux * ux + uy * uy + uz * uz)",
           f"{i}uF = ux * Fx + uy * Fy + uz * Fz"]
    w0 = float(W[0])
    out.append(f"{i}F[{store(0)}] = f0 - {wp} * (f0 - {w0!r} * rho * (1.0 - usq)) - {sp} * {3 * w0!r} * uF")
    for q, p in PAIRS:
        w = float(W[q])
        out += [f"{i}cu = {_dot(q, ('ux', 'uy', 'uz'))}",
                f"{i}cF = {_dot(q, ('Fx', 'Fy', 'Fz'))}",
                f"{i}cp = {wp} * (0.5 * (f{q} + f{p}) - {w!r} * rho * (1.0 + 4.5 * cu * cu - usq))",
                f"{i}cm = {wm} * (0.5 * (f{q} - f{p}) - {3 * w!r} * rho * cu)",
                f"{i}sP = {sp} * {w!r} * (9.0 * cu * cF - 3.0 * uF)",
                f"{i}sM = {sm} * {3 * w!r} * cF",
                f"{i}F[{store(q)}] = f{q} - cp - cm + sP + sM",
                f"{i}F[{store(p)}] = f{p} - cp + cm + sP - sM"]
    return out


def run_loop_lines(lay, src: int, dst: int, prefetch: bool, per_chunk=()) -> list[str]:
    """Kernel body lines: threads over the chunks of runs, the runs of a chunk (`per_chunk`:
    lines at the start of each chunk, 6-space indent), the next run's prefetch and the cells
    n of the run (the body goes at 12-space indent). Shared by the constant-tau and the
    rheology generators."""
    L = ["    for c in numba.prange(chunk.shape[0] - 1):", *per_chunk,
         "      for r in range(chunk[c], chunk[c + 1]):",
         "        n0 = np.uint64(run_start[r])"]
    if prefetch:
        L.extend(next_run_prefetch_lines(lay, src, dst))
    return L + ["        for t in range(np.uint64(run_len[r])):",
                "            n = n0 + t"]


def wrap_lines(lay, dst: int) -> list[str]:
    """Kernel body lines (8-space indent, after the cells of run r): the periodic images of
    the populations just written to copy `dst`, on the axes a where ``wrap[a]`` is 1 (periodic
    with this block alone along them). A cell on the last interior layer of such an axis
    writes its populations moving out through that side (c_q[a] = +1) into the ghost layer on
    the other side as well, and the first layer those with c_q[a] = -1; a cell on two or three
    such sides also writes the edge and corner images. These are the ghosts the halo
    exchange's copies within the block would write (decomposition.halo, `local`), written
    while the cell's cache lines are hot: the x faces are strided in memory (x fastest) and
    copying them cold cost 8% of a periodic 96^3 step. Cells outside the runs (solids) get no
    images: the wall links fill the ghost slots the kernels read. `lay`: the layout (nx, ny,
    copy stride); the block's ghosted z planes come at run time as ``wrap[3]`` (layout)."""
    nx, ny, G = lay
    N = (nx, ny)
    st = cell_strides(lay)
    out = ["        if wrap[0] | wrap[1] | wrap[2]:",
           f"            i0 = np.int64(n0 % np.uint64({nx}))",
           f"            row = np.int64(n0 // np.uint64({nx}))",
           f"            j = row % {ny}",
           f"            k = row // {ny}",
           f"            zo = np.uint64((wrap[3] - 2) * {nx * ny})",
           f"            ylo = wrap[1] == 1 and j == 1",
           f"            yhi = wrap[1] == 1 and j == {ny - 2}",
           f"            zlo = wrap[2] == 1 and k == 1",
           f"            zhi = wrap[2] == 1 and k == wrap[3] - 2",
           "            ln = np.int64(run_len[r])",
           "            stp = 1 if (ylo or yhi or zlo or zhi) else max(ln - 1, 1)",
           "            for t in range(0, ln, stp):",
           "                i = i0 + t",
           "                xlo = wrap[0] == 1 and i == 1",
           f"                xhi = wrap[0] == 1 and i == {nx - 2}",
           "                if xlo or xhi or ylo or yhi or zlo or zhi:",
           "                    n = n0 + np.uint64(t)"]
    for q in range(1, 19):
        axes = [a for a in range(3) if C[q][a] != 0]
        base = (dst * 19 + q) * G
        for m in range(1, 1 << len(axes)):
            sub = [a for b, a in enumerate(axes) if m >> b & 1]
            cond = " and ".join("xyz"[a] + ("hi" if C[q][a] > 0 else "lo") for a in sub)
            off = sum(int(C[q][a]) * (N[a] - 2) * st[a] for a in sub if a < 2)
            z = "" if 2 not in sub else (" - zo" if C[q][2] > 0 else " + zo")
            out += [f"                    if {cond}:",
                    f"                        F[n + np.uint64({base - off}){z}] = F[n + np.uint64({base})]"]
    return out


def _stream_collide_src(name: str, lay, src: int, dst: int, prefetch: bool) -> str:
    """TRT (BGK when omm == omp) with Guo forcing of the body acceleration g (force rho*g).

    Reads F copy `src` (post-collision, ghosts and solid slots filled), writes copy `dst`
    for the cells in the runs [run_start[r], run_start[r] + run_len[r]) of flat indices.
    """
    G = lay[2]
    L = [
        "@numba.njit(parallel=True, cache=True)",
        f"def {name}(F, run_start, run_len, chunk, wrap, omp, omm, gx, gy, gz):",
        f'    """Reads F[{src}-copy] at pull neighbours; writes F[{dst}-copy] of run cells and their',
        '    periodic images on the axes wrap[a] = 1 (codegen.wrap_lines; wrap[3]: the ghosted z',
        '    planes). Threads take chunks of runs [chunk[c], chunk[c+1]) holding about equal cell',
        '    counts."""',
        "    sp = 1.0 - 0.5 * omp",
        "    sm = 1.0 - 0.5 * omm",
    ]
    L.extend(run_loop_lines(lay, src, dst, prefetch))
    L.extend(pull_and_moments_lines(lay, src))
    L.extend(collide_lines(G, dst))
    L.extend(wrap_lines(lay, dst))
    return "\n".join(L) + "\n"


def module_source(lay, prefetch: bool = True) -> str:
    head = (
        '"""Generated by parlbm.kernels.codegen for the layout (nx, ny, copy stride) '
        f'{tuple(int(s) for s in lay)}. Do not edit."""\n'
        "import numba\nimport numpy as np\n\n"
        "from parlbm.kernels.prefetch import prefetch_read, prefetch_write\n\n\n"
    )
    return head + _stream_collide_src("stream_collide_01", lay, 0, 1, prefetch) + "\n\n" + _stream_collide_src(
        "stream_collide_10", lay, 1, 0, prefetch
    )


def last_level_cache_bytes() -> int:
    """Size of the CPU's last-level cache (Linux sysfs), 0 if unknown."""
    best = (0, 0)
    base = "/sys/devices/system/cpu/cpu0/cache"
    try:
        for d in os.listdir(base):
            if not d.startswith("index"):
                continue
            with open(os.path.join(base, d, "level")) as fh:
                level = int(fh.read())
            with open(os.path.join(base, d, "size")) as fh:
                txt = fh.read().strip()
            mult = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30}.get(txt[-1:], 1)
            size = int(txt.rstrip("KMG")) * mult
            best = max(best, (level, size))
    except (OSError, ValueError):
        return 0
    return best[1]


def wants_prefetch(population_bytes: int) -> bool:
    """Whether the stream-collide kernels should prefetch the next run
    (next_run_prefetch_lines): when the populations of all ranks (population_bytes) do not
    fit the last-level cache, or its size is unknown. From the cache the prefetches cost
    5-10% (3-D dam break 128 x 32 x 64 on the 2-core VM, 82 MB in a 480 MB cache)."""
    llc = last_level_cache_bytes()
    return llc == 0 or population_bytes > llc


def load_generated(modname: str, src: str):
    """Import generated kernel source `src` as module `modname` from the kernel cache folder
    (written once, atomically: ranks may race to write the same file), so that numba's
    on-disk cache (cache=True) finds it compiled on the next run."""
    path = os.path.join(_cache_dir(), modname + ".py")
    if not os.path.exists(path):
        fd, tmp = tempfile.mkstemp(dir=_cache_dir(), suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            fh.write(src)
        os.replace(tmp, path)
    spec = importlib.util.spec_from_file_location(modname, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[modname] = mod
    spec.loader.exec_module(mod)
    return mod


def stream_collide_kernels(lay, prefetch: bool = True):
    """(kernel reading copy 0 -> writing copy 1, kernel 1 -> 0) for a layout (nx, ny, copy
    stride: see layout); `prefetch`: with next_run_prefetch_lines (see wants_prefetch)."""
    lay = tuple(int(s) for s in lay)
    key = lay + (bool(prefetch),)
    if key in _LOADED:
        return _LOADED[key]
    src = module_source(lay, prefetch)
    h = hashlib.sha1()
    for path in (__file__, os.path.join(os.path.dirname(__file__), "prefetch.py")):
        with open(path, "rb") as fh:
            h.update(fh.read())
    tag = hashlib.sha1(src.encode()).hexdigest()[:10]
    mod = load_generated(f"parlbm_sc_{lay[0]}_{lay[1]}_g{lay[2]}_{h.hexdigest()[:10]}_{tag}", src)
    _LOADED[key] = (mod.stream_collide_01, mod.stream_collide_10)
    return _LOADED[key]
