#!/usr/bin/env bash
# Real SocketCAN tests for seam.
#
# The host kernel may lack AF_CAN, so this boots a Debian kernel under qemu (tcg) with an
# initramfs holding busybox, the CAN modules (can, can-raw, vcan and what they depend on, in
# an insmod order that modorder.py computes from the modules' depends=), can-utils' candump,
# and the seam-tests vcan test binaries. Inside the VM the init script loads the modules in
# that order, brings up vcan0 and vcan1 (classic CAN, mtu 16) and vcanfd1 (CAN FD, mtu 72),
# logs the three with candump, runs the #[ignore]d vcan tests (among them CAN FD frames of
# 8, 12 and 64 bytes with and without bit-rate switch on vcanfd1, and an FD frame refused on
# vcan1), and prints the candump log, the frames each test sent, and a result line. On the
# host this script then checks that candump saw exactly the frames the tests sent, in the
# order each sender sent them (FD frames in candump's ID##F... notation), and prints a
# summary.
#
# Then, in the same VM, the motion run: one vcan per configured bus, `seam drives` (simulated
# CiA 402 drives) and `seam run` (the daemon) on them, the Python policy client
# (tests/vcan/policy.py on seam_client) feeding the daemon over loopback UDP, candump
# recording every bus. The VM reaches the host's root read-only over 9p (the seam binary,
# a Python virtualenv with numpy and seam_client, built here) and writes its logs to
# tests/vcan/build/motion/ through a second, writable 9p share. On the host,
# tools/can_limits.py decodes that candump log with the DBC (cantools) and checks every
# commanded target against the joint limits, and motion_check.py checks the daemon's,
# the drives' and the client's summaries.
#
# Then the MIT run: tests/vcan/openarm-arm.toml (one OpenArm arm, eight Damiao motors in MIT
# mode) on a CAN FD vcan named after its bus (vcanfd0, mtu 72): `seam drives` (simulated MIT
# motors), `seam run` and the policy client as in the motion run, candump recording. On the
# host, tools/can_limits.py checks that log with the robot's DBC (`seam config dbc`), and
# tests/vcan/mit_check.py that every frame on the bus was CAN FD with bit-rate switch (none
# classic), that the summaries agree with the log, and that every motor was enabled and
# moved with no limit violation in the daemon's own check.
#
# Last in the VM, the CANopen scenario: `seam run` with tests/vcan/canopen.toml against an
# independent drive on python-canopen (tests/vcan/canopen_drive.py, tested first on the host
# by test_canopen_drive.py): commissioning, motion, an EMCY fault, a fault reset (SIGUSR1)
# and motion again, then a drive without CSP whose commissioning must be refused; checked
# on the host by tools/can_limits.py and tests/vcan/canopen_check.py.
# Any failure of these checks fails this script with a message naming it; nothing is skipped.
#
# Usage (from anywhere):   bash tests/vcan/run.sh
# Environment:
#   SEAM_VCAN_PROFILE   cargo profile for the test binaries and seam: dev (default) or release
#   SEAM_VCAN_TIMEOUT   seconds before the VM is killed (default 600)
#   SEAM_VCAN_CONFIG    robot configuration for the motion run (default configs/single-arm.toml: one bus, 8 DoF,
#                       100 Hz, light enough for an emulated CPU)
#   SEAM_VCAN_MIT_CONFIG  robot configuration for the MIT run (default tests/vcan/openarm-arm.toml:
#                       one OpenArm arm, 8 MIT motors on one CAN FD bus, 100 Hz); one CAN FD bus,
#                       named as the vcan it gets (at most 15 characters), MIT joints only
#   SEAM_VCAN_METHOD    method for the motion runs (default async-blend)
#   SEAM_VCAN_SECONDS   --duration of `seam run` in the motion runs (default 8)
#   SEAM_VCAN_HEARTBEAT_MS  if set, the motion run uses a copy of the configuration with this
#                       heartbeat_timeout_ms (unset: the configuration as it is)
#   SEAM_VCAN_SMP       virtual CPUs (default 2; the six tests run pinned to the first)
#   CARGO_TARGET_DIR    honoured as usual
# Downloads, unpacked packages and the virtualenv are cached in tests/vcan/build/ (gitignored).
# Exit status: 0 only if every vcan test passed inside the VM and the host-side checks hold.
set -euo pipefail
shopt -s inherit_errexit

