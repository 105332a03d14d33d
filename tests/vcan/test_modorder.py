"""Tests of tests/vcan/modorder.py on fake modules made in a temporary directory.

    python3 -m unittest -v tests/vcan/test_modorder.py

A fake module is a file of NUL-separated modinfo strings (name=a\\0depends=b,c\\0), plain or
compressed, or a minimal ELF object with a .modinfo section.
"""

from __future__ import annotations

import contextlib
import gzip
import io
import lzma
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import unittest
from unittest import mock

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import modorder  # noqa: E402


def modinfo_bytes(name: str, depends: str, extra: str = "") -> bytes:
    strings = ["license=GPL", f"depends={depends}", f"name={modorder.norm(name)}"]
    if extra:
        strings.append(extra)
    return b"".join(s.encode() + b"\0" for s in strings)


def elf64(sections: list[tuple[str, bytes]]) -> bytes:
    """A minimal little-endian ELF64 relocatable object holding `sections`."""
    names = [""] + [n for n, _ in sections] + [".shstrtab"]
    shstrtab = b""
    name_off = []
    for n in names:
        name_off.append(len(shstrtab))
        shstrtab += n.encode() + b"\0"
    blobs = [b""] + [d for _, d in sections] + [shstrtab]
    body = b""
    offsets = []
    for blob in blobs:
        offsets.append(64 + len(body))
        body += blob
    shoff = 64 + len(body)
    ident = b"\x7fELF" + bytes([2, 1, 1]) + bytes(9)
    header = ident + struct.pack("<HHIQQQIHHHHHH", 1, 62, 1, 0, 0, shoff, 0, 64, 0, 0, 64, len(blobs), len(blobs) - 1)
    shdrs = b""
    for i, blob in enumerate(blobs):
        kind = 0 if i == 0 else (3 if i == len(blobs) - 1 else 1)
        shdrs += struct.pack("<IIQQQQIIQQ", name_off[i], kind, 0, 0, offsets[i] if i else 0, len(blob), 0, 0, 1, 0)
    return header + body + shdrs


class Fixture:
    """lib/modules/<ver> of a fake kernel."""

    def __init__(self, root: str, builtin: list[str] | None = None):
        self.moddir = os.path.join(root, "lib", "modules", "9.9.9-test")
        os.makedirs(os.path.join(self.moddir, "kernel"))
        if builtin is not None:
            with open(os.path.join(self.moddir, "modules.builtin"), "w") as f:
                for b in builtin:
                    f.write(f"kernel/builtin/{b}.ko\n")

    def add(self, name: str, depends: str = "", compress: str = "", subdir: str = "misc", data: bytes | None = None) -> bytes:
        if data is None:
            data = modinfo_bytes(name, depends)
        if compress == "xz":
            stored = lzma.compress(data)
        elif compress == "gz":
            stored = gzip.compress(data)
        elif compress == "zst":
            stored = subprocess.run(["zstd", "-q", "-c"], input=data, capture_output=True, check=True).stdout
        else:
            stored = data
        d = os.path.join(self.moddir, "kernel", subdir)
        os.makedirs(d, exist_ok=True)
        path = os.path.join(d, name + ".ko" + (f".{compress}" if compress else ""))
        with open(path, "wb") as f:
            f.write(stored)
        return data

    def order(self, *requested: str) -> list[str]:
        order, _ = modorder.resolve(modorder.Index(self.moddir), list(requested))
        return [m.name for m in order]


