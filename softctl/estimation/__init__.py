"""State and payload estimation for the bellows arm.

=====================================  ==================================================
name                                   what it is
=====================================  ==================================================
:class:`~.ekf.PayloadEKF`              EKF over bellows pressures + payload (+ rest-length
                                       drift), on filterpy's ``ExtendedKalmanFilter``
:class:`~.ekf.EKFConfig`               sensors, noise, process model of the EKF
:mod:`~.functional`                    the pure functional twin ``predict``/``update``
:func:`~.observability.payload_observability`
                                       smallest payload the length encoder can see
:func:`~.compensation.loaded_static_inverse`
                                       model-inverse pressures for a pose under a payload
=====================================  ==================================================

The submodules are imported on first use (filterpy and CasADi are not needed to
``import softctl``).
"""
from __future__ import annotations

import importlib

_EXPORTS = {
    "PayloadEKF": "ekf", "EKFConfig": "ekf", "SENSORS": "ekf",
    "predict": "functional", "update": "functional",
    "payload_observability": "observability", "PayloadObservability": "observability",
    "loaded_static_inverse": "compensation",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        mod = importlib.import_module(f"{__name__}.{_EXPORTS[name]}")
        return getattr(mod, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