START_NS=$(date +%s%N)
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(cd "$HERE/../.." && pwd)"
BUILD="$HERE/build"
DEBS="$BUILD/debs"
PROFILE="${SEAM_VCAN_PROFILE:-dev}"
TIMEOUT="${SEAM_VCAN_TIMEOUT:-600}"
MOTION_CONFIG="${SEAM_VCAN_CONFIG:-$ROOT/configs/single-arm.toml}"
MOTION_METHOD="${SEAM_VCAN_METHOD:-async-blend}"
MOTION_SECONDS="${SEAM_VCAN_SECONDS:-8}"
MOTION_PORT=7400
# The CANopen scenario: seam's master against tests/vcan/canopen_drive.py (python-canopen).
CANOPEN_CONFIG="$HERE/canopen.toml"
CANOPEN_IFACE=vcanopen
CANOPEN_PORT=7402
# The MIT run: one OpenArm arm on a CAN FD bus; the vcan takes the bus's name.
MIT_CONFIG="${SEAM_VCAN_MIT_CONFIG:-$HERE/openarm-arm.toml}"
MIT_PORT=7404
# Pinned: the versions tests/vcan/test_canopen_drive.py was written against.
CANOPEN_PIP=(canopen==2.4.1 python-can==4.6.1)
SMP="${SEAM_VCAN_SMP:-2}"
OUT="$BUILD/motion"
VENV="$BUILD/venv"
# The kernel modules the tests need. Only these: modorder.py finds their dependencies in
# the kernel's own modules (depends= in each one's modinfo) and computes the insmod order.
# The CAN tests: PF_CAN, raw sockets, virtual CAN interfaces; the broadcast manager for the
# CANopen scenario's drive (python-can's periodic tasks, which send its heartbeat, are BCM
# jobs on SocketCAN).
CAN_MODULES=(can can-raw can-bcm vcan)
# The motion run's 9p shares: the 9p filesystem, its virtio transport, the virtio-pci bus.
NINEP_MODULES=(9p 9pnet_virtio virtio_pci)

say() { printf '[vcan] %s\n' "$*"; }
die() {
	printf '[vcan] ERROR: %s\n' "$*" >&2
	printf 'VCAN HOST RESULT: FAIL\n' >&2
	exit 1
}
# Seconds since $1 (nanoseconds since the epoch; default: the start of this script).
elapsed() {
	local ms=$((($(date +%s%N) - ${1:-$START_NS}) / 1000000))
	printf '%d.%03d' $((ms / 1000)) $((ms % 1000))
}
# cargo_messages JSON: the compiler's messages in cargo's --message-format=json output JSON,
# in the usual form, to stderr (after a failed build).
cargo_messages() {
	python3 -c 'import json,sys
for l in open(sys.argv[1]):
    try: m = json.loads(l)
    except ValueError: continue
    r = (m.get("message") or {}).get("rendered")
    if m.get("reason") == "compiler-message" and r: sys.stderr.write(r)' "$1" || true
}

mkdir -p "$BUILD" "$DEBS"

# ---------------------------------------------------------------------------------------
# 1. Host tools.
# ---------------------------------------------------------------------------------------
SUDO=()
if [ "$(id -u)" -ne 0 ]; then
	if command -v sudo >/dev/null 2>&1; then SUDO=(sudo); fi
fi

APT_UPDATED=0
apt_update() {
	if [ "$APT_UPDATED" -eq 0 ]; then
		say "apt-get update"
		"${SUDO[@]}" apt-get update -qq || die "apt-get update failed"
		APT_UPDATED=1
	fi
}

