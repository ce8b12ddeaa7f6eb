"""The chain's equilibrium, written once: kinematics, carried weights, Newton solve.

See :mod:`softctl.models.chain` for the load rule and the solve.
"""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

from ... import kinematics as kin
from ...backend import CASADI, NUMPY
from ...errors import GeometryError, ParameterError
from .. import _dual
from .params import _is_zero


#: Newton steps unrolled in the CasADi expression (numpy iterates to convergence). Four give
#: the tip to 1e-15 m on ExtenSA chains (20 kg included) and foldable chains, to 2e-11 m on the
#: softest (two silicone modules held out horizontally); the ``residual`` output says how well.
NEWTON_STEPS = 4
#: Newton iterations the numpy solve may take before it reports a failure.
MAX_ITER = 40
PAYLOAD_MODELS = ("exact", "none")


def _mtv(r, v):
    """``R^T v`` for a rotation given as nested lists."""
    return [r[0][i] * v[0] + r[1][i] * v[1] + r[2][i] * v[2] for i in range(3)]


def _cross(a, b):
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _split_pressures(pressures, pv):
    groups, start = [], 0
    for s in pv.segments:
        n = _n_inputs(s)
        groups.append(list(pressures[start:start + n]))
        start += n
    return groups


def _n_inputs(seg) -> int:
    if seg.kind.name == "extensa":
        return int(seg.p.n_bellows)
    if seg.kind.name == "module":
        return int(seg.p.n_channels)
    return 3


def _forward(ops, pv, groups, w, payload):
    """Chain kinematics for loads ``w`` (3 per segment, or None: no load).

    Returns per-segment states and the carried wrench ``W`` of each segment (3 per
    segment, module docstring), all in the given backend.
    """
    frame = kin.identity()
    segs, joints = [], []
    for j, seg in enumerate(pv.segments):
        load = None if w is None else w[3 * j:3 * j + 3]
        try:
            rot, end, top, arm, out = seg.kind.pose(ops, groups[j], seg.p, load)
        except GeometryError as e:      # numpy only: name the segment, and the load
            what = " under the weight it carries" if load is not None else ""
            raise GeometryError(f"chain segment {j + 1} ({seg.kind.name}){what}: {e}") from None
        r0, o = frame
        end_frame = kin.compose(frame, (rot, end))
        st = SimpleNamespace(origin=o, base_rot=r0, rot=end_frame[0], end=end_frame[1], out=out,
                             top=kin.vadd(kin.matvec(r0, top), o),
                             arm=None if arm is None else kin.vadd(kin.matvec(r0, arm), o),
                             masses=seg.masses, rigid_mass=0.0, rigid_mid=None)
        joints.append(end_frame[1])
        frame = end_frame
        if seg.rigid is not None:
            r_rot, r_t = seg.rigid.transform()
            st.rigid_mass = seg.rigid_mass
            st.rigid_mid = kin.vadd(kin.matvec(frame[0], [0.5 * v for v in r_t]), frame[1])
            frame = kin.compose(frame, (r_rot, r_t))
            joints.append(frame[1])
        segs.append(st)
    tip_rot, tip = frame
    g = [pv.gravity * d for d in pv.down]
    # carried mass and its first moment, accumulated from the tip toward the base
    m_tot = payload
    first = [payload * x for x in tip]
    loads = [None] * len(segs)
    for j in range(len(segs) - 1, -1, -1):
        st = segs[j]
        for m, pt in ((st.masses["top"], st.top), (st.masses["arm"], st.arm),
                      (st.rigid_mass, st.rigid_mid)):
            if pt is not None and not _is_zero(m):
                m_tot = m_tot + m
                first = [first[i] + m * pt[i] for i in range(3)]
        force = [m_tot * gi for gi in g]
        lever = [first[i] - m_tot * st.origin[i] for i in range(3)]
        moment = _cross(lever, g)
        f_loc, m_loc = _mtv(st.rot, force), _mtv(st.rot, moment)
        loads[j] = [f_loc[2], m_loc[0], m_loc[1]]
        mb = st.masses["base"]
        if not _is_zero(mb):
            m_tot = m_tot + mb
            first = [first[i] + mb * st.origin[i] for i in range(3)]
    return SimpleNamespace(segments=segs, joints=joints, tip=tip, rotation=tip_rot,
                           loads=[x for l in loads for x in l])