class ModOrderTest(unittest.TestCase):
    def setUp(self):
        self.tmp = tempfile.mkdtemp(prefix="modorder-test-")
        self.addCleanup(shutil.rmtree, self.tmp)
        self.fx = Fixture(self.tmp, builtin=["bi"])

    def assertFails(self, *requested: str, contains: list[str]) -> str:
        with self.assertRaises(modorder.ModError) as cm:
            self.fx.order(*requested)
        msg = str(cm.exception)
        for c in contains:
            self.assertIn(c, msg)
        return msg

    def test_chain(self):
        self.fx.add("a", "b", compress="xz")
        self.fx.add("b", "c", compress="gz")
        self.fx.add("c")
        self.assertEqual(self.fx.order("a"), ["c", "b", "a"])
        # Already resolved modules are not repeated.
        self.assertEqual(self.fx.order("b", "a", "c"), ["c", "b", "a"])

    def test_diamond(self):
        # a needs b and c (listed as c,b), both need d: d once, before both; b before c by name.
        self.fx.add("a", "c,b")
        self.fx.add("b", "d", compress="xz")
        self.fx.add("c", "d")
        self.fx.add("d", compress="gz")
        self.assertEqual(self.fx.order("a"), ["d", "b", "c", "a"])

    def test_requested_order_is_kept(self):
        self.fx.add("z")
        self.fx.add("a")
        self.fx.add("m", "z")
        self.assertEqual(self.fx.order("z", "a"), ["z", "a"])
        self.assertEqual(self.fx.order("a", "m"), ["a", "z", "m"])

    def test_dash_underscore(self):
        # The file is can-raw.ko, its modinfo says name=can_raw and others depend on can_raw
        # or can-core: all the same modules.
        self.fx.add("can-raw", "can_core", compress="xz")
        self.fx.add("can_core", compress="gz")
        self.fx.add("top", "can_raw,can-core")
        self.assertEqual(self.fx.order("top"), ["can_core", "can-raw", "top"])
        self.assertEqual(self.fx.order("can_raw"), ["can_core", "can-raw"])
        self.assertEqual(self.fx.order("can-core", "can-raw"), ["can_core", "can-raw"])

    def test_missing(self):
        self.fx.add("a", "b")
        self.fx.add("b", "gone-mod")
        msg = self.assertFails("a", contains=["gone-mod", "needed by b"])
        self.assertNotIn("needed by a", msg)
        self.assertFails("nosuch", contains=["nosuch", "requested"])

    def test_cycle(self):
        self.fx.add("top", "a")
        self.fx.add("a", "b", compress="xz")
        self.fx.add("b", "c")
        self.fx.add("c", "a", compress="gz")
        self.assertFails("top", contains=["cycle", "a -> b -> c -> a"])
        self.fx.add("self", "self")
        self.assertFails("self", contains=["cycle", "self -> self"])

    def test_builtin(self):
        self.fx.add("a", "bi,b")
        self.fx.add("b")
        order, builtin = modorder.resolve(modorder.Index(self.fx.moddir), ["a", "bi"])
        self.assertEqual([m.name for m in order], ["b", "a"])
        self.assertEqual(builtin, ["bi"])

    def test_no_modules_builtin(self):
        fx = Fixture(os.path.join(self.tmp, "other"))
        fx.add("a", "x")
        with self.assertRaises(modorder.ModError) as cm:
            fx.order("a")
        self.assertIn("x (needed by a)", str(cm.exception))
        self.assertIn("no modules.builtin", str(cm.exception))

    def test_ambiguous_and_misnamed(self):
        self.fx.add("dup", subdir="one")
        self.fx.add("dup", subdir="two", compress="xz")
        self.assertFails("dup", contains=["dup", "ambiguous", "one/dup.ko", "two/dup.ko.xz"])
        self.fx.add("liar", data=modinfo_bytes("other", ""))
        self.assertFails("liar", contains=["liar", "name=other"])

    def test_elf_modinfo_section(self):
        # Only .modinfo counts: a depends= string elsewhere in the object is ignored.
        elf = elf64([(".rodata", b"depends=decoy\0"), (".modinfo", modinfo_bytes("e", "b"))])
        self.fx.add("e", data=elf, compress="xz")
        self.fx.add("b")
        self.assertEqual(self.fx.order("e"), ["b", "e"])
        self.fx.add("nomodinfo", data=elf64([(".text", b"\x90")]))
        self.assertFails("nomodinfo", contains=["nomodinfo", ".modinfo"])

    @unittest.skipUnless(shutil.which("zstd"), "no zstd command")
    def test_zstd(self):
        self.fx.add("z", "y", compress="zst")
        self.fx.add("y")
        self.assertEqual(self.fx.order("z"), ["y", "z"])

    def test_zstd_without_command(self):
        with open(os.path.join(self.fx.moddir, "kernel", "z.ko.zst"), "wb") as f:
            f.write(b"\x28\xb5\x2f\xfd")
        with mock.patch.object(modorder.shutil, "which", return_value=None):
            self.assertFails("z", contains=["z.ko.zst", "zstd"])

    def test_cli(self):
        data_a = self.fx.add("mod-a", "mod_b,bi", compress="xz")
        data_b = self.fx.add("mod_b", compress="gz")
        out_dir = os.path.join(self.tmp, "initramfs", "lib", "modules")
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = modorder.main(["--label", "T", "--copy-to", out_dir, self.fx.moddir, "mod-a"])
        self.assertEqual(rc, 0, err.getvalue())
        self.assertEqual(out.getvalue(), "mod_b mod-a\n")
        self.assertIn("T: requested mod-a; insmod order: mod_b.ko.gz (depends: -), mod-a.ko.xz (depends: mod_b,bi)", err.getvalue())
        self.assertIn("built in (modules.builtin), not loaded: bi", err.getvalue())
        self.assertEqual(sorted(os.listdir(out_dir)), ["mod-a.ko", "mod_b.ko"])
        with open(os.path.join(out_dir, "mod-a.ko"), "rb") as f:
            self.assertEqual(f.read(), data_a)
        with open(os.path.join(out_dir, "mod_b.ko"), "rb") as f:
            self.assertEqual(f.read(), data_b)

    def test_cli_error(self):
        self.fx.add("a", "b")
        self.fx.add("b", "a")
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = modorder.main([self.fx.moddir, "a"])
        self.assertEqual(rc, 1)
        self.assertEqual(out.getvalue(), "")
        self.assertIn("ERROR: dependency cycle: a -> b -> a", err.getvalue())


if __name__ == "__main__":
    unittest.main()
