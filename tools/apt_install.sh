# Sourced by tools/setup.sh and tools/slurm_local.sh: install Debian packages with apt as root,
# or say which line a root user must run.
#   apt_install LABEL WHAT PACKAGE...   (returns 1, with the message on stderr, when it cannot)
apt_install() {
    local label=$1 what=$2
    shift 2
    if [[ $(id -u) -ne 0 ]]; then
        echo "[$label] $what are missing. Install them as root with:" >&2
        echo "    apt-get update && apt-get install -y --no-install-recommends $*" >&2
        return 1
    fi
    echo "[$label] installing $* (apt)"
    export DEBIAN_FRONTEND=noninteractive
    if ! { apt-get update -qq && apt-get install -y -qq --no-install-recommends "$@" >/dev/null; }; then
        echo "[$label] cannot install $what: apt-get install $* failed" >&2
        return 1
    fi
}
