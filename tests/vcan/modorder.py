#!/usr/bin/env python3
"""Resolves the insmod order of kernel modules from the modules themselves.

    python3 modorder.py [--copy-to DIR] [--label TEXT] MODDIR MODULE...

MODDIR is a kernel's lib/modules/<version> directory. Every module under MODDIR/kernel
(*.ko, *.ko.xz, *.ko.zst, *.ko.gz) is indexed by name, '-' and '_' counting as the same
character. For each requested MODULE, its `depends=` field is read from its modinfo strings
(the NUL-separated key=value strings of the ELF's .modinfo section; a file that is not ELF
is taken as modinfo strings as a whole, as the tests' fixtures are) and followed
transitively. The result is a topological order, dependencies first: requested modules in
the order given, each one's dependencies before it, visited by name. A module that
MODDIR/modules.builtin lists is built into the kernel: it is reported and not loaded.

stdout: one line, the modules to insmod in order, by file name without .ko (e.g. can-raw).
stderr: one line for the log, each module with its file and dependencies.
--copy-to DIR writes each module, decompressed, to DIR/<name>.ko.

A missing module or a dependency cycle is an error naming the module (and who needs it):
exit status 1. Python 3.11 standard library only; .ko.zst needs the zstd command.
"""

from __future__ import annotations

import argparse
import gzip
import lzma
import os
import shutil
import struct
import subprocess
import sys
from dataclasses import dataclass, field

SUFFIXES = (".ko", ".ko.xz", ".ko.zst", ".ko.gz")


class ModError(Exception):
    """A module that cannot be found, read or ordered."""


def norm(name: str) -> str:
    """A module name as the kernel compares it: '-' and '_' are the same."""
    return name.replace("-", "_")


def split_module_file(filename: str) -> tuple[str, str] | None:
    """(name, suffix) of a module file name, or None if it is not one."""
    for suffix in sorted(SUFFIXES, key=len, reverse=True):
        if filename.endswith(suffix) and len(filename) > len(suffix):
            return filename[: -len(suffix)], suffix
    return None


def read_module(path: str) -> bytes:
    """The module's ELF object, decompressed."""
    try:
        if path.endswith(".ko.xz"):
            with open(path, "rb") as f:
                return lzma.decompress(f.read())
        if path.endswith(".ko.gz"):
            with open(path, "rb") as f:
                return gzip.decompress(f.read())
        if path.endswith(".ko.zst"):
            zstd = shutil.which("zstd")
            if zstd is None:
                raise ModError(f"{path} is zstd-compressed and there is no zstd command to decompress it (apt-get install zstd)")
            proc = subprocess.run([zstd, "-q", "-d", "-c", path], capture_output=True, check=False)
            if proc.returncode != 0:
                raise ModError(f"zstd -d {path} failed: {proc.stderr.decode(errors='replace').strip()}")
            return proc.stdout
        with open(path, "rb") as f:
            return f.read()
    except (OSError, lzma.LZMAError, EOFError, gzip.BadGzipFile) as e:
        raise ModError(f"cannot read {path}: {e}") from e


def elf_section(data: bytes, wanted: str) -> bytes | None:
    """The contents of section `wanted` of an ELF object, or None if it has none."""
    if len(data) < 0x40:
        raise ModError("truncated ELF header")
    if data[4] == 2:  # ELFCLASS64: e_shoff (8 bytes) at 0x28, then e_flags
        shoff_fmt, shoff_at, shdr = "Q", 0x28, "IIQQQQIIQQ"
    elif data[4] == 1:  # ELFCLASS32: e_shoff (4 bytes) at 0x20
        shoff_fmt, shoff_at, shdr = "I", 0x20, "IIIIIIIIII"
    else:
        raise ModError(f"unknown ELF class {data[4]}")
    end = "<" if data[5] == 1 else ">"
    try:
        # e_shoff, e_flags, e_ehsize, e_phentsize, e_phnum, e_shentsize, e_shnum, e_shstrndx
        shoff, _flags, _ehsize, _phentsize, _phnum, shentsize, shnum, shstrndx = struct.unpack_from(
            end + shoff_fmt + "IHHHHHH", data, shoff_at
        )
        if shoff == 0:
            return None
        sections = []
        first = struct.unpack_from(end + shdr, data, shoff)
        if shnum == 0:  # more than 0xff00 sections: the count is in section 0
            shnum = first[5]
        if shstrndx == 0xFFFF:
            shstrndx = first[6]
        for i in range(shnum):
            s = struct.unpack_from(end + shdr, data, shoff + i * shentsize)
            sections.append((s[0], s[4], s[5]))  # sh_name, sh_offset, sh_size
        _, str_off, str_size = sections[shstrndx]
        strtab = data[str_off : str_off + str_size]
        for name_off, off, size in sections:
            name = strtab[name_off : strtab.find(b"\0", name_off)].decode(errors="replace")
            if name == wanted:
                if off + size > len(data):
                    raise ModError(f"section {wanted} runs past the end of the file")
                return data[off : off + size]
    except (struct.error, IndexError) as e:
        raise ModError(f"malformed ELF: {e}") from e
    return None