apt_install() {
	if [ "$(id -u)" -ne 0 ] && [ ${#SUDO[@]} -eq 0 ]; then
		die "missing $*; install them (apt-get install $*) or run as root"
	fi
	say "apt-get install $*"
	if ! DEBIAN_FRONTEND=noninteractive "${SUDO[@]}" apt-get install -y -qq --no-install-recommends "$@" >/dev/null; then
		apt_update
		DEBIAN_FRONTEND=noninteractive "${SUDO[@]}" apt-get install -y -qq --no-install-recommends "$@" >/dev/null ||
			die "apt-get install $* failed"
	fi
}

need=()
command -v qemu-system-x86_64 >/dev/null 2>&1 || need+=(qemu-system-x86)
command -v cpio >/dev/null 2>&1 || need+=(cpio)
command -v dpkg >/dev/null 2>&1 || die "dpkg not found: this script needs a Debian-based host"
command -v apt-get >/dev/null 2>&1 || die "apt-get not found: this script needs a Debian-based host"
if [ ${#need[@]} -gt 0 ]; then apt_install "${need[@]}"; fi
for tool in qemu-system-x86_64 cpio gzip python3 cargo ldd timeout; do
	command -v "$tool" >/dev/null 2>&1 || die "required tool '$tool' not found"
done
# tools/can_limits.py needs it at the end: say so now, not after the builds and the VM.
python3 -c 'import cantools' 2>/dev/null || die "the python3 module cantools is missing (pip install cantools)"

# ---------------------------------------------------------------------------------------
# 2. Packages for the VM, downloaded once into tests/vcan/build/debs.
# ---------------------------------------------------------------------------------------
# Prints the newest cached .deb whose name matches the glob $1, or nothing.
cached_deb() {
	find "$DEBS" -maxdepth 1 -name "${1}_*.deb" -print | sort -V | tail -n 1
}

# Prints the cached .deb for package glob $1, downloading package $2 if there is none.
fetch_deb() {
	local glob="$1" pkg="$2" found
	found=$(cached_deb "$glob")
	if [ -z "$found" ]; then
		say "apt-get download $pkg" >&2
		if ! (cd "$DEBS" && apt-get download -qq "$pkg" >/dev/null 2>&1); then
			apt_update >&2
			(cd "$DEBS" && apt-get download -qq "$pkg" >/dev/null) || die "apt-get download $pkg failed"
		fi
		found=$(cached_deb "$glob")
		[ -n "$found" ] || die "apt-get download $pkg left no ${glob}_*.deb in $DEBS"
	fi
	printf '%s\n' "$found"
}

kernel_pkg() {
	local dep
	dep=$(apt-cache depends linux-image-amd64 2>/dev/null | awk '/Depends: linux-image-[0-9]/ {print $2; exit}')
	if [ -z "$dep" ]; then
		apt_update >&2
		dep=$(apt-cache depends linux-image-amd64 2>/dev/null | awk '/Depends: linux-image-[0-9]/ {print $2; exit}')
	fi
	[ -n "$dep" ] || die "cannot resolve the kernel package behind linux-image-amd64"
	printf '%s\n' "$dep"
}

KERNEL_DEB=$(cached_deb 'linux-image-[0-9]*-amd64')
if [ -z "$KERNEL_DEB" ]; then
	KERNEL_PKG=$(kernel_pkg)
	KERNEL_DEB=$(fetch_deb "$KERNEL_PKG" "$KERNEL_PKG")
fi
CANUTILS_DEB=$(fetch_deb can-utils can-utils)
BUSYBOX_DEB=$(fetch_deb busybox-static busybox-static)

# Unpacks $1 into $2 unless that was already done for this exact file.
unpack() {
	local deb="$1" dir="$2"
	if [ ! -f "$dir/.unpacked" ] || [ "$(cat "$dir/.unpacked")" != "$(basename "$deb")" ]; then
		say "dpkg -x $(basename "$deb")"
		rm -rf "$dir"
		mkdir -p "$dir"
		dpkg -x "$deb" "$dir" || die "dpkg -x $deb failed"
		basename "$deb" >"$dir/.unpacked"
	fi
}
unpack "$KERNEL_DEB" "$BUILD/kernel"
unpack "$CANUTILS_DEB" "$BUILD/can-utils"
unpack "$BUSYBOX_DEB" "$BUILD/busybox"

VMLINUZ=$(find "$BUILD/kernel/boot" -maxdepth 1 -name 'vmlinuz-*' | sort | tail -n 1)
[ -n "$VMLINUZ" ] || die "no vmlinuz in $KERNEL_DEB"
KVER=$(basename "$VMLINUZ" | sed 's/^vmlinuz-//')
MODDIR="$BUILD/kernel/lib/modules/$KVER"
[ -d "$MODDIR" ] || MODDIR="$BUILD/kernel/usr/lib/modules/$KVER"
[ -d "$MODDIR" ] || die "no modules directory for $KVER in $KERNEL_DEB"
BUSYBOX="$BUILD/busybox/bin/busybox"
[ -x "$BUSYBOX" ] || die "no bin/busybox in $BUSYBOX_DEB"
CANDUMP="$BUILD/can-utils/usr/bin/candump"
CANSEND="$BUILD/can-utils/usr/bin/cansend"
[ -x "$CANDUMP" ] && [ -x "$CANSEND" ] || die "no candump/cansend in $CANUTILS_DEB"
# shellcheck disable=SC2016 # dpkg-deb's format, not the shell's
KERNEL_PKG_INFO=$(dpkg-deb --show --showformat='${Package} ${Version}' "$KERNEL_DEB") ||
	die "dpkg-deb --show $KERNEL_DEB failed"
say "kernel package $KERNEL_PKG_INFO ($(basename "$KERNEL_DEB")), kernel $KVER"
say "$(basename "$CANUTILS_DEB"), $(basename "$BUSYBOX_DEB") ($(elapsed) s so far)"

# ---------------------------------------------------------------------------------------
# 3. Test binaries.
# ---------------------------------------------------------------------------------------
say "cargo test -p seam-tests --no-run (profile $PROFILE)"
CARGO_JSON="$BUILD/cargo-build.json"
if ! (cd "$ROOT" && cargo test -p seam-tests --profile "$PROFILE" --no-run --message-format=json >"$CARGO_JSON"); then
	cargo_messages "$CARGO_JSON"
	die "cargo test -p seam-tests --no-run failed"
fi
mapfile -t TEST_BINS < <(python3 - "$CARGO_JSON" <<'EOF'
import json, sys
seen = []
for line in open(sys.argv[1]):
    try:
        msg = json.loads(line)
    except ValueError:
        continue
    if msg.get("reason") != "compiler-artifact" or not msg.get("executable"):
        continue
    target = msg.get("target", {})
    name = target.get("name", "")
    if "test" in target.get("kind", []) and name.startswith("vcan_"):
        if (name, msg["executable"]) not in seen:
            seen.append((name, msg["executable"]))
print("\n".join(exe for _, exe in sorted(seen)))
EOF
)
[ ${#TEST_BINS[@]} -gt 0 ] && [ -n "${TEST_BINS[0]}" ] || die "no vcan_* test executables in cargo's output"
for bin in "${TEST_BINS[@]}"; do say "test binary $(basename "$bin")"; done
say "test binaries built ($(elapsed) s so far)"

# ---------------------------------------------------------------------------------------
# 3b. The motion run's programs: seam (with SocketCAN), the robot's resolved configuration,
#     a link key, and a virtualenv with numpy and seam_client.
# ---------------------------------------------------------------------------------------
[ -f "$MOTION_CONFIG" ] || die "robot configuration $MOTION_CONFIG not found"
[ -f "$MIT_CONFIG" ] || die "robot configuration $MIT_CONFIG (the MIT run's) not found"
MIT_CONFIG="$(cd "$(dirname "$MIT_CONFIG")" && pwd)/$(basename "$MIT_CONFIG")"
MOTION_CONFIG="$(cd "$(dirname "$MOTION_CONFIG")" && pwd)/$(basename "$MOTION_CONFIG")"
SEAM_FEATURES=()
if (cd "$ROOT" && cargo metadata --no-deps --format-version 1) | python3 -c 'import json,sys
m = json.load(sys.stdin)
sys.exit(0 if any(p["name"] == "seam-cli" and "socketcan" in p["features"] for p in m["packages"]) else 1)'; then
	SEAM_FEATURES=(--features socketcan)
fi
say "cargo build -p seam-cli --bin seam ${SEAM_FEATURES[*]} (profile $PROFILE)"
SEAM_JSON="$BUILD/cargo-seam.json"
if ! (cd "$ROOT" && cargo build -p seam-cli --bin seam "${SEAM_FEATURES[@]}" --profile "$PROFILE" --message-format=json >"$SEAM_JSON"); then
	cargo_messages "$SEAM_JSON"
	die "cargo build -p seam-cli --bin seam failed"
fi
SEAM_BIN=$(python3 -c 'import json,sys
exe = ""
for l in open(sys.argv[1]):
    try: m = json.loads(l)
    except ValueError: continue
    if m.get("reason") == "compiler-artifact" and m.get("target", {}).get("name") == "seam" and m.get("executable"):
        exe = m["executable"]
print(exe)' "$SEAM_JSON")
[ -n "$SEAM_BIN" ] && [ -x "$SEAM_BIN" ] || die "no seam executable in cargo's output"
say "seam binary $SEAM_BIN"

rm -rf "$OUT"
mkdir -p "$OUT"
if [ -n "${SEAM_VCAN_HEARTBEAT_MS:-}" ]; then
	# Emulated CPUs on a busy host can starve the drives' heartbeat past the configured
	# consumer timeout: an explicit, opt-in relaxation for such hosts.
	sed -E "s/^heartbeat_timeout_ms *=.*/heartbeat_timeout_ms = ${SEAM_VCAN_HEARTBEAT_MS}/" "$MOTION_CONFIG" >"$OUT/robot.toml"
	MOTION_CONFIG="$OUT/robot.toml"
fi
"$SEAM_BIN" config show --config "$MOTION_CONFIG" --json >"$OUT/config.json" ||
	die "seam config show --config $MOTION_CONFIG failed"
mapfile -t MOTION_BUSES < <(python3 -c 'import json,sys
print("\n".join(b["name"] for b in json.load(open(sys.argv[1]))["buses"]))' "$OUT/config.json")
[ ${#MOTION_BUSES[@]} -gt 0 ] && [ -n "${MOTION_BUSES[0]}" ] || die "the configuration names no bus"
MOTION_IFACES=()
BUS_MAP=()
for i in "${!MOTION_BUSES[@]}"; do
	MOTION_IFACES+=("vcan$i")
	BUS_MAP+=("vcan$i=${MOTION_BUSES[$i]}")
done
MOTION_CAN="socketcan:$(IFS=,; echo "${MOTION_IFACES[*]}")"
say "motion run: $(basename "$MOTION_CONFIG"), buses ${BUS_MAP[*]}, $MOTION_METHOD for $MOTION_SECONDS s"
python3 -c 'import secrets; print(secrets.token_hex(32))' >"$OUT/link.key"
"$SEAM_BIN" config show --config "$CANOPEN_CONFIG" --json >"$OUT/canopen-config.json" ||
	die "seam config show --config $CANOPEN_CONFIG failed"
CANOPEN_BUS=$(python3 -c 'import json,sys
b = json.load(open(sys.argv[1]))["buses"]
assert len(b) == 1, "canopen.toml has one bus"
print(b[0]["name"])' "$OUT/canopen-config.json") || die "$CANOPEN_CONFIG must name exactly one bus"
# The MIT run's robot, copied to the output (kept with the results; and the VM sees the
# host's /tmp hidden under its own), resolved, and its DBC (every motor's MIT command and reply).
cp "$MIT_CONFIG" "$OUT/mit-robot.toml" || die "copying $MIT_CONFIG failed"
MIT_CONFIG_SRC="$MIT_CONFIG"
MIT_CONFIG="$OUT/mit-robot.toml"
"$SEAM_BIN" config show --config "$MIT_CONFIG" --json >"$OUT/mit-config.json" ||
	die "seam config show --config $MIT_CONFIG failed"
"$SEAM_BIN" config dbc --config "$MIT_CONFIG" >"$OUT/mit.dbc" ||
	die "seam config dbc --config $MIT_CONFIG failed"
MIT_IFACE=$(python3 -c 'import json,sys
c = json.load(open(sys.argv[1]))
b = c["buses"]
assert len(b) == 1, "one bus"
assert int(b[0].get("data_bitrate") or 0) > 0, "a CAN FD bus (data_bitrate)"
assert all(d.get("drive") == "mit" for d in c["dofs"]), "MIT motors only"
assert 0 < len(b[0]["name"]) <= 15, "a bus name that can be an interface name"
print(b[0]["name"])' "$OUT/mit-config.json") ||
	die "$MIT_CONFIG_SRC must name exactly one CAN FD bus (its vcan's name, at most 15 characters) and only MIT joints"
say "MIT run: $(basename "$MIT_CONFIG_SRC"), bus $MIT_IFACE (CAN FD vcan), $MOTION_METHOD for $MOTION_SECONDS s"

VENV_NS=$(date +%s%N)
if [ ! -x "$VENV/bin/python" ] || ! "$VENV/bin/python" -c 'import numpy' 2>/dev/null; then
	rm -rf "$VENV"
	say "python3 -m venv $VENV; pip install numpy"
	python3 -m venv "$VENV" || die "python3 -m venv failed (install python3-venv)"
	"$VENV/bin/python" -m pip install --quiet --disable-pip-version-check numpy ||
		die "pip install numpy into $VENV failed"
fi
# python-canopen and python-can for the CANopen scenario's drive, into the same virtualenv.
if ! "$VENV/bin/python" -c 'import sys, canopen, can
sys.exit(0 if [f"canopen=={canopen.__version__}", f"python-can=={can.__version__}"] == sys.argv[1:] else 1)' "${CANOPEN_PIP[@]}" 2>/dev/null; then
	say "pip install ${CANOPEN_PIP[*]} into $VENV"
	"$VENV/bin/python" -m pip install --quiet --disable-pip-version-check "${CANOPEN_PIP[@]}" ||
		die "pip install ${CANOPEN_PIP[*]} into $VENV failed"
fi
# Install the client from a copy, so that building it leaves nothing in python/; again
# whenever its sources differ from the copy installed last.
rm -rf "$BUILD/python-src"
mkdir -p "$BUILD/python-src"
(cd "$ROOT/python" && tar --exclude=./build --exclude='*.egg-info' --exclude=__pycache__ -cf - .) |
	(cd "$BUILD/python-src" && tar -xf -) || die "copying python/ failed"
PY_HASH=$(cd "$BUILD/python-src" && find . -type f -print0 | sort -z | xargs -0 sha256sum | sha256sum | cut -d' ' -f1)
if [ "$(cat "$VENV/.seam_client" 2>/dev/null)" != "$PY_HASH" ]; then
	say "pip install python/ (seam_client) into $VENV"
	"$VENV/bin/python" -m pip install --quiet --disable-pip-version-check --no-deps --force-reinstall "$BUILD/python-src" ||
		die "pip install python/ (seam_client) into $VENV failed"
	echo "$PY_HASH" >"$VENV/.seam_client"
fi
PY_INFO=$("$VENV/bin/python" -c 'import os, sys, numpy, seam_client, canopen, can
assert seam_client.__file__.startswith(sys.prefix), seam_client.__file__
print(f"python {sys.version.split()[0]} at {os.path.realpath(sys.executable)}, numpy {numpy.__version__}, seam_client {seam_client.__version__}, canopen {canopen.__version__}, python-can {can.__version__}")') ||
	die "the virtualenv cannot import numpy, the installed seam_client, canopen and can"
say "virtualenv: $PY_INFO ($(elapsed "$VENV_NS") s)"
# The CANopen drive's own test, on python-can's virtual bus (no kernel needed): the spec's
# commissioning replayed by a scripted master, the power walk, CSP, fault and reset.
SELFTEST_NS=$(date +%s%N)
"$VENV/bin/python" -m unittest -q "$HERE/test_canopen_drive.py" >"$BUILD/test_canopen_drive.log" 2>&1 || {
	tail -n 30 "$BUILD/test_canopen_drive.log" >&2
	die "tests/vcan/test_canopen_drive.py failed (log $BUILD/test_canopen_drive.log)"
}
say "canopen_drive.py self-test passed ($(elapsed "$SELFTEST_NS") s)"

# ---------------------------------------------------------------------------------------
# 4. The initramfs.
# ---------------------------------------------------------------------------------------
RD="$BUILD/initramfs"
rm -rf "$RD"
mkdir -p "$RD"/{bin,dev,proc,sys,tmp,log,lib/modules,tests}
cp "$BUSYBOX" "$RD/bin/busybox"
cp "$CANDUMP" "$CANSEND" "$RD/bin/"

# Kernel modules, decompressed (busybox insmod takes plain ELF objects), and their insmod
# order, dependencies first, computed from the modules' own depends= (tests/vcan/modorder.py;
# it prints each set's order with every module's dependencies to the log).
CAN_ORDER=$(python3 "$HERE/modorder.py" --label "[vcan] CAN modules" --copy-to "$RD/lib/modules" "$MODDIR" "${CAN_MODULES[@]}") ||
	die "cannot resolve the CAN modules (${CAN_MODULES[*]}) in $KERNEL_PKG_INFO"
NINEP_ORDER=$(python3 "$HERE/modorder.py" --label "[vcan] 9p modules" --copy-to "$RD/lib/modules" "$MODDIR" "${NINEP_MODULES[@]}") ||
	die "cannot resolve the 9p modules (${NINEP_MODULES[*]}) in $KERNEL_PKG_INFO"
for order in "$CAN_ORDER" "$NINEP_ORDER"; do
	case "$order" in *[!a-zA-Z0-9_\ -]*) die "unexpected module names in '$order'" ;; esac
done
say "insmod order (CAN, in /init): ${CAN_ORDER:-none}"
say "insmod order (9p, in motion.sh): ${NINEP_ORDER:-none}"

# Shared libraries, at the paths ldd names (the loader's default search path).
copy_libs() {
	local lib
	for lib in $(ldd "$1" 2>/dev/null | grep -o '/[^ ]*' | sort -u); do
		if [ ! -e "$RD$lib" ]; then
			mkdir -p "$RD$(dirname "$lib")"
			cp -L "$lib" "$RD$lib"
		fi
	done
}
copy_libs "$CANDUMP"
copy_libs "$CANSEND"
TEST_NAMES=()
for bin in "${TEST_BINS[@]}"; do
	name=$(basename "$bin" | sed -E 's/-[0-9a-f]{16}$//')
	TEST_NAMES+=("$name")
	strip --strip-debug -o "$RD/tests/$name" "$bin" 2>/dev/null || cp "$bin" "$RD/tests/$name"
	copy_libs "$bin"
done
[ -e "$RD/lib64/ld-linux-x86-64.so.2" ] || die "ldd named no ld-linux-x86-64.so.2"

sed -e "s|@TESTS@|${TEST_NAMES[*]}|" -e "s|@MODULES@|$CAN_ORDER|" "$HERE/init.sh" >"$RD/init"
chmod +x "$RD/init"
cp "$HERE/motion.sh" "$RD/bin/motion.sh"
{
	printf 'MOTION_MODULES=%q\n' "$NINEP_ORDER"
	printf 'MOTION_IFACES=%q\n' "${MOTION_IFACES[*]}"
	printf 'MOTION_CAN=%q\n' "$MOTION_CAN"
	printf 'MOTION_OUT=%q\n' "$OUT"
	printf 'MOTION_SEAM=%q\n' "$SEAM_BIN"
	printf 'MOTION_PY=%q\n' "$VENV/bin/python"
	printf 'MOTION_POLICY=%q\n' "$HERE/policy.py"
	printf 'MOTION_CONFIG=%q\n' "$MOTION_CONFIG"
	printf 'MOTION_CONFIG_JSON=%q\n' "$OUT/config.json"
	printf 'MOTION_KEY=%q\n' "$OUT/link.key"
	printf 'MOTION_PORT=%q\n' "$MOTION_PORT"
	printf 'MOTION_METHOD=%q\n' "$MOTION_METHOD"
	printf 'MOTION_SECONDS=%q\n' "$MOTION_SECONDS"
	printf 'MOTION_READY_TIMEOUT=%q\n' 240
	printf 'CANOPEN_CONFIG=%q\n' "$CANOPEN_CONFIG"
	printf 'CANOPEN_CONFIG_JSON=%q\n' "$OUT/canopen-config.json"
	printf 'CANOPEN_DRIVE=%q\n' "$HERE/canopen_drive.py"
	printf 'CANOPEN_IFACE=%q\n' "$CANOPEN_IFACE"
	printf 'CANOPEN_PORT=%q\n' "$CANOPEN_PORT"
	printf 'MIT_CONFIG=%q\n' "$MIT_CONFIG"
	printf 'MIT_CONFIG_JSON=%q\n' "$OUT/mit-config.json"
	printf 'MIT_IFACE=%q\n' "$MIT_IFACE"
	printf 'MIT_PORT=%q\n' "$MIT_PORT"
} >"$RD/motion.env"
INITRD="$BUILD/initrd.gz"
(cd "$RD" && find . -print0 | sort -z | cpio --null -o -H newc --quiet | gzip -1 >"$INITRD") ||
	die "building the initramfs failed"
say "initramfs $(du -h "$INITRD" | cut -f1) ($(elapsed) s so far)"

# ---------------------------------------------------------------------------------------
# 5. Boot.
# ---------------------------------------------------------------------------------------
CONSOLE="$BUILD/console.log"
say "booting $KVER under qemu (tcg, timeout ${TIMEOUT}s)"
BOOT_NS=$(date +%s%N)
set +e
# -cpu max: the host's Python and numpy need x86-64-v2 instructions that qemu64 lacks.
timeout -k 5 "$TIMEOUT" qemu-system-x86_64 -accel tcg -cpu max -smp "$SMP" -m 1024 -nographic -no-reboot \
	-nic none -kernel "$VMLINUZ" -initrd "$INITRD" \
	-fsdev local,id=hostroot,path=/,security_model=none,readonly=on,multidevs=remap \
	-device virtio-9p-pci,fsdev=hostroot,mount_tag=hostroot \
	-fsdev local,id=out,path="$OUT",security_model=none,multidevs=remap \
	-device virtio-9p-pci,fsdev=out,mount_tag=out \
	-append "console=ttyS0 quiet panic=-1" </dev/null 2>&1 | tr -d '\r' | tee "$CONSOLE"
QEMU_RC=${PIPESTATUS[0]}
set -e
VM_S=$(elapsed "$BOOT_NS")
say "qemu exited with status $QEMU_RC after $VM_S s"
[ "$QEMU_RC" -ne 124 ] || die "the VM did not finish within ${TIMEOUT}s (console: $CONSOLE)"
[ "$QEMU_RC" -eq 0 ] || die "qemu failed with status $QEMU_RC (console: $CONSOLE)"

# ---------------------------------------------------------------------------------------
# 6. Host-side checks.
# ---------------------------------------------------------------------------------------
python3 "$HERE/check.py" --self-test || die "the host-side checker failed its self-test"
if ! python3 "$HERE/check.py" "$CONSOLE" "$BUILD"; then
	for f in run.log drives.log policy.log mit-run.log mit-drives.log mit-policy.log canopen-run.log canopen-drive.log canopen-policy.log canopen-nocsp-run.log; do
		[ -s "$OUT/$f" ] && { say "last lines of $OUT/$f:"; tail -n 15 "$OUT/$f" | sed 's/^/    /'; }
	done
	die "host-side checks failed (console: $CONSOLE)"
fi

# Every check that fails joins FAILED, by name (their FAIL lines say why).
FAILED=()
# host_check WHAT COMMAND...: runs COMMAND; WHAT joins FAILED if it fails.
host_check() {
	local what=$1
	shift
	"$@" || FAILED+=("$what")
}
# limits_check DBC CONFIG BUS JSON LOG: tools/can_limits.py on the candump log OUT/LOG against
# the limits of OUT/CONFIG, its figures to OUT/JSON.
limits_check() {
	python3 "$ROOT/tools/can_limits.py" --dbc "$1" --config "$OUT/$2" --bus "$3" --json "$OUT/$4" "$OUT/$5"
}
# summary_check CHECKER: tests/vcan/CHECKER's self-test, then CHECKER on OUT.
summary_check() {
	python3 "$HERE/$1" --self-test && python3 "$HERE/$1" "$OUT"
}

# The motion run: the commanded targets on the bus against the joint limits (the DBC via
# cantools, after the checker's self-test), then the summaries.
DBC="$ROOT/can-protocol/cia402_csp.dbc"
python3 "$ROOT/tools/can_limits.py" --dbc "$DBC" --self-test || die "tools/can_limits.py failed its self-test"
host_check "the motion run's commanded targets on the bus (tools/can_limits.py, log $OUT/motion-candump.log)" \
	limits_check "$DBC" config.json "$(IFS=,; echo "${BUS_MAP[*]}")" limits.json motion-candump.log
host_check "the motion run's summaries (tests/vcan/motion_check.py, $OUT)" summary_check motion_check.py
# The MIT run: its CAN FD bus log against the limits with the robot's DBC, then the frames'
# format and the summaries.
host_check "the MIT run's frames and targets on the bus (tools/can_limits.py, log $OUT/mit-candump.log)" \
	limits_check "$OUT/mit.dbc" mit-config.json "$MIT_IFACE=$MIT_IFACE" mit-limits.json mit-candump.log
host_check "the MIT run's CAN FD frames and summaries (tests/vcan/mit_check.py, $OUT/mit-*)" summary_check mit_check.py
# The CANopen scenario: its bus log against the limits of canopen.toml, then its summaries.
host_check "the CANopen scenario's targets (tools/can_limits.py, log $OUT/canopen-candump.log)" \
	limits_check "$DBC" canopen-config.json "$CANOPEN_IFACE=$CANOPEN_BUS" canopen-limits.json canopen-candump.log
host_check "the CANopen scenario (tests/vcan/canopen_check.py, $OUT)" summary_check canopen_check.py
if [ ${#FAILED[@]} -gt 0 ]; then
	for f in "${FAILED[@]}"; do say "check failed: $f"; done
	die "${#FAILED[@]} host-side check(s) failed, the FAIL lines above say why: $(IFS=';'; echo "${FAILED[*]}")"
fi
say "elapsed $(elapsed) s (VM $VM_S s)"
echo "VCAN HOST RESULT: PASS"
