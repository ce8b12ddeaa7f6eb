"""The generated C tree as an embedded engineer builds and calls it: a warning-free build
under ``-Wall -Wextra -Werror -std=c99 -pedantic`` for models with and without soft limits
and payload, the Makefile rebuilding when the precision changes, the loop example and the
benchmark refusing arguments they cannot run with, the step's documented return codes for
NULL arguments and a struct that is not set up, the EKF's rest-length drift next to a
parameter state, and the licence files of the tree.

Needs a C compiler and make; without them the tests skip, saying so.
"""
import math
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from softctl._codegen import find_compiler

CC = find_compiler()
pytestmark = pytest.mark.skipif(CC is None or shutil.which("make") is None,
                                reason="no C compiler or no make: the generated tree cannot be built")

ROOT = Path(__file__).resolve().parents[1]
STRICT = "-O2 -Wall -Wextra -Werror -std=c99 -pedantic"
DT = 0.02


def make(tree, *args, timeout=600):
    return subprocess.run(["make", "-j2", f"CC={CC}", *args], cwd=tree, capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def trees(tmp_path_factory):
    """extensa (soft limits, payload, EKF), module (no soft limit, no payload), foldable (one
    soft limit, no payload), each exported once."""
    from softctl.control.mpc import MPCSettings
    from softctl.export import export_c
    from softctl.models import get_model

    out = {}
    for name in ("extensa", "module", "foldable"):
        out[name] = export_c(get_model(name), tmp_path_factory.mktemp(f"c_{name}"),
                             MPCSettings(dt=DT, horizon=8, tau=0.1)).path
    return out


@pytest.fixture(scope="module")
def built(trees, tmp_path_factory):
    """The extensa tree built unoptimised (fast to compile) with every target."""
    work = tmp_path_factory.mktemp("built") / "tree"
    shutil.copytree(trees["extensa"], work)
    r = make(work, "CFLAGS=-O0")
    assert r.returncode == 0, r.stderr[-3000:]
    return work


def test_tree_builds_with_strict_warnings_as_errors(trees, tmp_path):
    # the whole tree (model, step, EKF, DAQP, examples) of extensa and of a model without
    # soft limits, payload or EKF (no r % 0, no slack columns) in double, the step and EKF
    # in float; the step of a model with a single soft limit
    for name, targets in (("extensa", ()), ("module", ()), ("foldable", ("softctl_mpc.o",))):
        work = tmp_path / name
        shutil.copytree(trees[name], work)
        r = make(work, f"CFLAGS={STRICT}", *targets)
        assert r.returncode == 0, f"{name}: {r.stderr[-3000:]}"
    r = make(tmp_path / "extensa", f"CFLAGS={STRICT}", "PRECISION=single", "softctl_mpc.o", "softctl_ekf.o")
    assert r.returncode == 0, r.stderr[-3000:]


SIZE_C = r'''
#include <stdio.h>
#include "softctl_mpc.h"
int main(void) { printf("%d %d\n", (int)sizeof(softctl_real), softctl_real_size()); return 0; }
'''


def test_make_rebuilds_the_library_when_the_precision_changes(built, tmp_path):
    work = tmp_path / "tree"
    shutil.copytree(built, work)                    # built in double
    r = make(work, "CFLAGS=-O0", "PRECISION=single", "libsoftctl.a")
    assert r.returncode == 0, r.stderr[-3000:]
    (work / "size.c").write_text(SIZE_C)
    r = subprocess.run([CC, "-DSOFTCTL_SINGLE", "-DDAQP_SINGLE_PRECISION", "-Dcasadi_real=float", "-I.",
                        "-Idaqp/include", "size.c", "libsoftctl.a", "-lm", "-o", "size"], cwd=work,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    out = subprocess.run(["./size"], cwd=work, capture_output=True, text=True, timeout=30).stdout.split()
    # the float header and the library's own float: not the double objects of the first build
    assert out == ["4", "4"], out
    # and back: the default build is double again
    r = make(work, "CFLAGS=-O0", "libsoftctl.a")
    assert r.returncode == 0, r.stderr[-3000:]
    r = subprocess.run([CC, "-I.", "-Idaqp/include", "size.c", "libsoftctl.a", "-lm", "-o", "size"], cwd=work,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    out = subprocess.run(["./size"], cwd=work, capture_output=True, text=True, timeout=30).stdout.split()
    assert out == ["8", "8"], out
    bad = make(work, "PRECISION=half")
    assert bad.returncode != 0 and "PRECISION=half" in bad.stderr


def test_loop_example_and_bench_refuse_what_they_cannot_run(built):
    for args in (["0"], ["--help"], ["0.0005"], ["1", "--rate", "0"], ["1", "--rate", "fast"], ["nan"]):
        r = subprocess.run(["./loop_example", *args], cwd=built, capture_output=True, text=True, timeout=30)
        assert r.returncode == 2 and "usage: " in r.stderr, (args, r.returncode, r.stderr)
    for args in (["0"], ["-3"], ["many"]):
        r = subprocess.run(["./bench_step", *args], cwd=built, capture_output=True, text=True, timeout=30)
        assert r.returncode == 2 and "usage: " in r.stderr, (args, r.returncode, r.stderr)
    # the shortest runs each still give their statistics
    r = subprocess.run(["./loop_example", "0.002", "--rate", "1000"], cwd=built, capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 0 and "steps 2 at 1000 Hz" in r.stdout, (r.stdout, r.stderr)
    r = subprocess.run(["./bench_step", "1"], cwd=built, capture_output=True, text=True, timeout=30)
    assert r.returncode == 0 and "(1 steps)" in r.stdout, (r.stdout, r.stderr)


def test_bench_times_the_ekf_step_with_its_measurement_model(built):
    # the extensa EKF is exported with the pressures and the length encoder: the benchmark's
    # EKF step uses both (6 + 1 rows), so that its time includes the loaded-equilibrium model
    cfg = (built / "softctl_ekf_config.h").read_text()
    rows = int(cfg.split("#define SOFTCTL_EKF_NCH ")[1].split()[0]) + \
        int(cfg.split("#define SOFTCTL_EKF_USE_LENGTH ")[1].split()[0])
    assert rows == 7
    r = subprocess.run(["./bench_step", "20"], cwd=built, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert f"ekf step: {rows} measurement rows" in r.stdout, r.stdout


API_C = r'''
#include <math.h>
#include <stdio.h>
#include <string.h>
#include "softctl_mpc.h"
#include "softctl_ekf.h"
static softctl_mpc m;
static softctl_ekf e;
int main(void) {
    softctl_real x[SOFTCTL_NX] = {0}, ref[SOFTCTL_N * 3], u[SOFTCTL_NX], last[SOFTCTL_NX], bad[SOFTCTL_NX];
    softctl_mpc_info info, before;
    softctl_ekf_meas y;
    softctl_ekf_estimate est;
    long c0[6], c1[6];
    int i;
    for (i = 0; i < SOFTCTL_N; i++) { ref[3 * i] = 0.05; ref[3 * i + 1] = 0.0; ref[3 * i + 2] = 0.3; }
    for (i = 0; i < SOFTCTL_NX; i++) bad[i] = NAN;
    printf("init_null %d\n", softctl_mpc_init(NULL, NULL));
    printf("init %d\n", softctl_mpc_init(&m, NULL));
    for (i = 0; i < 3; i++) softctl_mpc_step(&m, x, 0.0, ref, NULL, u, &info);
    memcpy(last, u, sizeof(u));
    before = info;
    printf("null_x0 %d\n", softctl_mpc_step(&m, NULL, 0.0, ref, NULL, u, &info));
    printf("null_ref %d\n", softctl_mpc_step(&m, x, 0.0, NULL, NULL, u, &info));
    printf("null_u %d\n", softctl_mpc_step(&m, x, 0.0, ref, NULL, NULL, &info));
    printf("null_m %d\n", softctl_mpc_step(NULL, x, 0.0, ref, NULL, u, &info));
    printf("nan_x0 %d\n", softctl_mpc_step(&m, bad, 0.0, ref, NULL, u, &info));
    printf("neg_payload %d\n", softctl_mpc_step(&m, x, -0.1, ref, NULL, u, &info));
    printf("kept %d\n", memcmp(u, last, sizeof(u)) == 0 && memcmp(&info, &before, sizeof(info)) == 0);
    printf("pin_null %d\n", softctl_mpc_pin(NULL, 0, 0.0));
    printf("unpin_null %d\n", softctl_mpc_unpin(NULL, 0));
    softctl_mpc_free(&m);
    softctl_mpc_free(&m);
    printf("after_free %d\n", softctl_mpc_step(&m, x, 0.0, ref, NULL, u, &info));
    printf("init_nan %d\n", softctl_mpc_init(&m, bad));
    printf("after_failed_init %d\n", softctl_mpc_step(&m, x, 0.0, ref, NULL, u, &info));
    softctl_ekf_init(&e);
    memset(&y, 0, sizeof(y));
    y.pressures = x;
    printf("ekf_step %d\n", softctl_ekf_step(&e, &y, &est));
    softctl_ekf_counters(&e, c0);
    printf("ekf_null_y %d\n", softctl_ekf_step(&e, NULL, &est));
    printf("ekf_null_e %d\n", softctl_ekf_step(NULL, &y, &est));
    printf("ekf_cmd_null %d\n", softctl_ekf_set_command(&e, NULL));
    printf("ekf_cmd_nan %d\n", softctl_ekf_set_command(&e, bad));
    softctl_ekf_counters(&e, c1);
    printf("ekf_kept %d\n", memcmp(c0, c1, sizeof(c0)) == 0 && !e.has_command);
    printf("codes %d %d %d %d %d\n", SOFTCTL_OK, SOFTCTL_E_INPUT, SOFTCTL_E_SETUP, SOFTCTL_EKF_OK,
           SOFTCTL_EKF_E_INPUT);
    return 0;
}
'''


def test_step_returns_the_documented_codes_for_null_and_unset_structs(built):
    (built / "api_check.c").write_text(API_C)
    r = subprocess.run([CC, "-O0", "-I.", "-Idaqp/include", "api_check.c", "libsoftctl.a", "-lm", "-o",
                        "api_check"], cwd=built, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    run = subprocess.run(["./api_check"], cwd=built, capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, (run.returncode, run.stdout, run.stderr)
    got = dict(line.split(" ", 1) for line in run.stdout.splitlines())
    ok, e_input, e_setup, ekf_ok, ekf_input = map(int, got.pop("codes").split())
    assert (ok, e_input, e_setup, ekf_ok, ekf_input) == (0, -1, -2, 0, -1)
    got = {k: int(v) for k, v in got.items()}
    assert got["init_null"] == e_input and got["init"] == ok
    for k in ("null_x0", "null_ref", "null_u", "null_m", "nan_x0", "neg_payload", "pin_null", "unpin_null"):
        assert got[k] == e_input, (k, got[k])
    assert got["kept"] == 1                 # refused steps leave the command and info as they were
    # a struct freed, or whose init failed, is refused as not set up (not read as if it were)
    assert got["after_free"] == e_setup and got["init_nan"] == e_input and got["after_failed_init"] == e_setup
    assert got["ekf_step"] == ekf_ok
    for k in ("ekf_null_y", "ekf_null_e", "ekf_cmd_null", "ekf_cmd_nan"):
        assert got[k] == ekf_input, (k, got[k])
    assert got["ekf_kept"] == 1
    # the codes the harness met are the ones the headers name
    mpc_h, ekf_h = (built / "softctl_mpc.h").read_text(), (built / "softctl_ekf.h").read_text()
    assert "#define SOFTCTL_E_SETUP (-2)" in mpc_h and "#define SOFTCTL_EKF_E_INPUT (-1)" in ekf_h


APP_C = r'''
#include <stdio.h>
#include "softctl_mpc.h"
#include "softctl_ekf.h"
static softctl_mpc m;
int main(void) {
    softctl_real x[SOFTCTL_NX] = {0}, ref[SOFTCTL_N * 3] = {0}, u[SOFTCTL_NX];
    int i, rc;
    for (i = 0; i < SOFTCTL_N; i++) ref[3 * i + 2] = 0.3;
    if (softctl_mpc_init(&m, NULL) != SOFTCTL_OK) return 3;
    rc = softctl_mpc_step(&m, x, 0.0, ref, NULL, u, NULL);
    softctl_mpc_free(&m);
    printf("%d\n", rc);
    return 0;
}
'''


def test_an_application_includes_the_headers_with_the_tree_alone_on_its_path(built, tmp_path):
    # an application elsewhere, with a types.h of its own first on its include path (a
    # common name): the tree's headers find DAQP's by their place, not by -Idaqp/include
    app = tmp_path / "app"
    (app / "include").mkdir(parents=True)
    (app / "include" / "types.h").write_text('#error "the application\'s own types.h"\n')
    (app / "main.c").write_text(APP_C)
    r = subprocess.run([CC, "-std=c99", "-Wall", "-Werror", "-Iinclude", f"-I{built}", "main.c",
                        str(built / "libsoftctl.a"), "-lm", "-o", "app"], cwd=app, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    run = subprocess.run(["./app"], cwd=app, capture_output=True, text=True, timeout=60)
    assert run.returncode == 0 and run.stdout.split() == ["0"], (run.returncode, run.stdout, run.stderr)


def test_c_ekf_reports_the_rest_length_drift_next_to_a_parameter_state(tmp_path):
    from softctl.control.mpc import MPCSettings
    from softctl.estimation.ekf import EKFConfig, PayloadEKF
    from softctl.export import export_c
    from softctl.export.build import build_library, load_library
    from softctl.export.ekf_binding import CPayloadEKF
    from softctl.interfaces import Measurement
    from softctl.models import get_model

    arm = get_model("extensa")
    cfg = EKFConfig(dt=DT, tau=0.1, sensors=("pressures", "length"), estimate_rest_length=True,
                    param_states=("stiffness",))
    tree = export_c(arm, tmp_path / "tree", MPCSettings(dt=DT, horizon=4, tau=0.1), ekf_config=cfg)
    cc = CPayloadEKF(load_library(build_library(tree, cflags=("-O1",))), 6)
    py = PayloadEKF(arm, cfg, compile=False)
    # the real arm's rest length is 2 mm longer than the model's: the drift state takes it up
    truth = arm.__class__(arm.params.replace(rest_length=arm.params.rest_length + 0.002))
    rng = np.random.default_rng(11)
    a = math.exp(-DT / 0.1)
    x = np.zeros(6)
    worst = 0.0
    for k in range(80):
        u = np.full(6, 8e4) + 2e4 * np.sin(0.1 * k + np.arange(6))
        x = a * x + (1 - a) * u
        y = Measurement(t=k * DT, pressures=x + rng.normal(0, 300, 6),
                        sensors={"length": truth.evaluate(x, payload=0.5).length + rng.normal(0, 3e-4)})
        e1, e2 = py.make_step(y, u), cc.make_step(y, u)
        worst = max(worst, abs(e1.extra["rest_length_offset"] - e2.extra["rest_length_offset"]),
                    abs(e1.extra["stiffness"] - e2.extra["stiffness"]) / arm.params.stiffness)
    assert worst < 1e-9, worst
    # the drift is a length (m), not the stiffness (N/m) of the state after it
    assert 0.0 < e2.extra["rest_length_offset"] < 0.01
    assert e2.extra["stiffness"] == pytest.approx(e1.extra["stiffness"], rel=1e-9)


def test_tree_carries_the_licences_of_its_code(trees):
    tree = trees["extensa"]
    assert (tree / "LICENSE").read_text() == (ROOT / "LICENSE").read_text()
    assert (tree / "daqp" / "LICENSE").read_text().startswith("MIT License")
    readme = (tree / "README.md").read_text()
    assert "`LICENSE`" in readme and "`daqp/LICENSE`" in readme


def test_tree_names_the_period_each_step_is_discretised_for(trees):
    # an EKF exported for another period than the controller's (ekf_config) is stepped at its own
    tree = trees["extensa"]
    assert f"const softctl_real softctl_dt = {DT!r};" in (tree / "softctl_mpc_data.c").read_text()
    assert f"const softctl_real softctl_ekf_dt = {DT!r};" in (tree / "softctl_ekf_data.c").read_text()
    assert "extern const softctl_real softctl_ekf_dt;" in (tree / "softctl_ekf_data.h").read_text()
    assert "softctl_ekf_dt seconds" in (tree / "softctl_ekf.h").read_text()
    assert "softctl_dt seconds" in (tree / "softctl_mpc.h").read_text()