def _has_weight(pv, payload) -> bool:
    if _is_zero(pv.gravity):
        return False
    masses = [payload]
    for s in pv.segments:
        masses += list(s.masses.values()) + [s.rigid_mass]
    return not all(_is_zero(m) for m in masses)


def _batch_size(values) -> int:
    shape = np.broadcast_shapes(*[np.shape(v) for v in values if isinstance(v, (np.ndarray, float, int))])
    return int(np.prod(shape)) if shape else 1


def _solve_numpy(pv, groups, payload, n, unconverged):
    """Newton on the loads with dual-number Jacobians, batched; returns w (B, n) and the
    residual (B, n). Samples that do not converge raise, or get NaN (``unconverged="nan"``)."""
    leaves = [x for g in groups for x in g] + [v for v in vars(pv).values() if isinstance(v, np.ndarray)]
    batch = _batch_size(leaves + [payload])
    if batch == 1:       # one sample: floats, as the duals (numpy's per-call cost on tiny arrays dominates)
        groups = [[float(np.asarray(x).reshape(-1)[0]) for x in g] for g in groups]

    def resid(ops, w):
        st = _forward(ops, pv, groups, w, payload)
        return [w[i] - st.loads[i] for i in range(n)]

    def evaluate(w):
        return _dual.value_and_jacobian(resid(_dual.DUAL, _dual.seed(w)), batch, n)

    with np.errstate(all="ignore"):        # the branch not taken may divide by zero; checked below
        w0 = _forward(NUMPY, pv, groups, [0.0] * n, payload).loads
        w = np.stack([np.broadcast_to(np.asarray(x, float), (batch,)) for x in w0], axis=1)
        scale = 1.0 + np.max(np.abs(w), axis=1)
        r, jac = evaluate(w)
        norm = np.max(np.abs(r), axis=1)
        active = np.ones(batch, bool)
        stalled = np.zeros(batch, int)
        for _ in range(MAX_ITER):
            # met to rounding (loads are linear in the pose to first order: the next Newton
            # step would change them by far less than this residual)
            active &= ~(norm <= 1e-14 * scale)
            if not active.any():
                break
            step = np.linalg.solve(jac, r[..., None])[..., 0]
            step[~active] = 0.0
            # damped: halve the step where the full one increases the residual (soft segments
            # far from their weightless pose); a full Newton step otherwise, as in CasADi
            t = np.ones(batch)
            for _ in range(6):
                w_new = w - t[:, None] * step
                r_new, jac_new = evaluate(w_new)
                n_new = np.max(np.abs(r_new), axis=1)
                worse = active & (n_new > norm) & (norm > 1e-12 * scale)
                if not worse.any():
                    break
                t[worse] *= 0.5
            w, r, jac, norm = w_new, r_new, jac_new, n_new
            # a sample that needs damped steps again and again has no equilibrium near here
            stalled += t < 1.0
            active &= ~(np.max(np.abs(t[:, None] * step), axis=1) <= 1e-13 * scale) & (stalled < 8)
            if not active.any():
                break
        res = r
    bad = ~(np.max(np.abs(res), axis=1) <= 1e-9 * scale)
    if bad.any() and unconverged == "raise":
        i = int(np.argmax(bad))
        raise GeometryError(
            f"chain equilibrium not found for sample {i} (load residual {np.max(np.abs(res[i])):.3g} "
            f"after {MAX_ITER} Newton steps): the chain cannot carry its weight in that pose "
            "(it buckles under gravity)")
    w[bad] = np.nan
    return w, res


def _no_derivative(ca, x):
    """``x`` rounded to ``2^-52`` of a power of two above ``|x| + 1``: the value to within
    ``4.5e-16 (|x| + 1)``, with derivative zero (``floor``, ``ceil``)."""
    scale = 2.0 ** ca.ceil(ca.log(ca.fabs(x) + 1.0) / math.log(2.0))
    return ca.floor(x / scale * 2.0 ** 52) * scale / 2.0 ** 52


