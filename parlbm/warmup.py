"""`python -m parlbm.warmup`: compile the solver's numba kernels ahead of the first run.

numba compiles a kernel the first time it is called and keeps it in its on-disk cache
(`parlbm/kernels/__pycache__` for the solver's kernels, `~/.cache/parlbm/kernels` for those
generated per block shape). On a fresh installation the first free-surface run would spend
about 40 s compiling before its first step. tools/setup.sh runs this once: a few steps of
small scenes that between them call every kernel (fluid, walls, open faces, obstacles, free
surface, rheology, DEM spheres and clumps, the coupling with and without a free surface,
output and checkpoints), in two processes at
once on a machine with two cores or more. A run afterwards compiles only the stream-collide
kernels of its own block shape (a few seconds, once per shape).
"""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# Two groups of about equal compile time (the free-surface kernels are the largest).
GROUPS = (
    ["jobs/scenes/dam_break.toml", "jobs/scenes/slump.toml", "jobs/scenes/floating_sphere.toml"],
    ["tests/scenes/open_channel.toml", "tests/scenes/invariance.toml", "jobs/scenes/demo_channel.toml",
     "jobs/scenes/granular_tetra_barrier.toml", "jobs/scenes/granular_settling.toml",
     "jobs/scenes/settling_sphere.toml"],
)


def _run_group(scenes, workdir, threads):
    """Run each scene of the group for 2 steps, one after the other; the output of the first
    that fails, or None."""
    env = dict(os.environ, NUMBA_NUM_THREADS=str(threads))
    for k, scene in enumerate(scenes):
        path = os.path.join(ROOT, scene)
        if not os.path.exists(path):
            continue
        out = os.path.join(workdir, f"{os.path.basename(scene)[:-5]}_{k}")
        p = subprocess.run([sys.executable, "-m", "parlbm", "run", path, "--out", out, "--steps", "2", "--quiet"],
                           cwd=ROOT, env=env, capture_output=True, text=True)
        if p.returncode != 0:
            return f"{scene}: exit {p.returncode}\n{(p.stdout + p.stderr)[-3000:]}"
    return None


def main(argv=None) -> int:
    t0 = time.perf_counter()
    cores = os.cpu_count() or 1
    groups = GROUPS if cores >= 2 else [[s for g in GROUPS for s in g]]
    threads = max(1, cores // len(groups))
    with tempfile.TemporaryDirectory(prefix="parlbm-warmup-") as work, \
            ThreadPoolExecutor(len(groups)) as pool:  # one process per group at a time
        failed = [f for f in pool.map(lambda g: _run_group(g, work, threads), groups) if f]
    if failed:
        print("[warmup] compiling the kernels ahead failed (runs will compile them on first use):\n"
              + "\n".join(failed), file=sys.stderr, flush=True)
        return 1
    print(f"[warmup] kernels compiled into numba's cache in {time.perf_counter() - t0:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
