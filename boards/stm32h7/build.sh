#!/usr/bin/env bash
# Builds the STM32H743 firmware (release) and prints its ELF's section sizes. Nothing runs
# it here: flashing needs the board (README.md). Exits non-zero, saying why, if the
# thumbv7em-none-eabihf target is missing or the build (or the link: every section must
# fit its memory region) fails.
#
#   boards/stm32h7/build.sh          SEAM_LINK_KEY_FILE=FILE for a real link key (README.md)
set -euo pipefail
cd "$(dirname "$0")"

rustup target list --installed | grep -qx thumbv7em-none-eabihf \
    || { echo "build.sh: rustup target thumbv7em-none-eabihf missing (rustup target add thumbv7em-none-eabihf)" >&2; exit 2; }
command -v python3 >/dev/null \
    || { echo "build.sh: python3 missing (it reads the ELF's section headers)" >&2; exit 2; }

cargo build --release --locked

elf=target/thumbv7em-none-eabihf/release/seam-board-stm32h7
python3 - "$elf" <<'PY'
"""Section sizes of a 32-bit little-endian ELF, from its section headers alone."""
import struct
import sys

path = sys.argv[1]
with open(path, "rb") as f:
    elf = f.read()
if elf[:4] != b"\x7fELF" or elf[4] != 1 or elf[5] != 1:
    sys.exit(f"build.sh: {path} is not a 32-bit little-endian ELF")
shoff, = struct.unpack_from("<I", elf, 0x20)
shentsize, shnum, shstrndx = struct.unpack_from("<HHH", elf, 0x2E)
sections = [struct.unpack_from("<IIIIIIIIII", elf, shoff + i * shentsize) for i in range(shnum)]
names = sections[shstrndx][4]

def name(s):
    start = names + s[0]
    return elf[start:elf.index(b"\0", start)].decode()

SHT_NOBITS, SHF_WRITE, SHF_ALLOC, SHF_EXECINSTR = 8, 1, 2, 4
text = data = bss = 0
print(f"{'section':<14} {'address':>10} {'bytes':>9}")
for s in sections:
    kind, flags, addr, size = s[1], s[2], s[3], s[5]
    if not flags & SHF_ALLOC or size == 0:
        continue
    print(f"{name(s):<14} {addr:#010x} {size:>9}")
    if kind == SHT_NOBITS:
        bss += size
    elif flags & SHF_WRITE:
        data += size
    else:
        text += size
print(f"text {text} B (flash), data {data} B (flash and RAM), bss {bss} B (RAM, not loaded:"
      " .bss, the heap pools, the Node's place)")
print(f"flash image {text + data} B of 2 MiB")
PY
