"""What a log excites: pressure patterns, pressure range per bellows, payloads, outputs.

A term can only be fitted from a log that moves it. For a bellows arm the pressures
are split into *patterns* (an orthonormal basis of the N pressures, from the bellows
angles ``theta_i``, :func:`pressure_modes`):

* ``mean``: all bellows together (``Phi_p``); lengthens the arm;
* ``cos1``, ``sin1``: the bending patterns (``Phi_c``, ``Phi_s``); bend the arm;
* ``cos2``, ``sin2``, ..., (``cos3`` for six bellows): patterns the nominal model
  says do nothing (``sum cos(m theta_i) P_i`` for ``m >= 2``); they matter only
  through per-bellows differences, which is what an output correction fits.

An ordinary tracking log moves only the first three (a minimum-norm inverse puts the
pressures in their span), so correction terms on the others cannot be fitted from it;
:func:`softctl.calibration.plan.make_plan` writes a sequence that moves all of them.

A pattern is *excited* when its standard deviation over the log, after removing what
the patterns before it (in the order above) that are excited already explain, is at
least ``EXCITED_FRACTION`` (5 %) of the pressure range ``p_max - p_min`` (15 kPa for
ExtenSA). Patterns that move only together with others (a trajectory whose pressures
all follow one sine: every pattern has a large standard deviation, but they span two
directions) are therefore not all excited: their terms could not be told apart, and
fitting them anyway puts large opposite gains on them, fitted to noise. The report also gives each bellows' pressure range against its limits, the
rank and condition number of the (centred) pressure regressors (rank: principal
directions with at least that standard deviation; condition number: the ratio of the
largest to the smallest principal standard deviation, infinite when a direction does
not move at all), the known payloads and the measured outputs, and names in words
what is missing.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: a pattern is excited when its std is at least this fraction of the pressure range
EXCITED_FRACTION = 0.05
#: a bellows whose logged range is below this fraction of its limits is named
BELLOWS_FRACTION = 0.10


def pressure_modes(model) -> tuple[list[str], np.ndarray]:
    """Names and an orthonormal basis ``B`` (N, N) (columns) of the pressure patterns.

    Bellows arms: ``mean``, ``cos1``, ``sin1``, ``cos2``, ... from the model's bellows
    angles (module docstring; Gram-Schmidt in that order, so an uneven layout still gets
    an orthonormal basis whose first patterns span the same pressures). Other models:
    one pattern per channel, named by the model's input names.
    """
    n = model.n_inputs
    params = getattr(model, "params", None)
    if params is None or not hasattr(params, "n_bellows"):
        names = list(getattr(model, "input_names", [f"P{i + 1}" for i in range(n)]))
        return names, np.eye(n)
    from ..models.extensa import bellows_angles

    th = bellows_angles(params)
    cands = [("mean", np.ones(n))]
    for m in range(1, n // 2 + 1):
        cands += [(f"cos{m}", np.cos(m * th)), (f"sin{m}", np.sin(m * th))]
    names, cols = [], []
    for name, v in cands:
        v = v.astype(float)
        for c in cols:
            v = v - (c @ v) * c
        nv = np.linalg.norm(v)
        if nv > 1e-8 * np.sqrt(n):
            names.append(name)
            cols.append(v / nv)
        if len(cols) == n:
            break
    return names, np.stack(cols, axis=1)


MODE_WORDS = {"mean": "all bellows together", "cos1": "bending toward x", "sin1": "bending toward y"}


def mode_words(name: str) -> str:
    """What a pattern is, in words."""
    if name in MODE_WORDS:
        return MODE_WORDS[name]
    if name[:3] in ("cos", "sin") and name[3:].isdigit():
        return f"pattern {name} (no effect in the nominal model; seen only through per-bellows differences)"
    return f"channel {name}"


@dataclass
class ExcitationReport:
    """What a log excites (module docstring). Pressures in Pa.

    Attributes
    ----------
    modes : list of ``{"name", "std", "independent_std", "excited"}``, one per pressure pattern
        (std: of the pattern; independent_std: of what it adds to the excited ones before it)
    bellows : list of ``{"bellows" (1-based), "min", "max", "std", "coverage"}`` (coverage:
        fraction of the bellows' pressure range covered by the log)
    threshold : std a pattern needs to count as excited, Pa
    condition : condition number of the centred pressure regressors (inf: a direction does not move)
    rank : principal directions of the centred pressures with a std of at least ``threshold`` (of N)
    payloads : distinct known payloads, kg
    outputs : measured outputs (``length``, ``bend``, ``tip``; a chain's ``s<k>.length``, ``s<k>.bend``)
    samples : rows the report is about
    missing : sentences naming what the log does not excite
    """

    modes: list
    bellows: list
    threshold: float
    condition: float
    rank: int
    payloads: list
    outputs: list
    samples: int
    missing: list = field(default_factory=list)

    @property
    def excited(self) -> list[str]:
        """Names of the excited patterns."""
        return [m["name"] for m in self.modes if m["excited"]]

    @property
    def anything(self) -> bool:
        """True when at least one pattern is excited or the payload varies."""
        return bool(self.excited) or len(self.payloads) > 1

    def as_dict(self) -> dict:
        return {"modes": self.modes, "bellows": self.bellows, "threshold_pa": self.threshold,
                "condition": self.condition if np.isfinite(self.condition) else None, "rank": self.rank,
                "payloads_kg": self.payloads, "outputs": self.outputs, "samples": self.samples,
                "missing": self.missing}

    def lines(self) -> list[str]:
        """Human-readable report, kPa."""
        cond = f"{self.condition:.3g}" if np.isfinite(self.condition) else "infinite"
        out = [f"excitation ({self.samples} samples): pressure regressors of rank {self.rank} of "
               f"{len(self.modes)} (directions with a std of at least {self.threshold / 1e3:.3g} kPa), "
               f"condition number {cond}"]
        out.append("  pressure patterns (std, independent std, kPa): " + ", ".join(
            f"{m['name']} {m['std'] / 1e3:.3g}/{m['independent_std'] / 1e3:.3g}"
            f"{'' if m['excited'] else ' (not excited)'}" for m in self.modes))
        out.append("  bellows range (kPa): " + ", ".join(
            f"{b['bellows']}: {b['min'] / 1e3:.0f}..{b['max'] / 1e3:.0f}" for b in self.bellows))
        out.append(f"  known payloads: {', '.join(f'{m:g}' for m in self.payloads)} kg; measured: "
                   f"{', '.join(self.outputs)}")
        out += [f"  missing: {m}" for m in self.missing]
        return out


def excitation(model, log) -> ExcitationReport:
    """The :class:`ExcitationReport` of ``log`` (a :class:`~softctl.calibration.RunLog`) for ``model``."""
    names, B = pressure_modes(model)
    P = np.asarray(log.pressures, float)
    lo, hi = (np.broadcast_to(np.asarray(v, float), (model.n_inputs,)) for v in model.pressure_limits())
    span = float(np.mean(hi - lo))
    thr = EXCITED_FRACTION * span
    Pc = P - P.mean(axis=0) if len(P) else P
    z = Pc @ B
    std = z.std(axis=0) if len(P) else np.zeros(len(names))
    modes, basis = [], []
    for j, nm in enumerate(names):
        # what this pattern does that the patterns already taken do not (collinear patterns
        # in a log, e.g. mean and cos1 on a trajectory, would leave a term fitted to noise)
        r = z[:, j].copy() if len(P) else np.zeros(0)
        for q in basis:
            r = r - (q @ r) * q
        own = float(np.sqrt(np.mean(r ** 2))) if len(P) else 0.0
        ok = own >= thr
        if ok:
            basis.append(r / np.linalg.norm(r))
        modes.append({"name": nm, "std": float(std[j]), "independent_std": own, "excited": bool(ok)})
    sv = np.linalg.svd(Pc / np.sqrt(max(len(P), 1)), compute_uv=False) if len(P) > 1 else np.zeros(1)
    rank = int(np.sum(sv >= thr))
    cond = float(sv[0] / sv[-1]) if len(sv) == model.n_inputs and sv[-1] > 0 else float("inf")
    bellows = []
    for i in range(model.n_inputs):
        mn, mx = (float(P[:, i].min()), float(P[:, i].max())) if len(P) else (0.0, 0.0)
        bellows.append({"bellows": i + 1, "min": mn, "max": mx, "std": float(P[:, i].std()) if len(P) else 0.0,
                        "coverage": (mx - mn) / float(hi[i] - lo[i]) if hi[i] > lo[i] else 0.0})
    from .validation import measured_outputs

    outputs = list(measured_outputs(log))
    rep = ExcitationReport(modes=modes, bellows=bellows, threshold=thr, condition=cond, rank=rank,
                           payloads=log.payload_values(), outputs=outputs, samples=len(P))
    # the A/k hint is a single bellows arm's; a chain's own weight loads its segments (the fit's
    # identifiability check names what it cannot separate)
    single = not hasattr(getattr(model, "params", None), "segments")
    rep.missing = _missing(rep, bool(getattr(model, "supports_payload", False)) and single)
    return rep


def _missing(rep: ExcitationReport, payload_model: bool) -> list[str]:
    out = []
    dead = [m["name"] for m in rep.modes if not m["excited"]]
    if len(dead) == len(rep.modes):
        largest = max(rep.modes, key=lambda m: m["std"])
        out.append(f"no pressure pattern is excited: the largest, {largest['name']}, has a std of "
                   f"{largest['std'] / 1e3:.3g} kPa, below {rep.threshold / 1e3:.3g} kPa (the pressures hardly "
                   "vary, or their unit is not the one given with --unit; `softctl calibrate plan` writes an "
                   "exciting sequence, `softctl calibrate run` plays it)")
    elif dead:
        out.append(f"pressure patterns {', '.join(dead)} are not excited (std below {rep.threshold / 1e3:.3g} kPa, or "
                   "only together with other patterns): correction terms on them cannot be fitted and are left "
                   "out (nominal model there); `softctl calibrate plan` excites every pattern")
    narrow = [b["bellows"] for b in rep.bellows if b["coverage"] < BELLOWS_FRACTION]
    if narrow and len(dead) < len(rep.modes):
        out.append(f"bellows {', '.join(map(str, narrow))} cover less than {BELLOWS_FRACTION:.0%} of their "
                   "pressure range")
    if payload_model and (len(rep.payloads) < 2 or not any(m > 0 for m in rep.payloads)):
        out.append("no known payload besides " + (f"{rep.payloads[0]:g} kg" if rep.payloads else "none")
                   + ": the spring rate (k) and gravity cannot be separated from the area (A enters the "
                   "unloaded model only as A/k); a known weight in part of the run separates them "
                   "(--known-payload)")
    kinds = {o.rsplit(".", 1)[-1] for o in rep.outputs}
    if "bend" not in kinds and "tip" not in kinds:
        out.append("no bend measurement (alpha/beta or tip): the bend cannot be calibrated")
    if "length" not in kinds and "tip" not in kinds:
        out.append("no length measurement (length or tip): the length cannot be calibrated")
    return out
