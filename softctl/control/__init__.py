"""Control: static inverse, prediction model, MPC (RTI with OSQP, NMPC with IPOPT), trajectories.

Imports are lazy, so ``import softctl.control`` does not load CasADi or OSQP:

* :class:`StaticInverse` (:mod:`.inverse`): target tip or pose -> min-norm pressures;
* :class:`MPCSettings`, :class:`RTIController`, :class:`IpoptController`, :func:`make_controller`
  (:mod:`.mpc`);
* :class:`Trajectory`, :func:`builtin`, :func:`from_csv` (:mod:`.trajectory`);
* :func:`run_tracking`, :class:`OpenLoopInverse` (:mod:`.tracking`), :func:`check_trajectory`
  (:mod:`.workspace_check`).
"""
from __future__ import annotations

import importlib

_NAMES = {
    "StaticInverse": "inverse", "InverseResult": "inverse",
    "MPCSettings": "mpc", "RTIController": "mpc", "IpoptController": "mpc", "make_controller": "mpc",
    "PredictionModel": "prediction", "discretise_lag": "prediction",
    "Trajectory": "trajectory", "builtin": "trajectory", "from_csv": "trajectory",
    "run_tracking": "tracking", "OpenLoopInverse": "tracking", "TrackingResult": "tracking",
    "check_trajectory": "workspace_check", "WorkspaceReport": "workspace_check",
}

__all__ = sorted(_NAMES)


def __getattr__(name):
    try:
        mod = _NAMES[name]
    except KeyError:
        raise AttributeError(f"module 'softctl.control' has no attribute {name!r}") from None
    return getattr(importlib.import_module(f".{mod}", __name__), name)
