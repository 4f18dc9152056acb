"""`python -m parlbm jobscript SCENE --nodes N --tasks-per-node M --time HH:MM:SS ...`: a SLURM
job script rendered from the templates in jobs/slurm/ (docs/slurm.md).

Kinds: ``batch`` (jobs/slurm/batch.sbatch: one run that checkpoints on USR1 before its time
limit and continues from the newest checkpoint when submitted again or requeued), ``array``
(jobs/slurm/array.sbatch: one run per value of ``--array KEY=V1,V2,...``) and ``chain``
(jobs/slurm/chain.sh: a login-node script that submits the batch script K times with
``--dependency=afterok``). NUMBA_NUM_THREADS is set to the cores per task. Bad input is refused
with a one-line message (UserError, exit code 2) before anything is written.
"""
from __future__ import annotations

import os
import re
import shlex
import sys
from pathlib import Path

from parlbm.errors import UserError

TEMPLATES = Path(__file__).resolve().parent.parent / "jobs" / "slurm"
FILES = {"batch": "batch.sbatch", "array": "array.sbatch", "chain": "chain.sh"}
_PLACEHOLDER = re.compile(r"\{\{([A-Z_]+)\}\}")
_TIME = re.compile(r"^(?:(\d+)-)?(\d{1,3}):(\d{2}):(\d{2})$")
_NAME = re.compile(r"^[A-Za-z0-9_.,+-]+$")


def parse_time(text) -> int:
    """Seconds of a SLURM time limit [D-]HH:MM:SS; UserError otherwise."""
    m = _TIME.match(str(text).strip())
    if not m:
        raise UserError(f"jobscript: --time {text}: must be HH:MM:SS or D-HH:MM:SS (e.g. 02:00:00)")
    d, h, mi, s = (int(g) if g else 0 for g in m.groups())
    if mi >= 60 or s >= 60:
        raise UserError(f"jobscript: --time {text}: minutes and seconds must be below 60")
    total = ((d * 24 + h) * 60 + mi) * 60 + s
    if total <= 0:
        raise UserError(f"jobscript: --time {text}: must be longer than 0")
    return total


def _count(name, text, low=1) -> int:
    try:
        v = int(str(text))
    except ValueError:
        raise UserError(f"jobscript: {name} {text}: must be a whole number >= {low}") from None
    if v < low:
        raise UserError(f"jobscript: {name} {text}: must be a whole number >= {low}")
    return v


def _word(name, text):
    if text is None:
        return None
    if not _NAME.match(str(text)):
        raise UserError(f"jobscript: {name} {text!r}: only letters, digits and _ . , + - are allowed")
    return str(text)


def signal_seconds(limit, given=None) -> int:
    """Seconds before the limit for USR1: given, else 5% of the limit within [60, 600] (SLURM
    sends it up to 60 s late). Must leave at least as much run time as it keeps."""
    s = _count("--signal-seconds", given) if given is not None else int(min(max(0.05 * limit, 60), 600))
    if 2 * s > limit:
        raise UserError(f"jobscript: the checkpoint signal {s} s before the limit leaves too little of --time "
                        f"({limit} s); give a longer --time or a smaller --signal-seconds")
    return s


def parse_array(text):
    """(key, [values]) of --array KEY=V1,V2,..."""
    key, sep, vals = str(text).partition("=")
    key = key.strip()
    values = [v.strip() for v in vals.split(",")]
    if not sep or not re.match(r"^[A-Za-z_][A-Za-z0-9_.]*$", key) or not values or any(v == "" for v in values):
        raise UserError(f"jobscript: --array {text}: must be KEY=V1,V2,... (a dotted scene key and its values)")
    return key, values


def _path_name(key, value):
    """A folder name for one array task: KEY=VALUE with unsafe characters replaced."""
    return re.sub(r"[^A-Za-z0-9_.=+-]", "_", f"{key.split('.')[-1]}={value}")


