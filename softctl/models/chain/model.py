"""The chain as an :class:`~softctl.models.base.ArmModel`, and its pose for a batch of pressures."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...errors import GeometryError
from ..base import ArmModel, as_batch, check_payload
from ..extensa import pose_violations
from ..multidof import _check_named_limits
from .equilibrium import NEWTON_STEPS, chain_equations
from .files import load_chain
from .params import ChainParams


class Chain(ArmModel):
    """Modules of any type in series (ExtenSA, foldable, silicone), carrying their own weight."""

    name = "chain"
    casadi_scalar_inputs = ("payload",)
    supports_payload = True

    @classmethod
    def default_params(cls):
        return ChainParams()

    @classmethod
    def from_file(cls, path) -> "Chain":
        """The chain described by a chain file (:func:`load_chain`)."""
        return cls(load_chain(path))

    @classmethod
    def params_from_file(cls, path) -> ChainParams:
        """The parameters of a chain file (:func:`load_chain`): what a simulated rig's or a
        command's ``params`` file means for the model ``chain``."""
        return load_chain(path)

    @property
    def models(self) -> list[ArmModel]:
        """The single model of every segment (for names, limits), base first."""
        return [s.kind.model(s.params) for s in self.params.segments]

    @property
    def splits(self) -> list[int]:
        """Number of pressures of every segment, base first."""
        return [m.n_inputs for m in self.models]

    @property
    def n_inputs(self) -> int:
        return sum(self.splits)

    @property
    def input_names(self) -> list[str]:
        """``s<i>.<name>`` with segment ``i`` and the module's own name (1-based both)."""
        return [f"s{i + 1}.{n}" for i, m in enumerate(self.models) for n in m.input_names]

    def pressure_limits(self):
        lims = [m.pressure_limits() for m in self.models]
        return (np.concatenate([np.asarray(lo, float) for lo, _ in lims]),
                np.concatenate([np.asarray(hi, float) for _, hi in lims]))

    def workspace_limits(self):
        lims = [m.workspace_limits() for m in self.models]
        return (np.concatenate([np.asarray(lo, float) for lo, _ in lims]),
                np.concatenate([np.asarray(hi, float) for _, hi in lims]))

    def equations(self, ops, pressures, p, payload=None, payload_model="exact", newton_steps=NEWTON_STEPS,
                  unconverged="raise", derivatives="implicit"):
        return chain_equations(ops, pressures, p, payload=payload, payload_model=payload_model,
                               newton_steps=newton_steps, unconverged=unconverged, derivatives=derivatives)

    #: samples of the last :meth:`sample_workspace` without an equilibrium (left out)
    workspace_dropped: int = 0

    def sample_workspace(self, samples: int = 2000, seed: int = 0, include_corners: bool = True):
        """As :meth:`ArmModel.sample_workspace`, with gravity; samples without an equilibrium
        (the chain buckles) are left out and counted in :attr:`workspace_dropped`."""
        from ...workspace import Workspace

        self._unconverged = "nan"
        try:
            ws = ArmModel.sample_workspace(self, samples, seed=seed, include_corners=include_corners)
        finally:
            self._unconverged = "raise"
        ok = np.all(np.isfinite(ws.tips), axis=1)
        self.workspace_dropped = int((~ok).sum())
        if not ok.any():
            raise GeometryError("no sampled pressure gives the chain an equilibrium (it buckles under "
                                "its weight, or its weight crushes a foldable slice, everywhere)")
        return Workspace(model=ws.model, pressures=ws.pressures[ok], tips=ws.tips[ok])

    _unconverged = "raise"

    def workspace_by_orientation(self, orientations=("upright", "hanging", "horizontal"), samples: int = 2000,
                                 seed: int = 0, payload=None) -> list["OrientationWorkspace"]:
        """The workspace under gravity for each base orientation, against the weightless one.

        The same pressure samples (:meth:`sample_workspace`, seeded: the box corners and
        ``samples`` uniform draws) for every orientation (names or 3x3 rotations, as
        :class:`ChainParams` takes them) and ``payload`` (kg; None: the chain's). Samples
        without an equilibrium in an orientation are left out of it and counted.
        """
        import dataclasses

        from ...workspace import Workspace

        m = self.params.payload if payload is None else check_payload(payload)
        free = Chain(dataclasses.replace(self.params, gravity=0.0))
        ref = free.sample_workspace(samples, seed=seed)
        out = []
        for o in orientations:
            arm = Chain(dataclasses.replace(self.params, orientation=o))
            arm._unconverged = "nan"
            try:
                tips = arm.raw(ref.pressures, payload=m)["tip"]
            finally:
                arm._unconverged = "raise"
            ok = np.all(np.isfinite(tips), axis=1)
            if not ok.any():
                raise GeometryError(f"orientation {o!r}: no sampled pressure gives the chain an equilibrium")
            ws = Workspace(model=self.name, pressures=ref.pressures[ok], tips=tips[ok])
            out.append(OrientationWorkspace(orientation=o, rotation=arm.params.rotation, workspace=ws,
                                            sag=np.linalg.norm(tips[ok] - ref.tips[ok], axis=1),
                                            dropped=int((~ok).sum()), payload=m))
        return out

    def raw(self, pressures, params_view=None, **options):
        if self._unconverged != "raise":
            options.setdefault("unconverged", self._unconverged)
        return ArmModel.raw(self, pressures, params_view, **options)

    def limits(self) -> list[tuple[str, float, float]]:
        """``(name, lo, hi)`` of every row of the ``limits`` output, in order (empty: none).

        Smooth expressions of the per-segment limits, for soft constraints of an optimiser:
        ExtenSA ``s<i>.length`` in ``[length_min, length_max]`` (m) and ``s<i>.bend_sq``
        (``alpha^2``, rad^2) at most ``alpha_max^2``; foldable ``s<i>.margin`` (``a^2 - D``,
        m^2) at least 0.
        """
        out = []
        for i, s in enumerate(self.params.segments):
            p = s.params
            if s.model == "extensa":
                out += [(f"s{i + 1}.length", p.length_min, p.length_max),
                        (f"s{i + 1}.bend_sq", -math.inf, p.alpha_max ** 2)]
            elif s.model == "foldable":
                out.append((f"s{i + 1}.margin", 0.0, math.inf))
        return out

    def sensor_outputs(self):
        """Per segment ``i`` (1-based): a length encoder ``s<i>.length`` (m; ExtenSA and silicone
        segments, whose models have a centreline length) and an IMU pair ``s<i>.alpha``,
        ``s<i>.beta`` (rad): the segment's own bend relative to its base (the output
        ``s<i>.bend``; IMUs on consecutive end plates give it as their relative tilt); and a tip
        tracker ``x, y, z`` (m, base frame)."""
        from ..base import SensorOutput

        out = []
        for i, s in enumerate(self.params.segments):
            if "length" in s.kind.outputs:
                out.append(SensorOutput("length", (f"s{i + 1}.length",), f"s{i + 1}.length"))
        for i in range(len(self.params.segments)):
            out.append(SensorOutput("imu", (f"s{i + 1}.alpha", f"s{i + 1}.beta"), f"s{i + 1}.bend"))
        out.append(SensorOutput("tip", ("x", "y", "z"), "tip"))
        return out

    def measured_tip_keys(self) -> tuple:
        """``s<i>.length``, ``s<i>.alpha``, ``s<i>.beta`` of every segment when every segment is
        a constant-curvature one (ExtenSA, silicone module): then the measured segment poses and
        the rigid sections give the tip (:meth:`measured_tip`); else empty (a foldable segment's
        pose is not its measured bend and length)."""
        if not all(s.model in ("extensa", "module") for s in self.params.segments):
            return ()
        return tuple(f"s{i + 1}.{k}" for i in range(len(self.params.segments)) for k in ("length", "alpha", "beta"))

    def measured_tip(self, sensors):
        """The tip (3,) m, base frame, from every segment's measured length and bend
        (:meth:`measured_tip_keys`): the constant-curvature transform of each
        (:func:`softctl.kinematics.cc_transform`) and the rigid sections between them, as in
        the chain's own kinematics; None when a reading is missing or not finite."""
        from ... import kinematics as kin
        from ...backend import NUMPY

        keys = self.measured_tip_keys()
        if not keys or not all(k in sensors for k in keys):
            return None
        vals = [float(sensors[k]) for k in keys]
        if not math.isfinite(sum(vals)):
            return None
        frame = kin.identity()
        for i, s in enumerate(self.params.segments):
            length, a, b = vals[3 * i: 3 * i + 3]
            frame = kin.compose(frame, kin.cc_transform(NUMPY, length, a * math.cos(b), a * math.sin(b)))
            if s.rigid is not None:
                frame = kin.compose(frame, s.rigid.transform())
        return np.array([float(v) for v in frame[1]])

    #: per module type, the parameters a simulated rig perturbs (stiffness and geometry laws)
    UNCERTAIN = {"extensa": ("area", "stiffness", "rest_length"), "foldable": ("stiffness", "rest_length"),
                 "module": ("elong_gain", "channel_area")}

    def uncertain_parameters(self):
        """Per segment its module's pressure-law parameters (:attr:`UNCERTAIN`) and its
        ``mass``: what a simulated chain rig hides as offsets."""
        return [f"s{i + 1}.{name}" for i, s in enumerate(self.params.segments)
                for name in (*self.UNCERTAIN[s.model], "mass")]

    def evaluate(self, pressures, payload=None, payload_model: str = "exact",
                 check_pressures: bool = True) -> "ChainPose":
        """Pose for pressures (n_inputs,) or (batch, n_inputs), Pa, base segment first.

        ``payload`` kg (None: the chain's). Pressures outside the limits raise
        :class:`~softctl.errors.LimitError` naming the channel; a pose outside an ExtenSA
        segment's length or bending limits is returned with ``within_limits=False``.
        """
        arr, single = as_batch(pressures, self.n_inputs)
        m = self.params.payload if payload is None else check_payload(payload)
        if check_pressures:
            lo, hi = self.pressure_limits()
            _check_named_limits(arr, lo, hi, self.input_names)
        raw = self.raw(arr, payload=m, payload_model=payload_model)
        viol = [[] for _ in range(arr.shape[0])]
        for i, s in enumerate(self.params.segments):
            if s.model == "extensa":
                for b, v in enumerate(pose_violations(s.params, raw[f"s{i + 1}.alpha"],
                                                      raw[f"s{i + 1}.length"])):
                    viol[b] += [f"segment {i + 1}: {x}" for x in v]
            elif s.model == "module":      # a channel the carried weight shortens to <= 0: no longer the model
                lengths = np.asarray(raw[f"s{i + 1}.channel_lengths"], float).reshape(arr.shape[0], -1)
                for b in np.flatnonzero(np.min(lengths, axis=1) <= 0):
                    j = int(np.argmin(lengths[b]))
                    viol[b].append(f"segment {i + 1}: channel ch{j + 1} length {lengths[b, j]:.4g} m <= 0 "
                                   "(crushed by the weight it carries)")
        return ChainPose(raw=raw, models=tuple(s.model for s in self.params.segments),
                         payload=m if payload_model == "exact" else 0.0,
                         rotation_world=self.params.rotation, violations=viol, single=single)

    def pose_records(self, pressures, payload=None, payload_model: str = "exact") -> list[dict]:
        """JSON-ready dicts, one per pressure row (see :meth:`ChainPose.as_dicts`)."""
        arr, _ = as_batch(pressures, self.n_inputs)
        return self.evaluate(arr, payload, payload_model).as_dicts()


