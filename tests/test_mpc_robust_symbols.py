"""The generated C tree's libraries export softctl's names only: DAQP's unprefixed functions
(``setup_daqp``, ``daqp_solve``, ...) are local to ``libsoftctl.so`` (version script) and to
``libsoftctl.a`` (one object, other globals made local), so an application with a DAQP of its
own links beside either and each keeps its own. The compiled-code cache's library (ctypes)
likewise. Also the C step's bound on the disturbance estimate, and its plausibility bound
exported from the Python controller.

Needs a C compiler and make; without them the tests skip, saying so.
"""
import ctypes
import shutil
import subprocess

import numpy as np
import pytest

from softctl._codegen import find_compiler

CC = find_compiler()
pytestmark = pytest.mark.skipif(CC is None or shutil.which("make") is None,
                                reason="no C compiler or no make: the generated tree cannot be built")
NM = shutil.which("nm")
DT = 0.02
#: what ctypes and the examples need from the library
API = ("softctl_mpc_init", "softctl_mpc_step", "softctl_mpc_pin", "softctl_mpc_unpin", "softctl_mpc_free",
       "softctl_mpc_routes", "softctl_mpc_sizeof", "softctl_mpc_dims", "softctl_mpc_bounds", "softctl_real_size",
       "softctl_ekf_init", "softctl_ekf_step", "softctl_ekf_set_command", "softctl_ekf_counters",
       "softctl_ekf_sizeof", "softctl_ekf_dims", "softctl_ekf_keys", "softctl_dt", "softctl_rate_max",
       "softctl_innovation_max", "softctl_x0_lo", "softctl_x0_hi")
DAQP = ("setup_daqp", "daqp_solve", "daqp_update_ldp", "daqp_default_settings", "free_daqp_workspace",
        "ldp2qp_solution")


def make(tree, *args):
    return subprocess.run(["make", "-j2", f"CC={CC}", *args], cwd=tree, capture_output=True, text=True,
                          timeout=900)


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    from softctl.control.mpc import MPCSettings
    from softctl.export import export_c
    from softctl.models import get_model

    return export_c(get_model("extensa"), tmp_path_factory.mktemp("c_sym"),
                    MPCSettings(dt=DT, horizon=8, tau=0.1)).path


@pytest.fixture(scope="module")
def built(tree, tmp_path_factory):
    work = tmp_path_factory.mktemp("sym_built") / "tree"
    shutil.copytree(tree, work)
    r = make(work, "CFLAGS=-O1")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "DAQP's symbols local" in r.stdout, r.stdout[-2000:]
    return work


def defined_globals(path, dynamic=False):
    out = subprocess.run([NM, "-D" if dynamic else "-g", "--defined-only", str(path)], capture_output=True,
                         text=True, check=True).stdout
    return {w[2] for w in (line.split() for line in out.splitlines()) if len(w) == 3}


@pytest.mark.skipif(NM is None, reason="no nm to list the symbols")
@pytest.mark.parametrize("precision", ["double", "single"])
def test_libraries_export_softctl_names_only(built, tmp_path, precision):
    work = built
    if precision == "single":
        work = tmp_path / "tree"
        shutil.copytree(built, work)
        r = make(work, "CFLAGS=-O0", "PRECISION=single", "libsoftctl.so", "libsoftctl.a")
        assert r.returncode == 0, r.stderr[-3000:]
    for lib, dyn in (("libsoftctl.so", True), ("libsoftctl.a", False)):
        names = defined_globals(work / lib, dyn)
        assert names and all(n.startswith("softctl_") for n in names), \
            (lib, sorted(n for n in names if not n.startswith("softctl_"))[:10])
        assert set(API) <= names, (lib, set(API) - names)
    # DAQP is in there all the same, as local symbols
    local = subprocess.run([NM, str(work / "libsoftctl.a")], capture_output=True, text=True).stdout
    assert " t setup_daqp" in local and " t daqp_solve" in local