def modinfo(data: bytes) -> list[tuple[str, str]]:
    """The (key, value) modinfo strings of a module (ELF) or of a bare modinfo fixture."""
    if data[:4] == b"\x7fELF":
        section = elf_section(data, ".modinfo")
        if section is None:
            raise ModError("no .modinfo section")
    else:
        section = data
    out = []
    for raw in section.split(b"\0"):
        text = raw.decode(errors="replace")
        if "=" in text:
            key, value = text.split("=", 1)
            out.append((key, value))
    return out


@dataclass
class Module:
    name: str  # the file name without its suffix, e.g. can-raw
    path: str
    suffix: str
    depends: list[str] = field(default_factory=list)

    @property
    def filename(self) -> str:
        return self.name + self.suffix


class Index:
    """Every module file under MODDIR/kernel, and MODDIR/modules.builtin if shipped."""

    def __init__(self, moddir: str):
        self.moddir = moddir
        self.tree = os.path.join(moddir, "kernel")
        if not os.path.isdir(self.tree):
            raise ModError(f"no directory {self.tree}")
        self.files: dict[str, list[tuple[str, str, str]]] = {}
        for top, dirs, names in os.walk(self.tree):
            dirs.sort()
            for filename in sorted(names):
                split = split_module_file(filename)
                if split:
                    name, suffix = split
                    self.files.setdefault(norm(name), []).append((name, suffix, os.path.join(top, filename)))
        self.builtin: set[str] | None = None
        builtin = os.path.join(moddir, "modules.builtin")
        if os.path.isfile(builtin):
            self.builtin = set()
            with open(builtin, encoding="utf-8", errors="replace") as f:
                for line in f:
                    split = split_module_file(os.path.basename(line.strip()))
                    if split:
                        self.builtin.add(norm(split[0]))
        self.loaded: dict[str, Module] = {}

    def is_builtin(self, name: str) -> bool:
        return self.builtin is not None and norm(name) in self.builtin

    def get(self, name: str, needed_by: str | None) -> Module:
        key = norm(name)
        if key in self.loaded:
            return self.loaded[key]
        who = f"needed by {needed_by}" if needed_by else "requested"
        found = self.files.get(key)
        if not found:
            where = f"module {name} ({who}) is not under {self.tree}"
            if self.builtin is None:
                raise ModError(f"{where}, and there is no modules.builtin to tell whether it is built in")
            raise ModError(f"{where} nor built in (modules.builtin)")
        if len(found) > 1:
            paths = ", ".join(os.path.relpath(p, self.tree) for _, _, p in found)
            raise ModError(f"module {name} ({who}) is ambiguous: {paths}")
        fname, suffix, path = found[0]
        try:
            info = modinfo(read_module(path))
        except ModError as e:
            raise ModError(f"module {name} ({who}): {e}") from e
        module = Module(fname, path, suffix)
        for key_, value in info:
            if key_ == "name" and norm(value) != key:
                raise ModError(f"module file {path} says name={value}")
            if key_ == "depends":
                module.depends += [d for d in value.split(",") if d]
        self.loaded[key] = module
        return module


def resolve(index: Index, requested: list[str]) -> tuple[list[Module], list[str]]:
    """(modules in insmod order, requested-or-needed modules that are built in)."""
    order: list[Module] = []
    builtin: list[str] = []
    done: set[str] = set()
    path: list[str] = []  # the modules being visited, outermost first

    def visit(name: str, needed_by: str | None) -> None:
        key = norm(name)
        if key in done:
            return
        keys = [norm(p) for p in path]
        if key in keys:
            cycle = path[keys.index(key) :] + [name]
            raise ModError(f"dependency cycle: {' -> '.join(cycle)} (module {name} needs itself)")
        if index.is_builtin(name):
            builtin.append(name)
            done.add(key)
            return
        module = index.get(name, needed_by)
        path.append(module.name)
        for dep in sorted(set(module.depends), key=norm):
            visit(dep, module.name)
        path.pop()
        done.add(key)
        order.append(module)

    for name in requested:
        visit(name, None)
    return order, builtin


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("moddir", help="a kernel's lib/modules/<version> directory")
    ap.add_argument("modules", nargs="+", help="the modules needed (their dependencies are found)")
    ap.add_argument("--copy-to", metavar="DIR", help="write each module, decompressed, to DIR/<name>.ko")
    ap.add_argument("--label", default="modules", help="what to call this set in the log line")
    args = ap.parse_args(argv)
    try:
        index = Index(args.moddir)
        order, builtin = resolve(index, args.modules)
        if args.copy_to:
            os.makedirs(args.copy_to, exist_ok=True)
            for m in order:
                dst = os.path.join(args.copy_to, m.name + ".ko")
                data = read_module(m.path)
                with open(dst, "wb") as f:
                    f.write(data)
    except ModError as e:
        print(f"modorder: ERROR: {e}", file=sys.stderr)
        return 1
    parts = [f"{m.filename} (depends: {','.join(m.depends) or '-'})" for m in order]
    line = f"{args.label}: requested {' '.join(args.modules)}; insmod order: {', '.join(parts) or 'none'}"
    if builtin:
        line += f"; built in (modules.builtin), not loaded: {' '.join(builtin)}"
    print(line, file=sys.stderr)
    print(" ".join(m.name for m in order))
    return 0


if __name__ == "__main__":
    sys.exit(main())