def render(kind, fields) -> str:
    """The template of `kind` with every {{NAME}} replaced (all must be given)."""
    text = (TEMPLATES / FILES[kind]).read_text(encoding="utf-8")
    missing = sorted({m.group(1) for m in _PLACEHOLDER.finditer(text)} - set(fields))
    if missing:
        raise AssertionError(f"jobscript: template {FILES[kind]} needs {', '.join(missing)}")
    return _PLACEHOLDER.sub(lambda m: str(fields[m.group(1)]), text)


def build(args) -> str:
    """The rendered script of the parsed `jobscript` arguments. Serial."""
    from parlbm.scene import load_scene

    scene_path = Path(args.scene)
    if not scene_path.is_file():
        raise UserError(f"jobscript: scene {args.scene}: no such file")
    nodes = _count("--nodes", args.nodes)
    tasks = _count("--tasks-per-node", args.tasks_per_node)
    cpus = _count("--cpus-per-task", args.cpus_per_task)
    limit = parse_time(args.time)
    sig = signal_seconds(limit, args.signal_seconds)
    partition, account = _word("--partition", args.partition), _word("--account", args.account)
    mpi = _word("--mpi", args.mpi)
    kind = args.kind or ("array" if args.array else "batch")
    if args.array and kind != "array":
        raise UserError(f"jobscript: --array goes with --kind array, not --kind {kind}")
    if kind == "array" and not args.array:
        raise UserError("jobscript: --kind array needs --array KEY=V1,V2,...")
    segments = _count("--segments", args.segments)
    scene = load_scene(str(scene_path), list(args.set))  # a bad scene or override is refused now
    key, values = parse_array(args.array) if kind == "array" else (None, None)
    if values:
        for v in values:
            load_scene(str(scene_path), list(args.set) + [f"{key}={v}"])
    name = _word("--job-name", args.job_name) if args.job_name else re.sub(r"[^A-Za-z0-9_.+-]", "_", scene.name)
    workdir = Path.cwd()
    out = Path(args.out) if args.out else Path("runs") / scene.name
    out = out if out.is_absolute() else workdir / out
    extra = [f"#SBATCH --partition={partition}"] if partition else []
    extra += [f"#SBATCH --account={account}"] if account else []
    q = shlex.quote
    fields = {
        "JOB_NAME": name, "NODES": nodes, "TASKS_PER_NODE": tasks, "CPUS_PER_TASK": cpus, "TIME": args.time.strip(),
        "SIGNAL_SECONDS": sig, "SBATCH_EXTRA": "\n".join(extra) or "# (no partition or account given)",
        "WORKDIR": q(str(workdir)), "PYTHON": q(sys.executable), "SCENE": q(str(scene_path.resolve())),
        "OUT": q(str(out)), "SETS": " ".join(f"--set {q(s)}" for s in args.set),
        "MPI": "none" if mpi is None else mpi, "REQUEUE": 0 if kind == "chain" else 1,
    }
    if kind == "array":
        fields.update(ARRAY_LAST=len(values) - 1, ARRAY_KEY=q(key), ARRAY_VALUES=" ".join(q(v) for v in values),
                      ARRAY_NAMES=" ".join(q(_path_name(key, v)) for v in values))
    batch = render("batch", fields)
    if kind == "batch":
        return batch
    if kind == "array":
        return render("array", fields)
    return render("chain", {**fields, "SEGMENTS": segments, "BATCH": batch.rstrip("\n"),
                            "BATCH_FILE": q(str(workdir / f"{name}.sbatch"))})


def main_jobscript(args) -> int:
    from mpi4py import MPI

    if MPI.COMM_WORLD.Get_rank() != 0:
        return 0
    text = build(args)
    if args.output:
        path = Path(args.output)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text, encoding="utf-8")
            os.chmod(path, 0o755)
        except OSError as exc:
            raise UserError(f"jobscript: cannot write {args.output}: {exc.strerror or exc}") from None
        print(f"wrote {path}", flush=True)
    else:
        sys.stdout.write(text)
        sys.stdout.flush()
    return 0
