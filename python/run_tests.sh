#!/usr/bin/env bash
# Installs seam-client into a fresh virtual environment and runs its tests.
#
#   python/run_tests.sh                  unit tests + the daemon tests (builds `seam` if SEAM_BIN is unset)
#   python/run_tests.sh --unit           unit tests only (no Rust build, no daemon)
#   python/run_tests.sh [--unit] PATTERN test files matching PATTERN only (e.g. 'test_daemon*.py')
#
# The daemon tests start `$SEAM_BIN run --can sim ...` on loopback UDP. Without SEAM_BIN the
# binary is built with `cargo build --release -p seam-cli` into $CARGO_TARGET_DIR (default:
# the workspace's target/). Needs python3 with venv and the package registry for numpy,
# setuptools and wheel (or a pip cache / find-links that has them).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(cd "$here/.." && pwd)"

unit_only=0
if [ "${1:-}" = "--unit" ]; then
    unit_only=1
    shift
fi
pattern="${1:-test*.py}"
case "$pattern" in
    -*) echo "usage: $0 [--unit] [PATTERN]" >&2; exit 2 ;;
esac

command -v python3 >/dev/null 2>&1 || { echo "run_tests.sh: python3 not found" >&2; exit 2; }
venv="$(mktemp -d "${TMPDIR:-/tmp}/seam-client-venv.XXXXXX")"
trap 'rm -rf "$venv"' EXIT

python3 -m venv "$venv" || { echo "run_tests.sh: python3 -m venv failed (install python3-venv)" >&2; exit 2; }
py="$venv/bin/python"
# numpy for the client; mcap (an independent reader of the format) for the recording test.
if ! "$py" -m pip install --quiet --disable-pip-version-check numpy mcap; then
    echo "run_tests.sh: could not install numpy and mcap into the venv (no registry access or pip cache?)" >&2
    exit 2
fi
if ! "$py" -m pip install --quiet --disable-pip-version-check "$here"; then
    echo "run_tests.sh: pip install $here failed (setuptools/wheel unavailable?)" >&2
    exit 2
fi
"$py" -c 'import numpy, seam_client; print("seam_client", seam_client.__version__, "numpy", numpy.__version__, "from", seam_client.__file__)'

if [ "$unit_only" = 1 ]; then
    unset SEAM_BIN
    export SEAM_SKIP_DAEMON=1
elif [ -z "${SEAM_BIN:-}" ]; then
    command -v cargo >/dev/null 2>&1 || { echo "run_tests.sh: cargo not found (set SEAM_BIN or use --unit)" >&2; exit 2; }
    (cd "$repo" && cargo build --release -p seam-cli --quiet)
    export SEAM_BIN="${CARGO_TARGET_DIR:-$repo/target}/release/seam"
fi
if [ -n "${SEAM_BIN:-}" ] && [ ! -x "$SEAM_BIN" ]; then
    echo "run_tests.sh: SEAM_BIN=$SEAM_BIN is not an executable" >&2
    exit 2
fi

# The package source sits under src/, so the installed copy is the one imported.
cd "$here" && exec "$py" -m tests "$pattern"
