"""Fast numeric calls of CasADi functions on the hot paths (MPC step, EKF step).

Two things make a CasADi call from Python slow: the SX virtual machine (a mapped
tip-and-Jacobian evaluation of ExtenSA with the exact payload solve is ~6000
instructions per horizon stage) and the Python-side argument conversion (~15 us per
call). :class:`FastFunction` removes both where it can:

* the function is generated as C and compiled with the system C compiler into a
  shared library, cached on disk under a hash of the generated code (so the
  compiler runs once per model and option set, ~1-2 s), then loaded with
  ``casadi.external``; without a compiler (or with ``SOFTCTL_NO_COMPILE=1``) the
  SX function is used as it is, with identical results;
* it is called through ``Function.buffer()`` on numpy arrays that stay allocated,
  so a call is one C function call; outputs are read from those arrays.

The cache directory is ``$SOFTCTL_CACHE`` or ``<tempdir>/softctl-casadi-<uid>``.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np


def cache_dir() -> Path:
    d = os.environ.get("SOFTCTL_CACHE")
    if d:
        return Path(d)
    uid = os.getuid() if hasattr(os, "getuid") else 0
    return Path(tempfile.gettempdir()) / f"softctl-casadi-{uid}"


def find_compiler() -> str | None:
    """The C compiler to use (``$CC``, gcc, cc, clang), or None."""
    if os.environ.get("SOFTCTL_NO_COMPILE", "") not in ("", "0"):
        return None
    for cc in (os.environ.get("CC"), "gcc", "cc", "clang"):
        if cc and shutil.which(cc):
            return cc
    return None


def compile_function(fun, compiler: str | None = "auto"):
    """``casadi.external`` of ``fun`` compiled to C, or None when it cannot be compiled.

    The library is cached under a hash of the generated source; a failed compile
    (missing compiler, error) returns None so that the caller keeps the SX function.
    """
    import casadi as ca

    cc = find_compiler() if compiler == "auto" else compiler
    if not cc:
        return None
    d = cache_dir()
    try:
        d.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=d) as tmp:
            cwd = os.getcwd()
            os.chdir(tmp)
            try:
                fun.generate(f"{fun.name()}.c", {"with_header": False})
            finally:
                os.chdir(cwd)
            src = Path(tmp) / f"{fun.name()}.c"
            code = src.read_bytes()
            key = hashlib.sha1(code + cc.encode()).hexdigest()[:16]
            lib = d / f"{fun.name()}_{key}.so"
            if not lib.exists():
                out = Path(tmp) / "lib.so"
                subprocess.run([cc, "-O2", "-fPIC", "-shared", str(src), "-o", str(out), "-lm"],
                               check=True, capture_output=True, timeout=300)
                os.replace(out, lib)       # atomic: a concurrent process sees all or nothing
        return ca.external(fun.name(), str(lib))
    except (OSError, subprocess.SubprocessError, RuntimeError):
        return None


class FastFunction:
    """A CasADi function with dense inputs/outputs, called on preallocated numpy buffers.

    Parameters
    ----------
    fun : casadi.Function with dense inputs and outputs
    compile : "auto" (compile when a C compiler is found), False, or a compiler name

    Attributes
    ----------
    inputs, outputs : lists of numpy arrays, one per input/output, each holding the
        values in CasADi's column-major order as a C-contiguous array of shape
        ``(columns, rows)`` (so a ``(n, N)`` mapped input is an ``(N, n)`` array).
    compiled : whether the compiled library is in use
    """

    def __init__(self, fun, compile="auto"):
        ext = compile_function(fun, "auto" if compile is True else compile) if compile else None
        self.compiled = ext is not None
        self.fun = ext if ext is not None else fun
        self.inputs = [np.zeros((fun.size2_in(i), fun.size1_in(i))) for i in range(fun.n_in())]
        self.outputs = [np.zeros((fun.size2_out(i), fun.size1_out(i))) for i in range(fun.n_out())]
        for i in range(fun.n_in()):
            if fun.nnz_in(i) != fun.numel_in(i):
                raise TypeError(f"input {i} of {fun.name()} is sparse; FastFunction needs dense")
        for i in range(fun.n_out()):
            if fun.nnz_out(i) != fun.numel_out(i):
                raise TypeError(f"output {i} of {fun.name()} is sparse; FastFunction needs dense")
        self._buf, self._eval = self.fun.buffer()
        for i, a in enumerate(self.inputs):
            self._buf.set_arg(i, memoryview(a))
        for i, a in enumerate(self.outputs):
            self._buf.set_res(i, memoryview(a))

    def __call__(self):
        """Evaluate on the current contents of :attr:`inputs`; results land in :attr:`outputs`."""
        self._eval()
        return self.outputs
