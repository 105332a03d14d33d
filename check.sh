#!/usr/bin/env bash
# seam's one entry point for every check.
#
#   ./check.sh all       everything below, in order (what CI runs)
#   ./check.sh fmt       cargo fmt --check
#   ./check.sh clippy    clippy on every target, warnings are errors
#   ./check.sh test      the workspace tests (cargo-nextest), DBC cross-check included,
#                        and the vcan harness's module-order tests (unittest)
#   ./check.sh nostd     the no_std crates for thumbv7em-none-eabihf
#   ./check.sh fuzz      builds every fuzz target and runs each briefly (nightly)
#   ./check.sh python    the Python client: golden vectors, and against the daemon over UDP
#   ./check.sh vcan      the real-SocketCAN tests in a qemu-booted Linux kernel
#   ./check.sh boards    the Cortex-M7 firmware (boards/qemu-m7) built and run in QEMU, the
#                        STM32H743 firmware (boards/stm32h7) built and linked, and the
#                        boards' shared code (boards/common) tested on the host
#
# A missing tool is an error, never a skip.
set -euo pipefail
cd "$(dirname "$0")"

NO_STD_CRATES=(seam-hal seam-can-protocol seam-link-protocol seam-limiter seam-controller)

need() {
    command -v "$1" >/dev/null 2>&1 || { echo "check.sh: missing tool: $1 ($2)" >&2; exit 2; }
}

step() { printf '\n== %s ==\n' "$*"; }

run_fmt() {
    step "fmt"
    cargo fmt --all -- --check
    (cd fuzz && cargo fmt -- --check)
    (cd boards/qemu-m7 && cargo fmt -- --check)
    (cd boards/stm32h7 && cargo fmt -- --check)
    (cd boards/common && cargo fmt -- --check)
}

run_clippy() {
    step "clippy"
    cargo clippy --workspace --all-targets -- -D warnings
}

run_test() {
    step "test"
    need cargo-nextest "cargo install cargo-nextest --locked"
    python3 -c 'import cantools' 2>/dev/null \
        || { echo "check.sh: python3 module cantools missing (pip install cantools)" >&2; exit 2; }
    # The vcan harness's kernel-module ordering (tests/vcan/modorder.py), on fake modules.
    python3 -m unittest -v tests/vcan/test_modorder.py
    SEAM_DBC_CHECK=1 cargo nextest run --workspace --no-fail-fast
    cargo test --workspace --doc
}

run_nostd() {
    step "no_std build (thumbv7em-none-eabihf)"
    rustup target list --installed | grep -qx thumbv7em-none-eabihf \
        || { echo "check.sh: rustup target thumbv7em-none-eabihf missing" >&2; exit 2; }
    local args=()
    for c in "${NO_STD_CRATES[@]}"; do args+=(-p "$c"); done
    cargo build --target thumbv7em-none-eabihf "${args[@]}"
}

run_fuzz() {
    step "fuzz (nightly, 10 s per target)"
    need cargo-fuzz "cargo install cargo-fuzz --locked"
    (
        cd fuzz
        cargo +nightly fuzz build
        for t in $(cargo +nightly fuzz list); do
            scratch=$(mktemp -d)
            cargo +nightly fuzz run "$t" "$scratch" "corpus/$t" -- -max_total_time=10 2>&1 | tail -n 2
            rm -rf "$scratch"
        done
    )
}

run_python() {
    step "python client (python/)"
    need python3 "apt-get install python3 python3-venv"
    bash python/run_tests.sh
}

run_vcan() {
    step "vcan (qemu)"
    bash tests/vcan/run.sh
}

run_boards() {
    step "boards: the Node on a Cortex-M7 (qemu-system-arm, mps2-an500)"
    need qemu-system-arm "apt-get install qemu-system-arm"
    bash boards/qemu-m7/run.sh
    step "boards: the STM32H743 firmware (build and link)"
    bash boards/stm32h7/build.sh
    step "boards: the boards' shared code, on the host"
    (cd boards/common && cargo test --locked)
}

case "${1:-all}" in
    fmt) run_fmt ;;
    clippy) run_clippy ;;
    test) run_test ;;
    nostd) run_nostd ;;
    fuzz) run_fuzz ;;
    python) run_python ;;
    vcan) run_vcan ;;
    boards) run_boards ;;
    all)
        run_fmt
        run_clippy
        run_nostd
        run_test
        run_python
        run_vcan
        run_boards
        ;;
    *) echo "usage: $0 [all|fmt|clippy|test|nostd|python|fuzz|vcan|boards]" >&2; exit 2 ;;
esac
