"""Compile a generated C tree into a shared library and load it (ctypes), checked.

The library is built with the system C compiler (:func:`softctl._codegen.find_compiler`)
into softctl's compiled-code cache (:func:`softctl._codegen.cache_dir`), under a hash
of every source and header of the tree, the compiler and the flags, so a given
controller is compiled once. Object files of the vendored DAQP (the same for every
model) are cached on their own, so a new model compiles only its own files; the files
to compile are compiled in parallel, one per core this process may use. The library is
linked with the tree's version script (``softctl.map``, :data:`EXPORTS_MAP`): it exports the
``softctl_*`` names only, vendored DAQP's functions are local to it.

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
#: own instructions (AVX2/FMA or AVX-512 on x86-64; e.g. dotprod or SVE on arm64)
NATIVE = "-march=native"
PRECISION_FLAGS = {"double": (), "single": ("-DSOFTCTL_SINGLE", "-DDAQP_SINGLE_PRECISION", "-Dcasadi_real=float")}
#: the tree's linker version script (``softctl.map``): the library exports the ``softctl_*``
#: names only, and vendored DAQP's functions (``setup_daqp``, ``daqp_solve``, ...) are local to
#: it, bound inside it, so another DAQP in the same process neither clashes with them nor takes
#: their calls. At the link, not by compiling with ``-fvisibility=hidden``: the objects, and so
#: the step's arithmetic, stay exactly what they were (hidden functions may be inlined where
#: exported ones are not, and the contracted multiply-adds then round differently).
EXPORTS_MAP = "softctl.map"


class CompileError(InputError):
    """The generated C could not be compiled, or a cached library failed its checks."""


def _checked_dir(d: Path) -> Path:
    """``d`` created 0700 and checked by the compiled-code cache's rules
    (:func:`softctl._codegen.secure_cache_dir`); a failure is a :class:`CompileError`."""
    try:
        return secure_cache_dir(d)
    except UnsafeCacheError as e:
        raise CompileError(f"{e}: refusing to load compiled code from it") from None


#: a loop the probe of :func:`native_target` compiles and assembles with the flags
_PROBE = "void f(double *restrict a, const double *restrict b, int n) { int i; for (i = 0; i < n; i++) a[i] += 2.0 * b[i]; }\n"


def host_flags(flags) -> tuple:
    """The flags among ``flags`` whose meaning depends on the processor (``-march=native``,
    ``-mcpu=native``, ``-mtune=native``, ...)."""
    return tuple(f for f in flags if f.endswith("=native"))


@functools.lru_cache(maxsize=None)
def native_target(cc: str, flags: tuple = (NATIVE,)) -> str | None:
    """What the processor-dependent ``flags`` (default ``-march=native``) mean for the
    compiler ``cc`` on this machine: the target options its driver expands them to (gcc:
    ``-march=rocketlake -mavx2 ...``; clang: ``-target-cpu`` and its ``-target-feature``
    list), or None when ``cc`` refuses them, cannot compile and assemble a vectorised loop
    with them (a compiler newer than its assembler), or passes them on unexpanded. It is
    part of the library's cache key, so that a library built for one processor is never
    loaded on another (a home directory, and so the cache, shared by machines with
    different processors)."""
    try:
        with tempfile.TemporaryDirectory() as tmp:
            src = Path(tmp) / "probe.c"
            src.write_text(_PROBE)
            built = subprocess.run([cc, "-O3", *flags, "-c", str(src), "-o", str(Path(tmp) / "probe.o")],
                                   capture_output=True, text=True, timeout=60).returncode == 0
        r = subprocess.run([cc, *flags, "-###", "-x", "c", "-c", os.devnull, "-o", os.devnull],
                           capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.SubprocessError):
        return None
    if not built or r.returncode != 0:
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
                opts.append(w if prev != "-target-cpu" else f"-target-cpu={w}")
    # each flag resolved: gcc names the processor in the same option, clang as its target cpu
    for f in flags:
        opt = f.split("=", 1)[0] + "="
        if not any(w.startswith(opt) and w != f for w in opts) and \
                not any(w.startswith("-target-cpu=") and w != "-target-cpu=native" for w in opts):
            return None
    return " ".join(opts)


def _compile(cc, flags, src: Path, includes, obj: Path) -> None:
    cmd = [cc, *flags, "-fPIC", *(f"-I{i}" for i in includes), "-c", str(src), "-o", str(obj)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    if r.returncode != 0:
        raise CompileError(f"compiling {src.name} failed: {r.stderr.strip()[:2000]}")


def _compile_all(cc, flags, jobs, includes, objdir: Path) -> None:
    """Compile each ``(source, object)`` of ``jobs`` into the object cache, as many at a time
    as this process may use cores, the largest sources first (the model's generated code is
    half of a tree's compile time). Each object is written under a temporary name and moved
    into place whole. After a failure no further compile starts; the failure is raised
    (:class:`CompileError`) once the compiles running have ended, and the objects that did
    compile stay cached."""
    if not jobs:
        return
    jobs = sorted(jobs, key=lambda j: j[0].stat().st_size, reverse=True)

    def one(job):
        src, obj = job
        with tempfile.TemporaryDirectory(dir=objdir) as tmp:
            t = Path(tmp) / "x.o"
            _compile(cc, flags, src, includes, t)
            os.replace(t, obj)

    try:
        workers = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):          # no affinity on macOS and Windows
        workers = os.cpu_count() or 1
    workers = max(1, min(workers, len(jobs)))
    if workers == 1:
        for job in jobs:
            one(job)
        return
    from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor, wait

    with ThreadPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(one, job) for job in jobs]
        wait(futures, return_when=FIRST_EXCEPTION)
        for f in futures:
            f.cancel()                    # not started yet: a failed build compiles no more
    for f in futures:
        if not f.cancelled() and f.exception() is not None:
            raise f.exception()


def build_library(tree, precision: str = "double", cflags=None, compiler: str | None = None) -> Path:
    """Compile ``tree`` (:class:`~softctl.export.c_tree.CTree`) into a checked shared library.

    Parameters
    ----------
    tree : the written tree
    precision : ``"double"`` or ``"single"``
    cflags : compiler flags replacing the default, :data:`CFLAGS` and :data:`NATIVE` when the
        compiler resolves it (if the build with it fails all the same, it is built again
        without); e.g. ``("-O2",)``, or :data:`CFLAGS` alone for code that runs on any
        processor of the architecture. Processor-dependent flags (``-mcpu=native``, ...) key
        the cache by what they resolve to, and are refused when they do not resolve.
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
    if cflags is None:
        if native_target(cc) is not None:
            try:
                return _build(tree, cc, CFLAGS + (NATIVE,) + PRECISION_FLAGS[precision])
            except CompileError:
                pass          # the compiler resolves the flag but cannot build this with it
        return _build(tree, cc, CFLAGS + PRECISION_FLAGS[precision])
    hd = host_flags(cflags)
    if hd and native_target(cc, hd) is None:
        raise CompileError(f"{' '.join(hd)}: {cc} does not resolve it to this processor, so the "
                           f"compiled-code cache cannot be keyed by the processor; leave it out")
    return _build(tree, cc, tuple(cflags) + PRECISION_FLAGS[precision])


def _build(tree, cc, flags) -> Path:
    """:func:`build_library` with the flags decided."""
    root = Path(tree.path)
    cache = _checked_dir(Path(cache_dir()) / "c")
    objdir = _checked_dir(cache / "obj")
    # processor-dependent flags are keyed by what they resolved to on this machine
    hd = host_flags(flags)
    tag = (cc + "\0" + "\0".join(flags) + ("\0" + (native_target(cc, hd) or "") if hd else "")).encode()
    includes = [root / i for i in tree.include_dirs]
    headers_all = b"".join(p.read_bytes() for i in includes for p in sorted(i.glob("*.h")))
    headers_daqp = b"".join(p.read_bytes() for p in sorted((root / "daqp" / "include").glob("*.h")))
    objs, lib_key, missing = [], hashlib.sha256(tag), []
    for rel in tree.sources:
        src = root / rel
        hdr = headers_daqp if rel.startswith("daqp/") else headers_all
        key = hashlib.sha256(tag + hdr + src.read_bytes()).hexdigest()[:24]
        lib_key.update(key.encode())
        obj = objdir / f"{Path(rel).stem}_{key}.o"
        if not obj.exists():
            missing.append((src, obj))
        objs.append(obj)
    _compile_all(cc, flags, missing, includes, objdir)
    exports = root / EXPORTS_MAP
    exports_map = exports.read_bytes() if exports.is_file() else None
    if exports_map is not None:
        lib_key.update(b"\0exports\0" + exports_map)
    lib = cache / f"softctl_c_{lib_key.hexdigest()[:24]}.so"
    if not verified(lib, lib_key.hexdigest()):      # missing, or failing its checks: build it anew
        with tempfile.TemporaryDirectory(dir=cache) as tmp:
            t = Path(tmp) / "lib.so"
            link = [cc, "-shared", "-o", str(t), *map(str, objs), "-lm"]
            link_exports = []
            if exports_map is not None:
                # by a name of its own beside the link: -Wl, would split a path with a comma
                (Path(tmp) / EXPORTS_MAP).write_bytes(exports_map)
                link_exports = [f"-Wl,--version-script={EXPORTS_MAP}"]
            r = subprocess.run(link + link_exports, capture_output=True, text=True, timeout=600, cwd=tmp)
            if r.returncode != 0 and link_exports:
                # a linker without version scripts (not GNU ld, gold or lld): DAQP's names exported
                # too; ctypes loads the library RTLD_LOCAL, so they reach no other library, but a
                # DAQP in the global namespace (an executable's, an RTLD_GLOBAL library's) could
                # take its calls
                r = subprocess.run(link, capture_output=True, text=True, timeout=600)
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
