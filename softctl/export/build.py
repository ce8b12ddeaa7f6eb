"""Compile a generated C tree into a shared library and load it (ctypes), checked.

The library is built with the system C compiler (:func:`softctl._codegen.find_compiler`)
into softctl's compiled-code cache (:func:`softctl._codegen.cache_dir`), under a hash
of every source and header of the tree, the compiler and the flags, so a given
controller is compiled once. Object files of the vendored DAQP (the same for every
model) are cached on their own, so a new model compiles only its own files.

Before a library from the cache is loaded it is checked as the cache's own code is:
the cache directory (created 0700, no symlink), the library and its manifest belong to
this user and are not writable by group or others, and the library's SHA-256 equals
the one the manifest (``.json`` beside it: ``source_sha256``, ``library_sha256``)
recorded when it was built; otherwise it is refused (:class:`CompileError`) rather than
loaded.
"""
from __future__ import annotations

import functools
import hashlib
import json
import os
import shlex
import subprocess
import tempfile
from pathlib import Path

from .._codegen import (UnsafeCacheError, _sha256, cache_dir, find_compiler, secure_cache_dir,
                        verified_library as verified)
from ..errors import InputError

#: compiler flags of the library (on top of -fPIC); -O3 and no errno from libm
CFLAGS = ("-O3", "-fno-math-errno")
#: added to :data:`CFLAGS` when the compiler resolves it (:func:`native_target`): the host's
#: own vector instructions (AVX2/FMA or AVX-512 on x86-64, NEON on arm64)
NATIVE = "-march=native"
PRECISION_FLAGS = {"double": (), "single": ("-DSOFTCTL_SINGLE", "-DDAQP_SINGLE_PRECISION", "-Dcasadi_real=float")}


class CompileError(InputError):
    """The generated C could not be compiled, or a cached library failed its checks."""


def _checked_dir(d: Path) -> Path:
    """``d`` created 0700 and checked by the compiled-code cache's rules
    (:func:`softctl._codegen.secure_cache_dir`); a failure is a :class:`CompileError`."""
    try:
        return secure_cache_dir(d)
    except UnsafeCacheError as e:
        raise CompileError(f"{e}: refusing to load compiled code from it") from None


@functools.lru_cache(maxsize=None)
def native_target(cc: str) -> str | None:
    """What ``-march=native`` means for the compiler ``cc`` on this machine: the target
    options its driver expands the flag to (gcc: ``-march=rocketlake -mavx2 ...``; clang:
    ``-target-cpu`` and its ``-target-feature`` list), or None when ``cc`` refuses the flag
    or passes it on unexpanded. It is part of the library's cache key, so that a library
    built for one processor is never loaded on another (a home directory, and so the
    cache, shared by machines with different processors)."""
    try:
        r = subprocess.run([cc, NATIVE, "-###", "-x", "c", "-c", os.devnull, "-o", os.devnull],
                           capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.SubprocessError):
        return None
    if r.returncode != 0:
        return None
    opts = []
    for line in r.stderr.splitlines():
        try:
            words = shlex.split(line)
        except ValueError:
            continue
        if not words or "cc1" not in Path(words[0]).name and "-cc1" not in words:
            continue              # the compiler proper's command line only (not the driver's echo)
        for prev, w in zip([""] + words, words):
            if w.startswith("-m") or prev in ("-target-cpu", "-target-feature", "--param"):
                opts.append(w)
    cpu = [w for w in opts if w.startswith("-march=") and w != NATIVE]
    if not cpu and not any(w for w in opts if w != "native" and not w.startswith("-m")):
        return None
    return " ".join(opts)