def _lu_solve(ca, a, b):
    """``a^-1 b`` for a small dense SX system by Gaussian elimination without pivoting.

    A third of the instructions of ``casadi.solve`` (QR) for 9 x 9. The chain's Newton matrix
    is ``I - dW/dw``, whose pivots stay of the order of its smallest singular value (checked
    on random chains of every type); where it is singular the chain buckles anyway.
    """
    n = a.shape[0]
    m = [[a[i, j] for j in range(n)] for i in range(n)]
    x = [b[i] for i in range(n)]
    for k in range(n):
        inv = 1 / m[k][k]
        for i in range(k + 1, n):
            f = m[i][k] * inv
            for j in range(k + 1, n):
                m[i][j] = m[i][j] - f * m[k][j]
            x[i] = x[i] - f * x[k]
    for k in range(n - 1, -1, -1):
        acc = x[k]
        for j in range(k + 1, n):
            acc = acc - m[k][j] * x[j]
        x[k] = acc / m[k][k]
    return ca.vertcat(*x)


def _solve_casadi(pv, groups, payload, n, steps, derivatives):
    """Newton unrolled in the expression; returns (w, residual) lists.

    ``steps`` Newton steps in all. ``derivatives="implicit"``: the first ``steps - 1`` give the
    value, whose derivatives are then cut (:func:`_no_derivative`), and a last Newton step with
    a non-differentiated Jacobian restores them: the value to machine precision and the exact first derivatives
    of the equilibrium (implicit function theorem, ``dw = -J^-1 dr``), without
    differentiating the iterations (about a tenth of the instructions of a tip Jacobian).
    Second derivatives then lack the equilibrium's curvature. ``"unrolled"``: every step is
    differentiated, exact to every order.
    """
    import casadi as ca

    ws = ca.SX.sym("w", n)

    def resid(w):
        st = _forward(CASADI, pv, groups, w, payload)
        return ca.vertcat(*[w[i] - st.loads[i] for i in range(n)])

    r = resid([ws[i] for i in range(n)])
    jac = ca.jacobian(r, ws)
    if derivatives not in ("implicit", "unrolled"):
        raise ParameterError(f"derivatives = {derivatives!r}; allowed: implicit, unrolled")
    implicit = derivatives == "implicit"
    if int(steps) < 1 + implicit:
        raise ParameterError(f"newton_steps = {steps!r} must be >= {1 + implicit}")
    w = -ca.substitute(r, ws, ca.SX.zeros(n))
    for _ in range(int(steps) - implicit):
        rk, jk = ca.substitute([r, jac], [ws], [w])
        w = w - _lu_solve(ca, jk, rk)
    if implicit:
        w = ca.vertcat(*[_no_derivative(ca, w[i]) for i in range(n)])
        free = [s for s in ca.symvar(jac) if not ca.depends_on(ws, s)]
        stopped = ca.substitute([jac], [ws, *free], [w, *[_no_derivative(ca, s) for s in free]])[0]
        w = w - _lu_solve(ca, stopped, ca.substitute(r, ws, w))
    res = ca.substitute(r, ws, w)
    return [w[i] for i in range(n)], [res[i] for i in range(n)]


#: numpy without the foldable's validity check, for ``unconverged="nan"`` (NaN where invalid)
_NUMPY_NAN = SimpleNamespace(**dict(vars(NUMPY), name="numpy-nan"))


