"""Held-out validation: a calibration is compared with the model it would replace.

Split (:func:`split_blocks`): time blocks, never random rows, because neighbouring
samples of a log share their errors and a random split would validate on data the fit
has in effect seen. The rows of each *group* (one log and one known payload: a
segment of a plan) are cut, in time order, into ``BLOCKS`` = 6 blocks of equal row
count; blocks 2 and 5 (1-based) are held out, the others fitted. So a third of every
group is held out, in the middle of its first and of its second half: a loaded part
of a plan is validated as well as the unloaded part, and a drift over the run is seen
on both sides. A group of fewer than ``2 * BLOCKS`` rows is fitted whole. A second log
(``--validate LOG2``) replaces the split: all of the first log is fitted, all of the
second held out.

On the held-out rows the *nominal* model (the one calibration starts from, with the
``[correction]`` table of its parameter file if it has one: the model the lab uses
now) and the *calibrated* model are compared per output (:func:`output_rms`:
``length`` m, ``bend`` the norm of the bend-vector error in rad, ``tip`` the norm of
the tip error in m) and, for every known non-zero payload in the held-out rows, by
their payload estimate (:func:`payload_estimate`). The calibration fails validation
when it is worse than the nominal model

* on any output: held-out RMS above the nominal one by more than ``RMS_TOLERANCE``
  (1 %, about the RMS's own fluctuation between blocks of a log);
* on any known payload: its estimate further from the known weight than the nominal
  model's by more than ``max(0.02 kg, 1 %)``.

The payload estimate is the payload the model explains the held-out rows with:
``argmin_m sum_rows |W (y_measured - y_model(P, m))|^2`` over the measured length and
bend (the fit's weights ``W``), with the exact loaded equilibrium (eq. 19), ``m >= 0``.
It is what the payload EKF converges to at a static pose with a flat prior, with
none of the filter's tuning, prior or convergence time in it, so it can be judged on
the short held-out blocks; its standard error is autocorrelation-consistent
(:mod:`~.stats`). The closed-loop estimate itself (``softctl track --estimate-payload``
with the written file) is what the tests check on the rigs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import stats

#: blocks per segment, and the held-out ones (0-based): blocks 2 and 5 of 6
BLOCKS = 6
HELD = (1, 4)
#: held-out RMS may exceed the nominal one by this fraction before it counts as worse
RMS_TOLERANCE = 0.01
#: a payload estimate may be this much further from the known weight (kg, and fraction of it)
PAYLOAD_TOLERANCE = (0.02, 0.01)
#: output dimensions of the compared outputs
OUTPUT_DIMS = {"length": 1, "bend": 2, "tip": 3}


def split_blocks(log, blocks: int = BLOCKS, held=HELD) -> tuple[np.ndarray, np.ndarray]:
    """``(fit_rows, held_rows)`` index arrays of ``log`` (module docstring)."""
    seg = np.asarray(log.segment)
    m = np.asarray(log.payload)
    fit, out = [], []
    for key in sorted(set(zip(seg.tolist(), m.tolist()))):
        rows = np.flatnonzero((seg == key[0]) & (m == key[1]))     # in time order
        if len(rows) < 2 * blocks:
            fit.append(rows)
            continue
        edges = np.linspace(0, len(rows), blocks + 1).round().astype(int)
        for k in range(blocks):
            (out if k in held else fit).append(rows[edges[k]:edges[k + 1]])
    cat = lambda parts: np.sort(np.concatenate(parts)) if parts else np.zeros(0, int)   # noqa: E731
    return cat(fit), cat(out)


def output_kind(output: str) -> str:
    """``length``, ``bend`` or ``tip``: the kind of a compared output (``s2.bend`` -> ``bend``:
    a chain segment's output, named by its 1-based segment)."""
    return output.rsplit(".", 1)[-1]


def output_dim(output: str) -> int:
    """Dimension of a compared output (:data:`OUTPUT_DIMS` of its :func:`output_kind`)."""
    return OUTPUT_DIMS[output_kind(output)]


def measured_outputs(log) -> dict:
    """``{output: (n, k)}`` measured ``length``, ``bend`` (bend vector), ``tip`` of ``log``,
    and a chain's per-segment ``s<k>.length``, ``s<k>.bend`` (from ``s<k>.alpha``, ``s<k>.beta``)."""
    out = {}
    pres = [""] + sorted({k.rsplit(".", 1)[0] + "." for k in log.measured if "." in k},
                         key=lambda p: int(p[1:-1]) if p[1:-1].isdigit() else 0)
    for pre in pres:
        if pre + "length" in log.measured:
            out[pre + "length"] = log.measured[pre + "length"][:, None]
        if pre + "alpha" in log.measured:
            a, b = log.measured[pre + "alpha"], log.measured[pre + "beta"]
            out[pre + "bend"] = np.stack([a * np.cos(b), a * np.sin(b)], axis=1)
    if "tip_x" in log.measured:
        out["tip"] = np.stack([log.measured[q] for q in ("tip_x", "tip_y", "tip_z")], axis=1)
    return out


def predict(model, pressures, payload, payload_model: str = "exact", outputs=None) -> dict:
    """``{output: (n, k)}`` of ``model`` for pressures (n, N) Pa and payloads (n,) kg: the
    outputs named (default: ``length``, ``bend``, ``tip``), those the model has."""
    if getattr(model, "supports_payload", False):
        raw = model.raw(pressures, payload=payload, payload_model=payload_model)
    else:
        raw = model.raw(pressures)
    names = OUTPUT_DIMS if outputs is None else outputs
    return {o: np.asarray(raw[o], float).reshape(-1, output_dim(o)) for o in names if o in raw}


def output_rms(model, log, payload_model: str = "exact") -> dict:
    """Per measured output, the RMS of the error norm of ``model`` on ``log`` (module docstring)."""
    meas = measured_outputs(log)
    pred = predict(model, log.pressures, log.payload, payload_model, outputs=list(meas))
    return {o: float(np.sqrt(np.mean(np.sum((pred[o] - y) ** 2, axis=1)))) for o, y in meas.items() if o in pred}


def payload_estimate(model, log, weights: dict, payload_model: str = "exact",
                     upper: float | None = None) -> tuple[float, float]:
    """``(estimate, standard error)`` kg of the payload that explains ``log`` (module docstring).

    ``weights``: ``{output: 1/std}`` of the outputs used (``length``, ``bend``).
    """
    from scipy.optimize import minimize_scalar

    meas = {o: y for o, y in measured_outputs(log).items()
            if output_kind(o) in ("length", "bend") and output_kind(o) in weights}
    if not meas:
        return math.nan, math.nan
    n = len(log)
    P = log.pressures

    def resid(m):
        pred = predict(model, P, np.full(n, m), payload_model, outputs=list(meas))
        return np.concatenate([(pred[o] - y) * weights[output_kind(o)] for o, y in meas.items()], axis=1)

    hi = upper if upper is not None else max(10.0, 5.0 * float(np.max(log.payload)))
    sol = minimize_scalar(lambda m: float(np.sum(resid(m) ** 2)), bounds=(0.0, hi), method="bounded",
                          options={"xatol": 1e-5})
    m = float(sol.x)
    h = 1e-3
    J = (resid(m + h) - resid(max(m - h, 0.0))) / (m + h - max(m - h, 0.0))
    cov, _ = stats.hac_covariance(J[:, :, None], resid(m), log.groups())
    return m, float(math.sqrt(max(cov[0, 0], 0.0)))


@dataclass
class ValidationReport:
    """Held-out comparison of the calibrated with the nominal model (module docstring).

    Attributes
    ----------
    source : ``"time blocks"`` or the held-out log's path
    samples : held-out rows
    rms_nominal, rms_calibrated : ``{output: RMS}`` (``length`` m, ``bend`` rad, ``tip`` m)
    worse : outputs on which the calibration is worse
    payload : per known payload, ``{"known", "nominal", "calibrated", "nominal_std",
        "calibrated_std", "worse"}`` (kg)
    """

    source: str
    samples: int
    rms_nominal: dict
    rms_calibrated: dict
    worse: list = field(default_factory=list)
    payload: list = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return not self.worse and not any(p["worse"] for p in self.payload)

    def reasons(self) -> list[str]:
        """Why it failed, in words (empty when it passed)."""
        out = []
        for o in self.worse:
            out.append(f"held-out {o} residual {_fmt(o, self.rms_calibrated[o])} is worse than the nominal "
                       f"model's {_fmt(o, self.rms_nominal[o])}")
        for p in self.payload:
            if p["worse"]:
                out.append(f"held-out payload estimate {p['calibrated']:.3f} kg for the known {p['known']:g} kg "
                           f"is worse than the nominal model's {p['nominal']:.3f} kg")
        return out

    def lines(self) -> list[str]:
        out = [f"validation on {self.samples} held-out samples ({self.source}), nominal -> calibrated:"]
        for o in self.rms_nominal:
            out.append(f"  {o} residual RMS {_fmt(o, self.rms_nominal[o])} -> {_fmt(o, self.rms_calibrated[o])}"
                       + ("  WORSE" if o in self.worse else ""))
        for p in self.payload:
            out.append(f"  payload estimate for the known {p['known']:g} kg: {p['nominal']:.3f} -> "
                       f"{p['calibrated']:.3f} kg (+- {p['calibrated_std']:.3f})" + ("  WORSE" if p["worse"] else ""))
        return out

    def as_dict(self) -> dict:
        return {"source": self.source, "samples": self.samples, "rms_nominal": self.rms_nominal,
                "rms_calibrated": self.rms_calibrated, "worse": self.worse, "payload": self.payload,
                "passed": self.passed}


def _fmt(output: str, v: float) -> str:
    return f"{math.degrees(v):.4g} deg" if output_kind(output) == "bend" else f"{v * 1e3:.4g} mm"


def validate(nominal, calibrated, log, weights: dict, payload_model: str = "exact",
             source: str = "time blocks") -> ValidationReport:
    """Compare ``calibrated`` with ``nominal`` on the held-out ``log`` (module docstring)."""
    r0 = output_rms(nominal, log, payload_model)
    r1 = output_rms(calibrated, log, payload_model)
    worse = [o for o in r0 if r1[o] > r0[o] * (1.0 + RMS_TOLERANCE)]
    pay = []
    if getattr(nominal, "supports_payload", False):
        for m in log.payload_values():
            if m <= 0:
                continue
            rows = log.subset(log.payload == m)
            e0, s0 = payload_estimate(nominal, rows, weights, payload_model)
            e1, s1 = payload_estimate(calibrated, rows, weights, payload_model)
            if not (math.isfinite(e0) and math.isfinite(e1)):
                continue
            tol = max(PAYLOAD_TOLERANCE[0], PAYLOAD_TOLERANCE[1] * m)
            pay.append({"known": m, "nominal": e0, "calibrated": e1, "nominal_std": s0, "calibrated_std": s1,
                        "samples": len(rows), "worse": bool(abs(e1 - m) > abs(e0 - m) + tol)})
    return ValidationReport(source=source, samples=len(log), rms_nominal=r0, rms_calibrated=r1, worse=worse,
                            payload=pay)
