"""Compile a CasADi function to C once and cache the shared library on disk.

The SX virtual machine evaluates the EKF's measurement model (exact eq. 19 with its
Jacobian) in ~10 us; the same function compiled with ``-O2`` runs in ~1-3 us. The
library is cached under ``$SOFTCTL_CACHE`` (default ``~/.cache/softctl``), keyed by
the SHA-1 of the generated C source, so a function is compiled once per machine.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

from ..errors import InputError


def cache_dir() -> Path:
    d = os.environ.get("SOFTCTL_CACHE")
    return Path(d) if d else Path.home() / ".cache" / "softctl"


def compile_function(f):
    """A ``casadi.external`` equal to the casadi.Function ``f``, from compiled C code.

    Raises :class:`~softctl.errors.InputError` when no C compiler (``$CC``, gcc or cc)
    is found or the compilation fails.
    """
    import casadi as ca

    cc = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")
    if cc is None:
        raise InputError("compiling the EKF model needs a C compiler ($CC, gcc or cc on PATH); "
                         "use compile=False")
    name = f.name()
    cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    cg.add(f)
    src = cg.dump()
    key = hashlib.sha1(src.encode()).hexdigest()[:16]
    root = cache_dir()
    lib = root / f"{name}_{key}.so"
    if not lib.exists():
        root.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=root) as tmp:
            c_file = Path(tmp) / f"{name}.c"
            c_file.write_text(src)
            out = Path(tmp) / lib.name
            r = subprocess.run([cc, "-O2", "-fPIC", "-shared", str(c_file), "-o", str(out), "-lm"],
                               capture_output=True, text=True)
            if r.returncode != 0:
                raise InputError(f"compiling {name} with {cc} failed: {r.stderr.strip()[:300]}")
            os.replace(out, lib)          # atomic: concurrent processes see a whole file
    return ca.external(name, str(lib))