def _compile(cc, flags, src: Path, includes, obj: Path) -> None:
    cmd = [cc, *flags, "-fPIC", *(f"-I{i}" for i in includes), "-c", str(src), "-o", str(obj)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    if r.returncode != 0:
        raise CompileError(f"compiling {src.name} failed: {r.stderr.strip()[:2000]}")


def build_library(tree, precision: str = "double", cflags=None, compiler: str | None = None) -> Path:
    """Compile ``tree`` (:class:`~softctl.export.c_tree.CTree`) into a checked shared library.

    Parameters
    ----------
    tree : the written tree
    precision : ``"double"`` or ``"single"``
    cflags : compiler flags replacing the default, :data:`CFLAGS` and :data:`NATIVE` when the
        compiler resolves it (e.g. ``("-O2",)``, or :data:`CFLAGS` alone for code that runs on
        any processor of the architecture)
    compiler : C compiler (default: :func:`softctl._codegen.find_compiler`)

    Returns
    -------
    path of the library in the cache
    """
    if precision not in PRECISION_FLAGS:
        raise InputError(f"precision = {precision!r}; allowed: {', '.join(PRECISION_FLAGS)}")
    cc = compiler or find_compiler()
    if not cc:
        raise CompileError("the C backend needs a C compiler ($CC, gcc, cc or clang on PATH)")
    native = native_target(cc)
    base = tuple(cflags) if cflags is not None else CFLAGS + ((NATIVE,) if native else ())
    flags = base + PRECISION_FLAGS[precision]
    root = Path(tree.path)
    cache = _checked_dir(Path(cache_dir()) / "c")
    objdir = _checked_dir(cache / "obj")
    # -march=native is keyed by the processor it resolved to
    tag = (cc + "\0" + "\0".join(flags) + ("\0" + (native or "") if NATIVE in flags else "")).encode()
    includes = [root / i for i in tree.include_dirs]
    headers_all = b"".join(p.read_bytes() for i in includes for p in sorted(i.glob("*.h")))
    headers_daqp = b"".join(p.read_bytes() for p in sorted((root / "daqp" / "include").glob("*.h")))
    objs, lib_key = [], hashlib.sha256(tag)
    for rel in tree.sources:
        src = root / rel
        hdr = headers_daqp if rel.startswith("daqp/") else headers_all
        key = hashlib.sha256(tag + hdr + src.read_bytes()).hexdigest()[:24]
        lib_key.update(key.encode())
        obj = objdir / f"{Path(rel).stem}_{key}.o"
        if not obj.exists():
            with tempfile.TemporaryDirectory(dir=objdir) as tmp:
                t = Path(tmp) / "x.o"
                _compile(cc, flags, src, includes, t)
                os.replace(t, obj)
        objs.append(obj)
    lib = cache / f"softctl_c_{lib_key.hexdigest()[:24]}.so"
    if not verified(lib, lib_key.hexdigest()):      # missing, or failing its checks: build it anew
        with tempfile.TemporaryDirectory(dir=cache) as tmp:
            t = Path(tmp) / "lib.so"
            r = subprocess.run([cc, "-shared", "-o", str(t), *map(str, objs), "-lm"],
                               capture_output=True, text=True, timeout=600)
            if r.returncode != 0:
                raise CompileError(f"linking the C library failed: {r.stderr.strip()[:2000]}")
            os.chmod(t, 0o700)
            man = Path(tmp) / "lib.json"
            man.write_text(json.dumps({"source_sha256": lib_key.hexdigest(), "library_sha256": _sha256(t)}))
            os.replace(man, lib.with_suffix(".json"))
            os.replace(t, lib)       # atomic: a concurrent process sees all or nothing
    return lib


def load_library(lib: Path):
    """``ctypes.CDLL`` of a library built by :func:`build_library`, after its checks.

    What is loaded is a private copy of exactly the bytes that were checked (written into
    the checked cache directory, loaded, then unlinked; the mapping stays): a change to the
    cached file after the check, even in place while the library is in use, can neither
    reach the process nor alter the pages it runs.
    """
    import ctypes

    lib = Path(lib)
    cache = _checked_dir(lib.parent)
    refused = CompileError(f"cached library {lib} failed its checks (owner, permissions or the hash "
                           f"recorded when it was built): not loaded")
    if not verified(lib):
        raise refused
    data = lib.read_bytes()
    try:
        recorded = json.loads(lib.with_suffix(".json").read_text()).get("library_sha256")
    except (OSError, ValueError, AttributeError):
        raise refused from None
    if hashlib.sha256(data).hexdigest() != recorded:      # changed between the check and the read
        raise refused
    with tempfile.TemporaryDirectory(dir=cache) as tmp:
        copy = Path(tmp) / lib.name
        fd = os.open(copy, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o700)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        return ctypes.CDLL(str(copy))