def test_tree_and_cache_libraries_give_ctypes_the_api_not_daqp(built):
    from softctl.control.mpc import MPCSettings, RTIController
    from softctl.models import get_model

    own = ctypes.CDLL(str(built / "libsoftctl.so"))
    ctl = RTIController(get_model("extensa"), MPCSettings(dt=DT, horizon=8, tau=0.1), backend="c")
    for lib, ekf in ((own, True), (ctl._c.lib, False)):       # the controller's own: no EKF in it
        for name in ("softctl_mpc_step", "softctl_mpc_bounds") + (("softctl_ekf_step",) if ekf else ()):
            getattr(lib, name)
        ctypes.c_double.in_dll(lib, "softctl_innovation_max")
        if ekf:
            ctypes.c_int.in_dll(lib, "softctl_ekf_dims")
        for name in DAQP:
            with pytest.raises(AttributeError):
                getattr(lib, name)
    # and the plausibility bound the tree carries is the Python controller's
    assert ctypes.c_double.in_dll(own, "softctl_innovation_max").value == ctl.innovation_max
    assert ctypes.c_double.in_dll(own, "softctl_innovation_max").value == pytest.approx(0.5447, abs=1e-4)


#: an application with a DAQP of its own (here: functions of DAQP's names that only count
#: their calls), running softctl's step from rest to a far target (rate rows active, so
#: DAQP solves), then calling its own setup_daqp
OTHER_DAQP_APP = r'''
#include <stdio.h>
#include "softctl_mpc.h"
static int other_calls = 0;
int setup_daqp(void *p, void *w, double *t) { (void)p; (void)w; (void)t; other_calls++; return -99; }
void daqp_solve(void *res, void *work) { (void)res; (void)work; other_calls++; }
int daqp_update_ldp(int mask, void *work, void *p) { (void)mask; (void)work; (void)p; other_calls++; return -99; }
void daqp_default_settings(void *s) { (void)s; other_calls++; }
static softctl_mpc m;
int main(void) {
    softctl_real x[SOFTCTL_NX] = {0}, ref[SOFTCTL_N * 3], u[SOFTCTL_NX];
    softctl_mpc_info info;
    long routes[5];
    int i, k, fallbacks = 0;
    if (softctl_mpc_init(&m, NULL)) return 2;
    for (k = 0; k < 60; k++) {
        for (i = 0; i < SOFTCTL_N; i++) { ref[3*i] = 0.1; ref[3*i+1] = 0.0; ref[3*i+2] = 0.40; }
        if (softctl_mpc_step(&m, x, 0.0, ref, NULL, u, &info)) return 3;
        fallbacks += info.fallback;
        for (i = 0; i < SOFTCTL_NX; i++) x[i] = 0.8 * x[i] + 0.2 * u[i];
    }
    softctl_mpc_routes(&m, routes);
    printf("%d %ld %d ", fallbacks, routes[1] + routes[2] + routes[3] + routes[4], other_calls);
    k = setup_daqp(0, 0, 0);   /* then read the count: printf's arguments are evaluated in no set order */
    printf("%d %d\n", k, other_calls);
    softctl_mpc_free(&m);
    return 0;
}
'''


