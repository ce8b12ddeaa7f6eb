"""The README's C runs as printed (issue 12, the C part): the ```` ```c ```` block of "The control
step as C" is compiled, verbatim, inside the smallest translation unit it needs (the tree's
headers, a function to return from, the variables it names with values of the sizes the exported
headers give), with the README's own ``cc -I<tree> app.c <tree>/libsoftctl.a -lm`` line and
``-Wall -Wextra -Werror -std=c99 -pedantic``, against a freshly exported tree; the program runs,
every call returns OK, and its command is the Python controller's for the same estimate. The
README's cross-compile line builds the tree for aarch64 with the tree's Makefile (skipped without
``aarch64-linux-gnu-gcc``; CI has none).

The README's ``make -C out/c_extensa``, ``loop_example`` and ``bench_step`` lines are run by
``tests/test_readme.py`` (fenced ```` ```sh ```` block); its strict-flags ``make CFLAGS="..."``
line, an -O2 build of the whole tree that takes longer than this file may, is the one
``tests/test_cexport_review_tree.py`` runs: the flags are checked to be the same here.

Needs a C compiler and make; without them the tests skip, saying so.
"""
from __future__ import annotations

import math
import re
import shlex
import shutil
import struct
import subprocess
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from softctl._codegen import find_compiler

from test_readme import README, _blocks

CC = find_compiler()
pytestmark = pytest.mark.skipif(CC is None or shutil.which("make") is None,
                                reason="no C compiler ($CC, gcc, cc or clang) or no make: the README's C "
                                       "cannot be built")

STRICT = ("-Wall", "-Wextra", "-Werror", "-std=c99", "-pedantic")
#: the tree's sources unoptimised (the model's generated code takes ~15 s at -O2), strict
FAST_CFLAGS = "CFLAGS=-O0 " + " ".join(STRICT)
HORIZON = 4
DT = 0.02
CROSS = "aarch64-linux-gnu-gcc"
EM_AARCH64 = 183


def readme_c() -> str:
    """The README's ```` ```c ```` blocks, verbatim, in order."""
    bodies = ["\n".join(body) for _, kind, body in _blocks(README.read_text()) if kind == "c"]
    assert bodies, "the README has no ```c block"
    return "\n".join(bodies) + "\n"


def readme_inline(pattern: str) -> str:
    """The one inline-code span of the README (`...`, across a line break) matching ``pattern``."""
    prose, fenced = [], False
    for line in README.read_text().splitlines():
        if line.startswith("```"):
            fenced = not fenced
        elif not fenced:
            prose.append(line)
    spans = [" ".join(s.split()) for s in re.findall(r"(?<!`)`([^`]+)`(?!`)", "\n".join(prose))]
    hits = [s for s in spans if re.fullmatch(pattern, s)]
    assert len(hits) == 1, f"README commands matching {pattern!r}: {hits}"
    return hits[0]


#: the translation unit around the snippet: its variables, sized by the exported headers; the
#: snippet's return codes are the program's exit status; what it computed is printed after it
WRAPPER = r'''#include <math.h>
#include <stdio.h>
#include <string.h>
#include "softctl_mpc.h"
#include "softctl_ekf.h"
#include "softctl_demo_ref.h"

static void put(const char *name, const softctl_real *v, int n) {
    int i;
    printf("%s", name);
    for (i = 0; i < n; i++) printf(" %.17g", (double)v[i]);
    printf("\n");
}

static int run(void) {
    softctl_real u_init[SOFTCTL_NX], measured[SOFTCTL_NX], lo[SOFTCTL_NX], hi[SOFTCTL_NX];
    softctl_real ref[SOFTCTL_N * 3], u_out[SOFTCTL_NX], pa;
    softctl_sensors sensors;
    softctl_mpc_info info;
    softctl_ekf_meas meas;
    softctl_ekf_estimate est;
    int channel = SOFTCTL_NX - 1, c, k;
    softctl_mpc_bounds(lo, hi);
    for (c = 0; c < SOFTCTL_NX; c++) {
        u_init[c] = 0;
        measured[c] = (softctl_real)(0.1 * hi[c]);
    }
    for (k = 0; k < SOFTCTL_N; k++)
        for (c = 0; c < 3; c++) ref[k * 3 + c] = (softctl_real)softctl_demo_ref[c];
    memset(&sensors, 0, sizeof(sensors));
    memset(&meas, 0, sizeof(meas));
    meas.pressures = measured;
    memset(&info, 0, sizeof(info));
    info.qp_exitflag = -99;
    pa = (softctl_real)(0.5 * (lo[channel] + hi[channel]));
/* ---- the README's C, verbatim ---- */
@SNIPPET@/* ---- end of the README's C ---- */
    put("ref", ref, 3);
    put("est", est.pressures, SOFTCTL_NX);
    put("payload", &est.payload, 1);
    put("u", u_out, SOFTCTL_NX);
    put("lo", lo, SOFTCTL_NX);
    put("hi", hi, SOFTCTL_NX);
    printf("info %d %d %ld %ld %d\n", info.fallback, info.qp_exitflag, m.steps, e.steps, m.pinned[channel]);
    return 0;
}

int main(void) { return run(); }
'''


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    """The README's model (extensa, with its EKF) exported with a short horizon."""
    from softctl.export import export_c
    from softctl.models import get_model

    out = tmp_path_factory.mktemp("c_tree") / "tree"
    return export_c(get_model("extensa"), out, horizon=HORIZON, dt=DT).path


