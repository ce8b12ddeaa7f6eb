"""Export of the control step as a self-contained C library (``softctl export c``).

:func:`export_c` writes, for one model, horizon and knot list, a C tree with the whole
RTI step of :class:`~softctl.control.mpc.RTIController` (dense QP path: DAQP, vendored)
and, for models with a payload (a single ExtenSA arm, a chain), the payload EKF step of
:class:`~softctl.estimation.ekf.PayloadEKF`, plus a Makefile, a 1 kHz loop example and a
step benchmark (:mod:`.c_tree`). :mod:`.build` compiles a tree into a shared library in
softctl's compiled-code cache and loads it with ctypes;
``RTIController(..., backend="c")`` uses it (:mod:`softctl.control.mpc.c_backend`).
"""
from __future__ import annotations

from pathlib import Path

from ..errors import ParameterError
from .c_tree import PRECISIONS, CTree, write_tree

__all__ = ["CTree", "PRECISIONS", "export_c", "write_tree"]


def export_c(model, out, settings=None, ekf=True, ekf_config=None, description: str = "",
             **overrides) -> CTree:
    """Write the C library of the MPC (and EKF) for ``model`` into directory ``out``.

    Parameters
    ----------
    model : arm model
    out : output directory (created)
    settings : :class:`~softctl.control.mpc.MPCSettings` (default: the defaults), with
        ``overrides`` applied (e.g. ``horizon=20, knots=[0, 1, 2, 4, 7, 12, 19], dt=0.001``)
    ekf : include the payload EKF step (models with a payload only; ignored otherwise): the
        lean path of the :class:`~softctl.estimation.ekf.PayloadEKF` built with ``ekf_config``,
        its measurement model the Python EKF's own CasADi functions. The single module
        (:attr:`PayloadEKF.pose_layout` ``"single"``: one length encoder, one IMU) keeps the
        scalar ``softctl_ekf_meas``; every other layout (a chain's per-segment encoders and
        IMUs, a tip tracker, ``param_states``) gets the general one, arrays indexed as the
        generated ``softctl_ekf.h`` lists by sensor key (e.g. ``s2.length``), parameter
        states in ``softctl_ekf_estimate.params``
    ekf_config : :class:`~softctl.estimation.ekf.EKFConfig` (default: ``dt``, ``tau`` and
        ``dead_time`` of the MPC settings; the sensors the EKF measures, e.g.
        ``sensors=("pressures", "length", "imu", "tip")``, ``param_states=("s2.mass",)``)
    description : one line for the tree's README

    Returns
    -------
    :class:`~softctl.export.c_tree.CTree`
    """
    from dataclasses import replace

    from ..control.mpc import MPCSettings, RTIController

    s = settings if settings is not None else MPCSettings()
    if overrides:
        s = replace(s, **overrides)
    if s.deadline_s is not None:
        raise ParameterError("deadline_s is not part of the C step (it has no clock; its worst case is "
                             "bounded by max_iter): leave it None for the export")
    est = None
    if ekf and getattr(model, "supports_payload", False):
        from ..estimation.ekf import EKFConfig, PayloadEKF

        if not isinstance(s.tau, (int, float)):
            raise ParameterError("the exported EKF takes one time constant tau for every channel")
        cfg = ekf_config if ekf_config is not None else EKFConfig(dt=s.dt, tau=float(s.tau),
                                                                  dead_time=s.dead_time)
        est = PayloadEKF(model, cfg, compile=False)
    ctl = RTIController(model, replace(s, qp_solver="daqp", compile=False))
    return write_tree(ctl, Path(out), ekf=est, description=description)
