"""Command line: python -m parlbm {run,check,study,bench,inspect,plot,report,jobscript} ...

Every command runs under `guarded`, which turns an exception on any rank into a prompt end
of the whole MPI job with that rank's message (MPI_Abort), so a failure never hangs.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
import traceback


def _comm():
    from mpi4py import MPI

    return MPI.COMM_WORLD


def _report_and_abort(exc: BaseException) -> int:
    """Print exc once and end the job. Collective errors (every rank raises the same
    scene error) print once from rank 0; an error on one rank only prints from that rank."""
    from parlbm.errors import UserError

    comm = _comm()
    rank, size = comm.Get_rank(), comm.Get_size()
    user = isinstance(exc, UserError)
    code = exc.exit_code if user else 1
    if size > 1 and rank != 0:
        # If rank 0 failed the same way, its Abort ends us before we print a duplicate.
        time.sleep(0.5)
    prefix = "" if size == 1 else f"[rank {rank}] "
    if user:
        print(f"{prefix}{exc}", file=sys.stderr, flush=True)
    else:
        print(f"{prefix}error: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        traceback.print_exc(file=sys.stderr)
        sys.stderr.flush()
    if size > 1:
        time.sleep(0.2)  # let the launcher forward the message before the job is torn down
        comm.Abort(code)
    return code


def guarded(func, *args) -> int:
    try:
        return int(func(*args) or 0)
    except SystemExit as exc:  # argparse errors and explicit exits
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
        if code != 0 and _comm().Get_size() > 1:
            _comm().Abort(code)
        return code
    except KeyboardInterrupt:  # Ctrl-C outside a run's stepping (start-up): no traceback
        print(f"{_prefix()}interrupted (SIGINT)", file=sys.stderr, flush=True)
        if _comm().Get_size() > 1:
            _comm().Abort(INTERRUPTED)
        return INTERRUPTED
    except BaseException as exc:  # noqa: BLE001 - any failure must end every rank
        return _report_and_abort(exc)


INTERRUPTED = 130  # 128 + SIGINT


def _prefix():
    comm = _comm()
    return "" if comm.Get_size() == 1 else f"[rank {comm.Get_rank()}] "


def build_parser() -> argparse.ArgumentParser:
    from parlbm import __version__

    p = argparse.ArgumentParser(prog="parlbm", description="Distributed LBM-DEM solver for debris flows")
    p.add_argument("--version", action="version", version=f"parlbm {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="run a scene")
    r.add_argument("scene")
    r.add_argument("--out", default=None, help="output directory (default: runs/<scene name>)")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a scene key (TOML value)")
    r.add_argument("--restart", default=None, help="checkpoint folder to restart from")
    r.add_argument("--steps", type=int, default=None, help="stop after this many steps (testing)")
    r.add_argument("--quiet", action="store_true", help="no progress lines")
    r.add_argument("--wall-time", type=float, default=None, metavar="SECONDS",
                   help="checkpoint and stop cleanly before this many seconds of wall time")

    i = sub.add_parser("inspect", help="summary of a run directory")
    i.add_argument("dir")

    pl = sub.add_parser("plot", help="PNG plots of series columns and snapshot field slices")
    pl.add_argument("dir")
    pl.add_argument("--series", default=None, metavar="COLUMN[,COLUMN]", help="series.csv columns against time")
    pl.add_argument("--field", default=None, metavar="NAME", help="snapshot field to show as a slice")
    pl.add_argument("--slice", default=None, metavar="AXIS=VALUE", help="plane of the slice, e.g. z=0.01 (m)")
    pl.add_argument("--step", type=int, default=None, help="snapshot step (default: the last)")
    pl.add_argument("--out", required=True, metavar="FILE.png")

    rp = sub.add_parser("report", help="PNG plots and summary.md of a finished or checkpointed run (DIR/report/)")
    rp.add_argument("dir")
    rp.add_argument("--out", default=None, metavar="FOLDER", help="where to write them (default: DIR/report)")

    js = sub.add_parser("jobscript", help="a SLURM job script for a scene (printed, or written with -o)")
    js.add_argument("scene")
    js.add_argument("--nodes", required=True, metavar="N")
    js.add_argument("--tasks-per-node", required=True, metavar="M")
    js.add_argument("--time", required=True, metavar="HH:MM:SS", help="wall-time limit of each job")
    js.add_argument("--cpus-per-task", default="1", metavar="C", help="cores per rank: NUMBA_NUM_THREADS (default 1)")
    js.add_argument("--kind", default=None, choices=("batch", "array", "chain"),
                    help="batch (default), array (one job per value of --array) or chain (segments after each other)")
    js.add_argument("--array", default=None, metavar="KEY=V1,V2,...", help="a scene key and its values (kind array)")
    js.add_argument("--segments", default="3", metavar="K", help="jobs in a chain (kind chain; default 3)")
    js.add_argument("--partition", default=None, metavar="P")
    js.add_argument("--account", default=None, metavar="A")
    js.add_argument("--out", default=None, metavar="DIR", help="run directory (default: runs/<scene name>)")
    js.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a scene key")
    js.add_argument("--signal-seconds", default=None, metavar="S",
                    help="seconds before the limit at which the job checkpoints (default: 5%% of --time, 60 to 600)")
    js.add_argument("--mpi", default="pmi2", metavar="PLUGIN", help="srun --mpi plugin (default pmi2; none to omit)")
    js.add_argument("--job-name", default=None, metavar="NAME")
    js.add_argument("-o", "--output", default=None, metavar="FILE", help="write the script here instead of printing it")

    c = sub.add_parser("check", help="lattice parameters and stability verdict; no run")
    c.add_argument("scene")
    c.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    c.add_argument("--ranks", type=int, default=None, metavar="N",
                   help="rank count of the run to check (process grid, memory per rank; default: the ranks "
                        "check runs on)")
    c.add_argument("--ranks-per-node", type=int, default=None, metavar="M",
                   help="ranks sharing one node's memory (default: the launcher's figure, else all N)")
    c.add_argument("--out", default=None, metavar="DIR", help="check that the output folder can be written")

    st = sub.add_parser("study", help="speed against accuracy: run a scene for each value of the varied keys")
    st.add_argument("scene")
    st.add_argument("--vary", action="append", default=[], metavar="KEY=V1,V2,...",
                    help="a scene key and its values (TOML); several --vary combine as their product")
    st.add_argument("--zip", action="store_true",
                    help="vary the keys together, value by value, instead of their product")
    st.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a key in every run")
    st.add_argument("--metric", default="max_velocity", metavar="COLUMN[:final|max|min|mean|at=T]",
                    help="series.csv column and reducer (default: max_velocity:final), or "
                         "field:NAME[.x|.y|.z][:max|min|mean] over the liquid cells of the last snapshot")
    st.add_argument("--reference", type=float, default=None, metavar="VALUE",
                    help="the exact value of the metric: errors are against it")
    st.add_argument("--tolerance", default="5%", metavar="REL", help="relative error accepted (default 5%%)")
    st.add_argument("--ranks", type=int, default=1, metavar="N", help="ranks of each run (mpiexec -n N)")
    st.add_argument("--cost", default="core_seconds", choices=("core_seconds", "wall_seconds", "step_seconds"),
                    help="what a run costs, for the Pareto front and the recommendation (default core_seconds)")
    st.add_argument("--timeout", type=float, default=None, metavar="SECONDS", help="wall-time limit of each run")
    st.add_argument("--rerun-failed", action="store_true", help="run the failed runs of an earlier study again")
    st.add_argument("--out", default=None, metavar="DIR", help="study folder (default: runs/study-<scene name>)")

    b = sub.add_parser("bench", help="measure memory bandwidth and MLUPS (lbm) or snapshot write bandwidth (io)")
    b.add_argument("suite", nargs="?", choices=("lbm", "io"), default="lbm",
                   help="lbm (default): MLUPS of the solver; io: snapshot write MB/s")
    b.add_argument("--size", type=int, default=None, help="cube edge in cells (lbm: 128, io: 256)")
    b.add_argument("--steps", type=int, default=40)
    b.add_argument("--quick", action="store_true", help="small sizes, for a smoke test")
    b.add_argument("--only", default=None, help="comma list of cases to run")
    b.add_argument("--balance", default=None, metavar="TABLE",
                   help='lbm: parallel.balance of the case balance_on (default "{ every = 100, threshold = 1.15 }")')
    b.add_argument("--dir", default="runs/bench-io", help="io: folder for the snapshot files (local disk)")
    b.add_argument("--json", default=None,
                   help="where to write the JSON result (bench-results/bench.json, io: bench-results/io.json)")
    return p


def _inject_fault(command: str):
    """Testing hook: PARLBM_FAULT="RANK:KIND" makes rank RANK fail at start-up with a scene
    error (KIND = scene) or an unexpected exception (KIND = error), while the other ranks go
    on into collective calls. Used by the tests of prompt job termination."""
    spec = os.environ.get("PARLBM_FAULT")
    if not spec:
        return
    rank, kind = spec.split(":")
    if _comm().Get_rank() != int(rank):
        return
    if kind == "scene":
        from parlbm.errors import SceneError

        raise SceneError("fluid.viscosity", -1.0, "must be > 0 (fault injected on this rank by PARLBM_FAULT)")
    raise RuntimeError(f"fault injected by PARLBM_FAULT during {command}")


def _dispatch(argv) -> int:
    args = build_parser().parse_args(argv)
    _inject_fault(args.command)
    if args.command == "check":
        from parlbm.check import main_check

        return main_check(args.scene, args.set, args.ranks, args.ranks_per_node, args.out)
    if args.command == "run":
        from parlbm.check import preflight_run
        from parlbm.checkpoint import StopRequest
        from parlbm.runner import main_run

        preflight_run(args)  # grid, memory, fluid cell, output folder: refused before allocating
        code = main_run(args)
        # a run stopped by Ctrl-C (SIGINT, agreed by every rank) exits 130, as a shell expects
        stop = StopRequest.last
        return stop.exit_code if code == 0 and stop is not None and stop.exit_code else code
    if args.command == "inspect":
        from parlbm.inspect import main_inspect

        return main_inspect(args)
    if args.command == "plot":
        from parlbm.plot import main_plot

        return main_plot(args)
    if args.command == "report":
        from parlbm.report import main_report

        return main_report(args)
    if args.command == "jobscript":
        from parlbm.jobscript import main_jobscript

        return main_jobscript(args)
    if args.command == "study":
        from parlbm.study import main_study

        return main_study(args)
    if args.command == "bench":
        if args.suite == "io":
            from parlbm.bench_io import main_bench_io

            args.size = args.size or 256
            args.json = args.json or "bench-results/io.json"
            return main_bench_io(args)
        from parlbm.bench import main_bench

        args.size = args.size or 128
        args.json = args.json or "bench-results/bench.json"
        if args.balance:  # the workers read it (bench.balance_setting)
            os.environ["PARLBM_BENCH_BALANCE"] = args.balance
        return main_bench(args)
    raise AssertionError(args.command)


def main(argv=None) -> int:
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    return guarded(_dispatch, sys.argv[1:] if argv is None else argv)