def _run(argv, cwd, timeout=300):
    r = subprocess.run(argv, cwd=cwd, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{shlex.join(argv)}\nexit {r.returncode}\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
    return r


def test_readme_c_block_compiles_runs_and_steps_like_python(tree, tmp_path):
    # the README's application line: cc -I<tree> app.c <tree>/libsoftctl.a -lm, from the folder
    # that holds its tree path
    line = shlex.split(readme_inline(r"cc -I(\S+) app\.c \S+libsoftctl\.a -lm"))
    tree_dir = Path(line[1][2:])
    assert line[3] == str(tree_dir / "libsoftctl.a")
    work = tmp_path / tree_dir
    shutil.copytree(tree, work)
    _run(["make", "-j2", f"CC={CC}", FAST_CFLAGS, "libsoftctl.a"], work)
    snippet = readme_c()
    (tmp_path / "app.c").write_text(WRAPPER.replace("@SNIPPET@", snippet))
    cc = line[0] if shutil.which(line[0]) else CC
    _run([cc, *line[1:], *STRICT, "-o", "app"], tmp_path)
    r = subprocess.run(["./app"], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, (f"the README's C returned {r.returncode} (its calls' return codes: see the "
                               f"snippet)\n{r.stdout}\n{r.stderr}")
    out = {w[0]: [float(v) for v in w[1:]] for w in (ln.split() for ln in r.stdout.splitlines())}
    u, lo, hi, est = (np.array(out[k]) for k in ("u", "lo", "hi", "est"))
    payload = out["payload"][0]
    fallback, exitflag, steps, ekf_steps, pinned = (int(v) for v in out["info"])
    assert np.all(np.isfinite(u)) and np.all(lo <= u) and np.all(u <= hi), (u, lo, hi)
    assert np.all(np.isfinite(est)) and math.isfinite(payload) and payload >= 0.0
    # one step of each, counted; the step wrote its info (a QP solved, no fallback); unpinned
    assert (steps, ekf_steps, fallback, pinned) == (1, 1, 0, 0), out["info"]
    assert exitflag in (1, 4), exitflag

    # the same step in Python from the same estimate: the snippet passed the right values in
    # the right places (a swapped pair of same-typed arguments compiles, but steers elsewhere)
    from softctl.control.mpc import MPCSettings, RTIController
    from softctl.interfaces import Estimate
    from softctl.models import get_model

    s = replace(MPCSettings(), horizon=HORIZON, dt=DT, qp_solver="daqp", compile=False)
    py = RTIController(get_model("extensa"), s)
    py.set_target(out["ref"])
    u_py = py.make_step(Estimate(t=0.0, pressures=est, payload=payload))
    assert np.max(np.abs(u - u_py)) <= s.qp_tol * py.pscale, (u, u_py)
    assert np.max(np.abs(u)) > 1.0, "the command did not move: the check lost its point"


def test_readme_strict_flags_are_the_ones_the_tree_test_builds_with():
    from test_cexport_review_tree import STRICT as TREE_TEST_STRICT

    line = shlex.split(readme_inline(r'make CFLAGS="[^"]*-Werror[^"]*"'))
    assert line[1] == f"CFLAGS={TREE_TEST_STRICT}"
    assert set(STRICT) <= set(TREE_TEST_STRICT.split())


def _elf_machine(head: bytes) -> tuple:
    """``(class, data, e_machine)`` of an ELF header; class 2 is 64-bit, data 1 little-endian."""
    assert head[:4] == b"\x7fELF", head[:4]
    data = head[5]
    return head[4], data, struct.unpack("<H" if data == 1 else ">H", head[18:20])[0]


def _archive_members(path: Path):
    """The object members' first bytes of a System V / GNU ``ar`` archive."""
    raw = path.read_bytes()
    assert raw[:8] == b"!<arch>\n"
    i, out = 8, []
    while i + 60 <= len(raw):
        name, size = raw[i:i + 16].decode().strip(), int(raw[i + 48:i + 58].decode())
        if not name.startswith("/"):           # "/" symbol table, "//" long names
            out.append((name, raw[i + 60:i + 60 + 64]))
        i += 60 + size + (size & 1)
    return out


@pytest.mark.skipif(shutil.which(CROSS) is None,
                    reason=f"no {CROSS} (apt-get install gcc-aarch64-linux-gnu): the aarch64 cross build is "
                           "not checked here")
def test_readme_cross_compile_line_builds_the_tree_for_aarch64(tree, tmp_path):
    line = shlex.split(readme_inline(rf"make CC={CROSS} OBJCOPY=aarch64-linux-gnu-objcopy CFLAGS_ARCH="))
    work = tmp_path / "tree"
    shutil.copytree(tree, work)
    r = _run([*line, "-j2", FAST_CFLAGS], work)
    # the cross objcopy ran: DAQP's symbols are local, no note of a plain archive
    assert "could not make DAQP's symbols local" not in r.stdout + r.stderr
    for name in ("libsoftctl.so", "loop_example", "bench_step"):
        with open(work / name, "rb") as f:
            assert _elf_machine(f.read(64)) == (2, 1, EM_AARCH64), name
    members = _archive_members(work / "libsoftctl.a")
    assert members
    for name, head in members:
        assert _elf_machine(head) == (2, 1, EM_AARCH64), name
    assert CROSS in (work / "build.flags").read_text()