def chain_equations(ops, pressures, pv, payload=None, payload_model="exact", newton_steps=NEWTON_STEPS,
                    unconverged="raise", derivatives="implicit"):
    """The chain written once (see the module docstring). Returns a dict of outputs.

    Parameters
    ----------
    ops : :data:`~softctl.backend.NUMPY` or :data:`~softctl.backend.CASADI`
    pressures : every segment's pressures (Pa), base first, scalar-likes
    pv : :meth:`ChainParams.view`
    payload : kg at the tip (None: the chain's ``payload``)
    payload_model : ``"exact"`` or ``"none"`` (the payload is ignored; the chain's own
        weight is not)
    newton_steps : Newton steps of the CasADi expression
    derivatives : CasADi only: ``"implicit"`` (exact value and first derivatives, cheap) or
        ``"unrolled"`` (differentiate every Newton step: exact second derivatives too),
        see :func:`_solve_casadi`
    unconverged : numpy only: ``"raise"`` (:class:`~softctl.errors.GeometryError` naming the
        first sample without an equilibrium or outside a foldable's validity) or ``"nan"``
        (such samples get NaN outputs, a foldable slice crushed to ``L_i <= 0`` included:
        only its ``s<i>.slice_lengths`` are kept; used to sample workspaces)

    Returns
    -------
    dict: ``tip`` [x, y, z] (m), ``rotation`` (tip frame, 3x3), ``joints`` (end of every
    segment and rigid section, m), ``loads`` (3 per segment: end-normal force N, end-frame
    moment x, y N m), ``residual`` (same layout), ``limits`` (smooth per-segment limit
    expressions, rows as :meth:`Chain.limits`; only if there are any), and per segment ``i``
    (1-based):
    ``s<i>.tip`` (m), ``s<i>.rotation`` (end frame), ``s<i>.base`` (m) and the module's
    own outputs under the same prefix (ExtenSA: bend, alpha, beta, length,
    bellows_lengths; foldable: bend, tilt, slice_tilt, bend_direction, deflection, margin,
    elongations, slice_lengths, lateral_force, backbone (m, chain frame); module: length, bend, theta,
    kappa, phi, channel_lengths).
    """
    if payload_model not in PAYLOAD_MODELS:
        raise ParameterError(f"payload_model = {payload_model!r} for a chain; allowed: "
                             f"{', '.join(PAYLOAD_MODELS)} (the equilibrium is always solved exactly)")
    payload = pv.payload if payload is None else payload
    if payload_model == "none":
        payload = 0.0
    groups = _split_pressures(pressures, pv)
    n = 3 * len(pv.segments)
    if not _has_weight(pv, payload):
        w, res = None, [0.0] * n
    elif ops.name == "numpy":
        if unconverged not in ("raise", "nan"):
            raise ParameterError(f"unconverged = {unconverged!r}; allowed: raise, nan")
        wa, ra = _solve_numpy(pv, groups, payload, n, unconverged)
        w, res = [wa[:, i] for i in range(n)], [ra[:, i] for i in range(n)]
    elif ops.name == "casadi":
        w, res = _solve_casadi(pv, groups, payload, n, newton_steps, derivatives)
    else:
        raise ParameterError(f"the chain's equilibrium is not defined for the {ops.name!r} backend")
    if ops.name == "numpy" and unconverged == "nan":
        with np.errstate(all="ignore"):
            st = _forward(_NUMPY_NAN, pv, groups, w, payload)
    else:
        st = _forward(ops, pv, groups, w, payload)
    out = {"tip": st.tip, "rotation": st.rotation, "joints": st.joints,
           "loads": st.loads if w is not None else [0.0] * n, "residual": res}
    limits = []
    for i, (seg, s) in enumerate(zip(pv.segments, st.segments)):
        pre = f"s{i + 1}."
        out[pre + "tip"] = s.end
        out[pre + "rotation"] = s.rot
        out[pre + "base"] = s.origin
        for k in seg.kind.outputs:
            out[pre + k] = s.out[k]
        if "backbone" in s.out:
            out[pre + "backbone"] = [kin.vadd(kin.matvec(s.base_rot, q), s.origin) for q in s.out["backbone"]]
        if seg.kind.name == "extensa":
            bx, by = s.out["bend"]
            limits += [s.out["length"], bx * bx + by * by]
        elif seg.kind.name == "foldable":
            limits.append(s.out["margin"])
    if limits:
        out["limits"] = limits          # rows: Chain.limits()
    if ops.name == "numpy" and unconverged == "nan":
        out = _mask_crushed(out, pv)
    return out


def _mask_crushed(out, pv):
    """``unconverged="nan"``: NaN for every sample in which the chain's weight compresses a
    foldable slice to a length ``L_i <= 0`` (outside the model's validity; the raising
    numpy path refuses it, see :func:`softctl.models.foldable.foldable_equations`). The
    ``s<i>.slice_lengths`` are kept, to say by how much."""
    keep = [f"s{i + 1}.slice_lengths" for i, s in enumerate(pv.segments) if s.kind.name == "foldable"]
    if not keep:
        return out
    with np.errstate(invalid="ignore"):
        crushed = np.any([np.asarray(x, float) <= 0 for k in keep for x in out[k]], axis=0)
    if not np.any(crushed):
        return out

    def mask(x):
        if isinstance(x, (list, tuple)):
            return [mask(y) for y in x]
        return np.where(crushed, math.nan, np.asarray(x, float))

    return {k: (v if k in keep else mask(v)) for k, v in out.items()}