@dataclass(frozen=True)
class OrientationWorkspace:
    """The workspace of a chain in one base orientation (:meth:`Chain.workspace_by_orientation`).

    Attributes
    ----------
    orientation : its name or rotation, as given
    rotation : (3, 3) base -> world
    workspace : :class:`~softctl.workspace.Workspace`, tips in the base frame
    sag : (k,) m, distance of each tip from the weightless tip at the same pressures
    dropped : samples without an equilibrium, left out
    payload : kg
    """

    orientation: object
    rotation: np.ndarray
    workspace: object
    sag: np.ndarray
    dropped: int
    payload: float

    @property
    def tips_world(self) -> np.ndarray:
        """(k, 3) m, the tips in world axes (origin at the base)."""
        return self.workspace.tips @ self.rotation.T

    def summary(self) -> dict:
        """JSON-ready: orientation, samples, dropped, the world bounding box (m), reach (m) and
        the sag against the weightless chain (largest and median, m)."""
        w = self.tips_world
        name = self.orientation if isinstance(self.orientation, str) else self.rotation.tolist()
        return {"orientation": name, "payload": self.payload, "samples": int(w.shape[0]),
                "no_equilibrium": self.dropped,
                "bbox_world": {"min": _floats(w.min(axis=0)), "max": _floats(w.max(axis=0))},
                "max_reach_m": float(np.max(np.linalg.norm(w, axis=1))),
                "max_sag_m": float(np.max(self.sag)), "median_sag_m": float(np.median(self.sag))}