@pytest.mark.parametrize("link", ["static", "shared"])
def test_an_application_with_its_own_daqp_links_beside_either_library(built, tmp_path, link):
    work = tmp_path / "app"
    shutil.copytree(built, work)
    (work / "app.c").write_text(OTHER_DAQP_APP)
    libs = ["libsoftctl.a"] if link == "static" else ["-L.", "-lsoftctl", f"-Wl,-rpath,{work}"]
    r = subprocess.run([CC, "-O1", "-I.", "-Idaqp/include", "app.c", *libs, "-lm", "-o", "app"], cwd=work,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]      # no duplicate definitions
    out = subprocess.run(["./app"], cwd=work, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    fallbacks, daqp_solves, calls_by_softctl, own_result, calls_after = map(int, out.stdout.split())
    # softctl's step ran on its own DAQP (solves with active rows, none failed) and never
    # called the application's; the application's own DAQP is the one its calls reach
    assert fallbacks == 0 and daqp_solves > 0
    assert calls_by_softctl == 0 and own_result == -99 and calls_after == 1


def test_without_objcopy_or_version_scripts_make_builds_the_plain_libraries_and_says_so(built, tmp_path):
    work = tmp_path / "tree"
    shutil.copytree(built, work)
    (work / "libsoftctl.a").unlink()
    (work / "libsoftctl.so").unlink()
    r = make(work, "CFLAGS=-O1", "OBJCOPY=false", "SO_EXPORTS=", "libsoftctl.a", "libsoftctl.so", "loop_example")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "is the plain archive" in r.stdout and "exports DAQP's names too" in r.stdout, r.stdout
    if NM is not None:
        assert "setup_daqp" in defined_globals(work / "libsoftctl.a")
        assert "setup_daqp" in defined_globals(work / "libsoftctl.so", dynamic=True)
    out = subprocess.run(["./loop_example", "0.1"], cwd=work, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "deadline misses" in out.stdout


BOUND_C = r'''
#include <math.h>
#include <stdio.h>
#include "softctl_mpc.h"
#include "softctl_mpc_data.h"
static softctl_mpc m;
static void step(const softctl_sensors *s) {
    softctl_real x[SOFTCTL_NX] = {0}, ref[SOFTCTL_N * 3], u[SOFTCTL_NX];
    softctl_mpc_info info;
    int i;
    for (i = 0; i < SOFTCTL_N; i++) { ref[3*i] = 0.02; ref[3*i+1] = 0.0; ref[3*i+2] = 0.30; }
    if (softctl_mpc_step(&m, x, 0.0, ref, s, u, &info)) { printf("error\n"); return; }
    printf("%.17g %.17g %.17g %d %d %ld %.17g\n", (double)info.disturbance[0], (double)info.disturbance[1],
           (double)info.disturbance[2], info.fallback, info.disturbance_rejected, info.disturbance_rejects,
           (double)info.innovation);
}
int main(void) {
    softctl_sensors glitch = {0, 0, 0, 0, 0, 0, 1, {1e30, 0, 0}};
    if (softctl_mpc_init(&m, NULL)) return 2;
    printf("%.17g\n", (double)softctl_innovation_max);
    m.d[0] = 30; m.d[1] = 0; m.d[2] = -40;      /* a caller writing the state */
    step(NULL);
    m.d[0] = NAN;
    step(NULL);
    m.d[0] = 1e300; m.d[1] = 1e300; m.d[2] = 0;
    step(NULL);
    step(&glitch);
    return 0;
}
'''


def test_c_step_keeps_the_disturbance_within_the_bound(built, tmp_path):
    work = tmp_path / "bound"
    shutil.copytree(built, work)
    (work / "bound.c").write_text(BOUND_C)
    r = subprocess.run([CC, "-O1", "-I.", "-Idaqp/include", "bound.c", "libsoftctl.a", "-lm", "-o", "bound"],
                       cwd=work, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    lines = subprocess.run(["./bound"], cwd=work, capture_output=True, text=True, timeout=60).stdout.splitlines()
    bmax = float(lines[0])
    rows = [list(map(float, ln.split())) for ln in lines[1:]]
    d = [np.array(r[:3]) for r in rows]
    assert np.linalg.norm(d[0]) == pytest.approx(bmax, rel=1e-12)
    assert np.allclose(d[0] / bmax, [0.6, 0.0, -0.8])
    assert np.all(d[1] == 0)                                 # a NaN: reset
    assert np.allclose(d[2], bmax * np.array([1, 1, 0]) / np.sqrt(2), rtol=1e-12)   # overflowing square
    assert all(r[3] == 0 for r in rows)                      # no fallback
    assert rows[3][4:6] == [1, 1] and rows[3][6] == pytest.approx(1e30, rel=1e-12)   # the glitch: rejected,
    assert np.array_equal(d[3], d[2])                                               # d kept
    assert rows[0][4:] == [0, 0, -1]                         # no sensors: no innovation
