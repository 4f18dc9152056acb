#!/usr/bin/env bash
# Idempotent set-up of parlbm on a Debian/Ubuntu machine:
#   1. system MPICH and parallel HDF5 (apt, as root; otherwise prints the apt-get line and stops)
#   2. .venv/ at the repository root with mpi4py built on that MPICH and h5py built on
#      parallel HDF5 (checked: h5py.get_config().mpi must be True)
#   3. built wheels cached in ~/.cache/parlbm/wheels so the next set-up compiles nothing;
#   4. the solver's numba kernels compiled into numba's cache (python -m parlbm.warmup).
# A second call on a set-up machine returns in about a second (stamp file in .venv).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
VENV="$ROOT/.venv"
PY=${PYTHON:-python3}
MPI4PY_VERSION=4.1.2
H5PY_VERSION=3.16.0
WHEELS="${PARLBM_WHEEL_CACHE:-$HOME/.cache/parlbm/wheels}"
APT_PACKAGES="mpich libmpich-dev libhdf5-mpich-dev pkg-config"
STAMP="$VENV/.parlbm-setup"
# The stamp records what the venv was built from; any change rebuilds the affected parts.
want_stamp=$(cat pyproject.toml tools/setup.sh | sha1sum | cut -c1-16)
if [[ -f "$STAMP" && "$(cat "$STAMP")" == "$want_stamp" ]] && command -v mpiexec.mpich >/dev/null; then
    exit 0
fi
t0=$(date +%s)
say() { echo "[setup] $*"; }

# 1. System MPI and parallel HDF5.
if ! command -v mpicc.mpich >/dev/null || ! pkg-config --exists hdf5-mpich 2>/dev/null; then
    # shellcheck source=tools/apt_install.sh
    source tools/apt_install.sh
    # shellcheck disable=SC2086
    apt_install setup "MPICH and parallel HDF5" $APT_PACKAGES || exit 1
fi
MPI_TAG="mpich-$(dpkg-query -W -f='${Version}' libmpich-dev 2>/dev/null || echo x)-hdf5-$(pkg-config --modversion hdf5-mpich)"
MPI_TAG=${MPI_TAG//[^A-Za-z0-9._-]/_}
WHEELDIR="$WHEELS/$MPI_TAG"
mkdir -p "$WHEELDIR"

# 2. Virtual environment.
if [[ ! -x "$VENV/bin/python" ]]; then
    say "creating .venv"
    "$PY" -m venv "$VENV"
fi
VPY="$VENV/bin/python"
PIP=("$VPY" -m pip install -q --disable-pip-version-check)
"${PIP[@]}" --upgrade pip "setuptools>=77" wheel "cython>=3" pkgconfig packaging numpy

build_wheel() {  # name version env...
    local name=$1 version=$2; shift 2
    if ! ls "$WHEELDIR"/"${name}"-"${version}"-*.whl >/dev/null 2>&1; then
        say "building $name $version from source against $MPI_TAG (cached in $WHEELDIR)"
        local cfg; cfg=$(mktemp)
        printf '[build_ext]\nparallel = %s\n' "$(nproc)" > "$cfg"
        env "$@" CFLAGS="-O1 -g0" DIST_EXTRA_CONFIG="$cfg" \
            "$VPY" -m pip wheel -q --no-cache-dir --no-deps --no-build-isolation \
            --no-binary="$name" -w "$WHEELDIR" "$name==$version"
        rm -f "$cfg"
    fi
    "$VPY" -m pip install -q --no-index --find-links "$WHEELDIR" --force-reinstall --no-deps "$name==$version"
}
build_wheel mpi4py "$MPI4PY_VERSION" MPICC=mpicc.mpich
build_wheel h5py "$H5PY_VERSION" CC=mpicc.mpich HDF5_MPI=ON HDF5_PKGCONFIG_NAME=hdf5-mpich

# 3. parlbm itself (editable) with its runtime and test dependencies.
"${PIP[@]}" -e ".[test]"
# pip may have replaced mpi4py/h5py with PyPI builds while resolving: put ours back.
"$VPY" -m pip install -q --no-index --find-links "$WHEELDIR" --force-reinstall --no-deps \
    "mpi4py==$MPI4PY_VERSION" "h5py==$H5PY_VERSION"
# A wrapper, not a symlink: hydra looks for hydra_pmi_proxy beside the path it was called by.
printf '#!/bin/sh\nexec %s "$@"\n' "$(command -v mpiexec.mpich)" > "$VENV/bin/mpiexec"
chmod +x "$VENV/bin/mpiexec"

"$VPY" - <<'PYEOF'
import h5py, mpi4py
from mpi4py import MPI
if not h5py.get_config().mpi:
    raise SystemExit("[setup] h5py is not built on parallel HDF5 (h5py.get_config().mpi is False)")
lib = MPI.Get_library_version().split("\n")[0]
if "MPICH" not in lib:
    raise SystemExit(f"[setup] mpi4py is not built on MPICH: {lib}")
print(f"[setup] ok: {lib.strip()}, HDF5 {h5py.version.hdf5_version} (mpi), h5py {h5py.__version__}")
PYEOF
# 4. Compile the solver's numba kernels into numba's on-disk cache, so that the first run does
#    not spend about 40 s compiling them (parlbm/warmup.py; a failure here is not fatal: runs
#    compile what they need on first use).
"$VPY" -m parlbm.warmup || say "kernel warm-up failed; the first run will compile its kernels"
echo "$want_stamp" > "$STAMP"
say "done in $(( $(date +%s) - t0 )) s"