@dataclass(frozen=True)
class ChainPose:
    """Pose of a chain for a batch of pressure rows.

    Attributes
    ----------
    raw : every output of :func:`chain_equations` with a leading batch axis
    models : module type of every segment
    payload : kg at the tip
    rotation_world : (3, 3) base orientation Q (base -> world)
    violations : per row, the segment limits it breaks
    single : the input was one pressure vector
    """

    raw: dict
    models: tuple
    payload: float
    rotation_world: np.ndarray
    violations: list
    single: bool = False

    def _pick(self, x):
        return x[0] if self.single else x

    @property
    def tip(self) -> np.ndarray:
        """Tip (m, base frame): (3,) or (batch, 3)."""
        return self._pick(self.raw["tip"])

    @property
    def tip_world(self) -> np.ndarray:
        """Tip (m) in world axes (origin at the base): ``Q tip``."""
        return self._pick(self.raw["tip"] @ self.rotation_world.T)

    @property
    def rotation(self) -> np.ndarray:
        return self._pick(self.raw["rotation"])

    @property
    def loads(self) -> np.ndarray:
        """(…, segments, 3): end-normal force (N) and end-frame moment x, y (N m) per segment."""
        return self._pick(self.raw["loads"].reshape(-1, len(self.models), 3))

    @property
    def within_limits(self):
        ok = np.array([not v for v in self.violations])
        return self._pick(ok)

    def segment(self, i: int) -> dict:
        """Outputs of segment ``i`` (0-based) without their prefix (batch axis first when the
        input was a batch)."""
        pre = f"s{i + 1}."
        return {k[len(pre):]: self._pick(v) for k, v in self.raw.items() if k.startswith(pre)}

    def as_dicts(self) -> list[dict]:
        """JSON records: ``tip``, ``tip_world``, ``payload``, ``within_limits``, ``violations``
        and ``segments``: per segment its ``model``, ``tip`` (m, chain frame), ``load``
        (``force`` N, ``moment`` N m) and the single model's pose fields (ExtenSA: alpha,
        beta, length, within_limits; foldable: bend_direction, tilt, margin, backbone;
        module: length, kappa, phi, theta, bend, channel_lengths)."""
        tips = self.raw["tip"]
        world = tips @ self.rotation_world.T
        loads = self.raw["loads"].reshape(tips.shape[0], -1, 3)
        recs = []
        for b in range(tips.shape[0]):
            segs = []
            for i, model in enumerate(self.models):
                s = {k[len(f"s{i + 1}."):]: v for k, v in self.raw.items() if k.startswith(f"s{i + 1}.")}
                rec = {"segment": i + 1, "model": model, "tip": _floats(s["tip"][b]),
                       "load": {"force": float(loads[b, i, 0]), "moment": _floats(loads[b, i, 1:])}}
                if model == "extensa":
                    rec.update(alpha=float(s["alpha"][b]), beta=float(s["beta"][b]),
                               length=float(s["length"][b]),
                               within_limits=not any(v.startswith(f"segment {i + 1}:")
                                                     for v in self.violations[b]))
                elif model == "foldable":
                    rec.update(bend_direction=float(s["bend_direction"][b]), tilt=float(s["tilt"][b]),
                               margin=float(s["margin"][b]),
                               backbone=[_floats(q) for q in s["backbone"][b]])
                else:
                    rec.update(length=float(s["length"][b]), kappa=float(s["kappa"][b]),
                               phi=float(s["phi"][b]), theta=float(s["theta"][b]),
                               bend=_floats(s["bend"][b]), channel_lengths=_floats(s["channel_lengths"][b]))
                segs.append(rec)
            recs.append({"tip": _floats(tips[b]), "tip_world": _floats(world[b]), "payload": self.payload,
                         "within_limits": not self.violations[b], "violations": list(self.violations[b]),
                         "segments": segs})
        return recs


def _floats(v) -> list[float]:
    return [float(x) + 0.0 for x in np.ravel(v)]
