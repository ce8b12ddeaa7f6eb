#!/usr/bin/env python3
"""Mutation check: every wrong change below must make the test suite fail.

Each mutant is a small, plausible mistake in the physics (softctl/models, softctl/kinematics),
the estimator (softctl/estimation), the safety layer (softctl/hardware/safety.py) or the
generated C step (softctl/export/templates): a flipped sign, a wrong factor or exponent, a
missing term, a removed clamp, slew limit or check. For
each one the script copies the tree to a temporary directory (the working tree is never
touched), applies the change there, and runs ``pytest -x`` on the test files that should
catch it. A mutant that passes them "survives": the tests would let that wrong model through,
and the script fails.

A pattern is matched exactly, and must occur exactly once in its file. When the source has
changed so that a pattern no longer matches (or matches twice), the script stops before
running anything and names the mutant and the pattern: update the entry below to the new code
(the mistake it describes should still be caught), never delete it to make CI pass.

Each mutant names the test that kills it; that test runs first (seconds), and only if it
does not fail are the mutant's relevant test files run with ``pytest -x`` (a kill found
that way is reported as ``killed*``: the named kill test must be updated, and the script
fails until it is). The unchanged copy must pass every kill test (otherwise a failing test
would "kill" every mutant); ``make test`` runs the whole suite before this in CI.

Usage::

    .venv/bin/python .ci/mutants.py            # all mutants, 2 in parallel
    .venv/bin/python .ci/mutants.py --list     # the mutants and their test files
    .venv/bin/python .ci/mutants.py --only E4,S2 --jobs 1

Exit status: 0 when every mutant is killed; 1 when one survives, a pattern no longer
applies, the baseline fails, or a mutant's test run errors out (a mutant that breaks the
import is a bad mutant, not a kill).
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
COPY = ("softctl", "design", "tests", "examples", "pyproject.toml", "README.md")
IGNORE = shutil.ignore_patterns("__pycache__", "*.pyc", "*.so", ".pytest_cache", "*.egg-info")
#: slow tests that cannot tell a wrong model from a right one (they compare two backends of
#: whatever the model is), left out of the mutant runs
DESELECT = ("tests/test_estimation.py::test_compiled_model_equals_the_virtual_machine",)
TIMEOUT = 300.0

EXT = "softctl/models/extensa.py"
FOLD = "softctl/models/foldable.py"
MDOF = "softctl/models/multidof.py"
KIN = "softctl/kinematics.py"
EKF = "softctl/estimation/ekf.py"
FUN = "softctl/estimation/functional.py"
OBS = "softctl/estimation/observability.py"
SAFE = "softctl/hardware/safety.py"
CMPC = "softctl/export/templates/softctl_mpc.c"
#: the C step against Python across active rows (both QP routes and the minimiser)
K_ROWS = "tests/test_mpc_c.py::test_c_unconstrained_shortcut_and_daqp_agree_with_python_across_active_rows"

T_EXT = ("tests/test_extensa.py",)
T_KIN = ("tests/test_kinematics.py", "tests/test_extensa.py")
T_FOLD = ("tests/test_foldable.py",)
T_MDOF = ("tests/test_multidof.py",)
T_EKF = ("tests/test_estimation.py",)
T_OBS = ("tests/test_estimation_observability.py",)
T_SAFE = ("tests/test_hw_safety.py", "tests/test_safety_vent_ramp.py", "tests/test_hw_reconnect.py")
T_CMPC = ("tests/test_mpc_c.py",)


@dataclass(frozen=True)
class Mutant:
    """One wrong change: ``edits`` are (exact pattern, replacement) pairs in ``path``.

    ``kill``: the test that catches it (``file::function``), run first; ``tests``: the
    relevant files, run with ``pytest -x`` if ``kill`` does not fail (renamed or weakened).
    """

    key: str
    path: str
    what: str
    kill: str
    tests: tuple
    edits: tuple


def m(key, path, what, kill, tests, *edits):
    return Mutant(key, path, what, kill, tuple(tests), tuple(edits))


MUTANTS = (
    # --- ExtenSA (paper 003) ------------------------------------------------------------------
    m("E1", EXT, "eq. 18 sign: the arm bends toward the pressurised bellows",
      "tests/test_extensa.py::test_unloaded_equals_eq18", T_EXT,
      ("bx0, by0 = -phi_c / c1, -phi_s / c1", "bx0, by0 = phi_c / c1, phi_s / c1")),
    m("E2", EXT, "C1 = N k R / A (factor 2 lost)",
      "tests/test_extensa.py::test_unloaded_equals_eq18", T_EXT,
      ("return p.n_bellows * p.stiffness * p.radius / (2 * p.area)",
       "return p.n_bellows * p.stiffness * p.radius / p.area")),
    m("E3", EXT, "eq. 18 length: A Phi_p / k (N lost)",
      "tests/test_extensa.py::test_unloaded_equals_eq18", T_EXT,
      ("l_free = p.area * phi_p / (n * p.stiffness) + p.rest_length",
       "l_free = p.area * phi_p / p.stiffness + p.rest_length")),
    m("E4", EXT, "paper numbering: bellows i at 2 pi (i - 1) / N (first column on +x)",
      "tests/test_extensa.py::test_paper_numbering_bellows_1_at_60_deg", T_EXT,
      ("return 2 * np.pi * np.arange(1, n + 1) / n + offset",
       "return 2 * np.pi * np.arange(n) / n + offset")),
    m("E5", EXT, "eq. 21 without cos(alpha)",
      "tests/test_extensa.py::test_eq20_eq21_term_by_term_hand_values", T_EXT,
      ("length = l_free + w * kin.cos_sq(ops, a2) / (n * p.stiffness)",
       "length = l_free + w / (n * p.stiffness)")),
    m("E6", EXT, "eq. 21 with cos(alpha') instead of cos(alpha)",
      "tests/test_extensa.py::test_eq20_eq21_term_by_term_hand_values", T_EXT,
      ("length = l_free + w * kin.cos_sq(ops, a2) / (n * p.stiffness)",
       "length = l_free + w * kin.cos_sq(ops, s * s * a2) / (n * p.stiffness)")),
    m("E7", EXT, "eq. 20 without the 1/2 (m g l_m / (A R C1))",
      "tests/test_extensa.py::test_eq20_eq21_term_by_term_hand_values", T_EXT,
      ("    return c1 / (c1 + 0.5 * kload * l_free)", "    return c1 / (c1 + kload * l_free)")),
    m("E8", EXT, "exact eq. 19: loaded length with the unloaded cos(alpha)",
      "tests/test_extensa.py::test_exact_payload_solves_eq19", T_EXT,
      ("length = eq19_length(ops, l_free, wl, s * s * a2)",
       "length = eq19_length(ops, l_free, wl, a2)")),
    m("E9", EXT, "exact eq. 19: payload moment halved in the Newton residual",
      "tests/test_extensa.py::test_exact_payload_solves_eq19", T_EXT,
      ("g = s * (c1 + kload * lp * f) - c1", "g = s * (c1 + 0.5 * kload * lp * f) - c1")),
    m("E10", EXT, "eq. 2 sign: bellows lengths l_m + alpha R cos(theta_i - beta)",
      "tests/test_extensa.py::test_bellows_lengths_are_eq2", T_EXT,
      ("lengths = [length - p.radius * (bx", "lengths = [length + p.radius * (bx")),
    m("E11", EXT, "corrected eq. 17: external bending torque with the wrong sign",
      "tests/test_extensa.py::test_wrench_solution_satisfies_eq16", T_EXT,
      ("alpha = (ta + root) / c1", "alpha = (root - ta) / c1")),
    m("E12", EXT, "limit report: bending beyond alpha_max never flagged",
      "tests/test_extensa.py::test_table1_bending_at_the_pressure_corners", T_EXT,
      ("if a > p.alpha_max:", "if a > 2 * p.alpha_max:")),
    m("E13", EXT, "full force balance: payload pull without cos(alpha)",
      "tests/test_extensa.py::test_exact_matches_full_force_balance", T_EXT,
      ("ext = (mg * kin.cos_sq(ops, y), ", "ext = (mg + 0 * y, ")),
    # --- constant-curvature kinematics ----------------------------------------------------------
    m("K1", KIN, "series of (1 - cos x)/x^2: wrong x^4 coefficient",
      "tests/test_kinematics.py::test_series_match_closed_forms", T_KIN,
      ("series = 0.5 - y / 24 + y**2 / 720", "series = 0.5 - y / 24 + y**2 / 360")),
    m("K2", KIN, "CC tip: z from the small-angle sin(x)/x ~ 1 - x^2/6",
      "tests/test_kinematics.py::test_cc_tip_matches_models_md_formula", T_KIN,
      ("return [length * bx * c, length * by * c, length * sinc_sq(ops, y)]",
       "return [length * bx * c, length * by * c, length * (1 - y / 6)]")),
    # --- foldable module (paper 000) -------------------------------------------------------------
    m("F1", FOLD, "slice tilt 2 u (the plane through A', B', C') instead of eq. 8's 1.5 u",
      "tests/test_foldable.py::test_single_slice_against_direct_solve", T_FOLD,
      ("sbx, sby = 1.5 * ux, 1.5 * uy", "sbx, sby = 2.0 * ux, 2.0 * uy")),
    m("F2", FOLD, "pressurised area from the outer diameter",
      "tests/test_foldable.py::test_straight_arm_closed_form", T_FOLD,
      ("math.pi * p.d_in * p.d_in / 4", "math.pi * p.d_out * p.d_out / 4")),
    m("F3", FOLD, "slice translation along corner A instead of B (eq. 18)",
      "tests/test_foldable.py::test_single_slice_against_direct_solve", T_FOLD,
      ("step = [ux * lengths[1], uy * lengths[1], lengths[1]]",
       "step = [ux * lengths[0], uy * lengths[0], lengths[0]]")),
    m("F4", FOLD, "D = (3 d13^2 + q^2) / 4",
      "tests/test_foldable.py::test_single_slice_against_direct_solve", T_FOLD,
      ("big_d = (3 * d13 * d13 + q * q) / 3", "big_d = (3 * d13 * d13 + q * q) / 4")),
    # --- multi-DOF module (paper 001) ------------------------------------------------------------
    m("M1", MDOF, "least-squares CC map with 1/n instead of 2/n",
      "tests/test_multidof.py::test_least_squares_map_is_exact_for_cc_consistent_lengths", T_MDOF,
      ("scale = -2.0 / (n * offset)", "scale = -1.0 / (n * offset)")),
    m("M2", MDOF, "channel directions: mirrored sines lost (channels 3, 4 on the wrong side)",
      "tests/test_multidof.py::test_channel_directions_cancel_exactly", T_MDOF,
      ("sign = 1.0 if j <= n - j else -1.0", "sign = 1.0")),
    m("M3", MDOF, "pressure law without the adjacent-channel stiffening",
      "tests/test_multidof.py::test_law_is_the_documented_formula", T_MDOF,
      ("1 + stiffening * q", "1 + 0 * stiffening * q")),
    m("M4", MDOF, "manipulator chain without the dead sections (eq. 16)",
      "tests/test_multidof.py::test_chain_matches_homogeneous_matrices_of_eqs_15_to_17", T_MDOF,
      ("frame = kin.compose(frame, dead_transform(dead))", "frame = kin.compose(frame, dead_transform(0.0 * dead))")),
    # --- payload EKF ------------------------------------------------------------------------------
    m("X1", EKF, "lag: a and 1 - a swapped in the lean predict",
      "tests/test_estimation.py::test_lean_filterpy_and_functional_twin_agree", T_EKF,
      ("x[:N] = self.a * x[:N] + (1.0 - self.a) * self._command",
       "x[:N] = (1.0 - self.a) * x[:N] + self.a * self._command")),
    m("X2", EKF, "predict without F P F^T (covariance not propagated by the lag)",
      "tests/test_estimation.py::test_lean_filterpy_and_functional_twin_agree", T_EKF,
      ("self.P *= self._FF", "self.P *= 1.0")),
    m("X3", EKF, "predict without process noise Q",
      "tests/test_estimation.py::test_lean_filterpy_and_functional_twin_agree", T_EKF,
      ("self.P[self._diag] += self._qdiag", "self.P[self._diag] += 0.0 * self._qdiag")),
    m("X4", EKF, "update: covariance P + K H P (sign)",
      "tests/test_estimation.py::test_lean_filterpy_and_functional_twin_agree", T_EKF,
      ("P = self.P - K @ PHt.T", "P = self.P + K @ PHt.T")),
    m("X5", EKF, "quantisation variance q^2 instead of q^2/12",
      "tests/test_estimation_observability.py::test_smallest_payload_figures_derived_by_hand", T_EKF + T_OBS,
      ("return self.length_resolution ** 2 / 12.0 + self.length_noise ** 2",
       "return self.length_resolution ** 2 + self.length_noise ** 2")),
    m("X6", EKF, "payload >= 0 projection removed",
      "tests/test_estimation.py::test_payload_never_negative_and_projection_closed_form", T_EKF,
      ("if self.x[self.i_payload] < 0:", "if self.x[self.i_payload] < -1e9:")),
    m("X7", EKF, "IMU: tangential std alpha sigma_beta without the sigma_alpha floor",
      "tests/test_estimation.py::test_lean_filterpy_and_functional_twin_agree", T_EKF,
      ("st2 = max(a * cfg.beta_noise, cfg.alpha_noise) ** 2", "st2 = (a * cfg.beta_noise) ** 2 + 1e-12")),
    m("X8", EKF, "dead time ignored: the newest command drives the lag",
      "tests/test_estimation.py::test_dead_time_delays_the_command", T_EKF,
      ("new = q[-1 - d] if len(q) > d else q[0]", "new = q[-1]")),
    m("X9", EKF, "pressure range check removed (only NaN rejected)",
      "tests/test_estimation.py::test_bad_measurements_rejected_counted_and_skipped", T_EKF,
      ("ok = (vals >= lo) & (vals <= hi)", "ok = np.isfinite(vals)")),
    m("X10", FUN, "functional update: Joseph form without K R K^T",
      "tests/test_estimation.py::test_lean_filterpy_and_functional_twin_agree", T_EKF,
      ("return x, I_KH @ P @ I_KH.T + K @ R @ K.T", "return x, I_KH @ P @ I_KH.T")),
    m("X11", FUN, "projection onto m >= 0 without the 1/P_mm scale",
      "tests/test_estimation.py::test_payload_never_negative_and_projection_closed_form", T_EKF,
      ("x = x - P[:, index] * (x[index] / P[index, index])", "x = x - P[:, index] * x[index]")),
    m("X12", OBS, "steady-state Riccati with 2 Qd R1 instead of 4 Qd R1",
      "tests/test_estimation_observability.py::test_steady_state_std_matches_the_random_walk_ekf", T_OBS,
      ("pm = 0.5 * (qd + math.sqrt(qd * qd + 4 * qd * r1))", "pm = 0.5 * (qd + math.sqrt(qd * qd + 2 * qd * r1))")),
    m("X13", OBS, "undithered quantiser bias of a whole count",
      "tests/test_estimation_observability.py::test_quantisation_bias_closed_forms", T_OBS,
      ("        return q / 2\n", "        return q\n")),
    # --- safety layer -------------------------------------------------------------------------------
    m("S1", SAFE, "limit clamp removed (both clamps)",
      "tests/test_hw_safety.py::test_clamps_to_limits_and_counts_every_clamp", T_SAFE,
      ("clamped = np.minimum(np.maximum(cmd, lo), hi)", "clamped = cmd"),
      ("out = np.minimum(np.maximum(out, lo), hi)", "out = out")),
    m("S2", SAFE, "lower limit not clamped",
      "tests/test_hw_safety.py::test_clamps_to_limits_and_counts_every_clamp", T_SAFE,
      ("clamped = np.minimum(np.maximum(cmd, lo), hi)", "clamped = np.minimum(cmd, hi)"),
      ("out = np.minimum(np.maximum(out, lo), hi)", "out = np.minimum(out, hi)")),
    m("S3", SAFE, "slew limit removed",
      "tests/test_hw_safety.py::test_slew_limit_closed_form", T_SAFE,
      ("out = np.minimum(np.maximum(clamped, prev - step), prev + step)", "out = clamped.copy()")),
    m("S4", SAFE, "slew step twice the rate times the elapsed time",
      "tests/test_hw_safety.py::test_slew_limit_closed_form", T_SAFE,
      ("step = self._rate * min(elapsed, self._window)", "step = 2 * self._rate * min(elapsed, self._window)")),
    m("S5", SAFE, "limits applied before the slew only (limits excluding 0 Pa lost after a vent)",
      "tests/test_hw_safety.py::test_limits_excluding_zero_win_over_slew_after_vent", T_SAFE,
      ("out = np.minimum(np.maximum(out, lo), hi)", "out = out")),
    m("S6", SAFE, "NaN/inf commands not refused",
      "tests/test_hw_safety.py::test_nan_inf_rejected_and_last_command_held", T_SAFE,
      ("        if not all(map(math.isfinite, cmd.tolist())):\n", "        if False:\n")),
    m("S7", SAFE, "watchdog period doubled",
      "tests/test_hw_safety.py::test_watchdog_vents_and_latches_fake_clock", T_SAFE,
      ("        if self._wall() - self._last_cmd_wall > self._trip_after:",
       "        if self._wall() - self._last_cmd_wall > 2 * self._trip_after:")),
    m("S8", SAFE, "a vent does not reset the slew reference",
      "tests/test_safety_vent_ramp.py::test_after_a_vent_the_slew_limit_ramps_up_from_zero", T_SAFE,
      ("        self._gen += 1\n        self._ref = np.zeros(self._n)\n",
       "        self._gen += 1\n")),
    m("S9", SAFE, "user limits replace the driver's (can widen them)",
      "tests/test_hw_safety.py::test_user_limits_only_narrow", T_SAFE,
      ("lo, hi = np.maximum(lo, ulo), np.minimum(hi, uhi)", "lo, hi = ulo, uhi")),
    m("S10", SAFE, "time without a command saved up into one jump (no slew window)",
      "tests/test_hw_safety.py::test_slew_window_time_without_a_command_is_not_saved_up_into_one_jump", T_SAFE,
      ("step = self._rate * min(elapsed, self._window)", "step = self._rate * elapsed")),
    m("S11", SAFE, "a driver's reconnection does not vent (the slew reference outlives a restarted device)",
      "tests/test_hw_reconnect.py::test_layer_vents_on_a_changed_count_and_a_driver_without_one_is_unaffected",
      T_SAFE, ("        if count == self._reconnects:\n            return False\n",
               "        if True:\n            return False\n")),
    # --- generated C step (softctl/export/templates) -----------------------------------------
    m("C1", CMPC, "the C step's unconstrained minimiser is taken although it breaks a rate row",
      K_ROWS, T_CMPC,
      ("        if (bu[NU + i] - s < -tol || bl[NU + i] - s > tol) return 2;", "        if (0) return 2;")),
    m("C2", CMPC, "the C step's unconstrained minimiser is taken although it breaks a bound", K_ROWS, T_CMPC,
      ("        if (bu[i] - z[i] < -tol || bl[i] - z[i] > tol) return 2;", "        if (0) return 2;")),
    m("C3", CMPC, "the C step's least-distance rate rows lose the minimiser's offset", K_ROWS, T_CMPC,
      ("        const softctl_real shift = z[NX + r] - z[r];", "        const softctl_real shift = 0;")),
    m("C4", CMPC, "the C step's R^-1 rows are not divided by the pivot off the diagonal", K_ROWS, T_CMPC,
      ("        for (k = i; k < NU; k++) xi[k] *= di;", "        xi[i] *= di;")),
    m("C5", CMPC, "the C step's least-distance soft rows lose the minimiser's offset",
      "tests/test_mpc_c.py::test_c_step_matches_python_with_payload_sensors_and_soft_limits", T_CMPC,
      ("            shift += c * z[i];\n", "")),
)


class StalePattern(Exception):
    pass


def mutate(text: str, mutant: Mutant) -> str:
    """Apply every edit of ``mutant``; each pattern must occur exactly once."""
    for pattern, replacement in mutant.edits:
        count = text.count(pattern)
        if count != 1:
            raise StalePattern(
                f"mutant {mutant.key} ({mutant.what}) no longer applies: pattern {pattern!r} occurs "
                f"{count} times in {mutant.path} (must be exactly once); update it in .ci/mutants.py")
        text = text.replace(pattern, replacement)
    return text


def make_copy(dest: Path) -> None:
    for name in COPY:
        src = ROOT / name
        if src.is_dir():
            shutil.copytree(src, dest / name, ignore=IGNORE)
        elif src.exists():
            shutil.copy2(src, dest / name)


def pytest_cmd(tests, stop_first=True) -> list[str]:
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rfE", "--no-header"]
    cmd += ["-x"] if stop_first else []
    for d in DESELECT:
        if d.split("::")[0] in tests:
            cmd += ["--deselect", d]
    return cmd + list(tests)


def environment(tree: Path) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(tree)           # the copy's softctl, not the editable install's
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    env["SOFTCTL_CACHE"] = str(tree / ".cache")
    env.pop("PYTEST_ADDOPTS", None)
    return env


def _pytest(tree: Path, tests, stop_first=True) -> dict:
    try:
        r = subprocess.run(pytest_cmd(tests, stop_first), cwd=tree, env=environment(tree),
                           capture_output=True, text=True, timeout=TIMEOUT)
    except subprocess.TimeoutExpired:
        return {"code": -1, "failed": [f"timeout after {TIMEOUT:g} s"], "output": ""}
    out = r.stdout + r.stderr
    return {"code": r.returncode, "failed": re.findall(r"^(?:FAILED|ERROR) (\S+)", out, re.M), "output": out}


def run_baseline(nodes) -> dict:
    """The unchanged copy must import its own softctl and pass every kill test."""
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="softctl-mutant-") as tmp:
        tree = Path(tmp)
        make_copy(tree)
        probe = subprocess.run([sys.executable, "-c", "import softctl; print(softctl.__file__)"],
                               cwd=tree, env=environment(tree), capture_output=True, text=True)
        where = probe.stdout.strip()
        if probe.returncode != 0 or not Path(where).resolve().is_relative_to(tree.resolve()):
            return {"status": "error", "time": 0.0,
                    "detail": f"the copy imports softctl from {where or probe.stderr.strip()!r}, not from "
                              f"{tree}: the mutants would not be tested"}
        r = _pytest(tree, nodes, stop_first=False)
    dt = time.monotonic() - t0
    if r["code"] == 0:
        return {"status": "passed", "time": dt, "detail": f"{len(nodes)} kill tests pass"}
    detail = ("kill tests fail on the unchanged tree: " + ", ".join(r["failed"])) if r["failed"] \
        else f"pytest exit status {r['code']}"
    return {"status": "error", "time": dt, "detail": detail, "output": r["output"]}


def run_mutant(mutant: Mutant) -> dict:
    """Copy the tree, apply ``mutant``, run its kill test, then (if that passes) its test files."""
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="softctl-mutant-") as tmp:
        tree = Path(tmp)
        make_copy(tree)
        target = tree / mutant.path
        target.write_text(mutate(target.read_text(), mutant))
        first = _pytest(tree, [mutant.kill])
        note = ""
        if first["code"] == 1 and first["failed"]:
            res = first
        else:
            note = f" (its kill test {mutant.kill} did not fail: exit {first['code']}; update it)"
            res = _pytest(tree, mutant.tests)
    dt = time.monotonic() - t0
    if res["code"] == 0:
        return {"status": "survived", "time": dt, "detail": "the tests pass" + note, "output": res["output"]}
    if res["code"] in (1, -1) and res["failed"]:
        return {"status": "killed" if not note else "killed*", "time": dt, "detail": res["failed"][0] + note}
    return {"status": "error", "time": dt, "detail": f"pytest exit status {res['code']}{note}",
            "output": res["output"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--only", default="", help="comma-separated mutant keys")
    ap.add_argument("--list", action="store_true", help="list the mutants and exit")
    a = ap.parse_args(argv)
    chosen = MUTANTS
    if a.only:
        keys = [k.strip() for k in a.only.split(",") if k.strip()]
        unknown = sorted(set(keys) - {mu.key for mu in MUTANTS})
        if unknown:
            print(f"mutants: unknown mutant {unknown[0]!r}", file=sys.stderr)
            return 1
        chosen = tuple(mu for mu in MUTANTS if mu.key in keys)
    if a.list:
        for mu in chosen:
            print(f"{mu.key:<4} {mu.path:<38} {mu.what}  [{', '.join(mu.tests)}]")
        return 0
    stale = []
    for mu in chosen:
        try:
            mutate((ROOT / mu.path).read_text(), mu)
        except StalePattern as e:
            stale.append(str(e))
    if stale:
        print("\n".join(f"mutants: {s}" for s in stale), file=sys.stderr)
        return 1
    t0 = time.monotonic()
    kills = list(dict.fromkeys(mu.kill for mu in chosen))
    print(f"{len(chosen)} mutants, {a.jobs} in parallel; baseline: their {len(kills)} kill tests on the "
          "unchanged tree", flush=True)
    bad = []
    with ThreadPoolExecutor(max_workers=max(1, a.jobs)) as pool:
        futures = [("base", "unchanged tree", pool.submit(run_baseline, kills))]
        futures += [(mu.key, mu.what, pool.submit(run_mutant, mu)) for mu in chosen]
        for key, what, fut in futures:
            res = fut.result()
            print(f"{key:<4} {res['status']:<8} {res['time']:6.1f} s  {what}: {res['detail']}", flush=True)
            if res["status"] not in ("killed", "passed"):
                bad.append((key, res))
    total = time.monotonic() - t0
    for key, res in bad:
        if res.get("output"):
            print(f"--- {key}: pytest output ---\n{res['output'][-3000:]}", file=sys.stderr)
    survived = [k for k, r in bad if r["status"] == "survived"]
    killed = [k for k, r in bad if r["status"] == "killed*"]
    errors = [k for k, r in bad if r["status"] == "error"]
    n_killed = len(chosen) - len(survived) - len([k for k in errors if k != "base"])
    print(f"mutants: {n_killed} of {len(chosen)} killed, {len(survived)} survived"
          f"{' (' + ', '.join(survived) + ')' if survived else ''}, {len(errors)} errors"
          f"{' (' + ', '.join(errors) + ')' if errors else ''}"
          f"{'; kill test to update: ' + ', '.join(killed) if killed else ''}; {total:.0f} s wall", flush=True)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
