"""Math namespaces that every model equation is written against.

A model's equations are written once, as a function of a namespace ``ops`` and of
"scalar-like" values. :data:`NUMPY` evaluates them on floats or on batches
(numpy arrays broadcast elementwise: one entry per sample); :data:`CASADI`
builds CasADi ``SX`` expressions from the very same code, so the MPC, the EKF
and the design optimiser differentiate exactly what the numeric side computes.

Vectors and matrices inside an equation are plain Python lists of scalar-likes
(a 3-vector is ``[x, y, z]``, a rotation is a list of three rows). That keeps the
equations backend-neutral and lets numpy broadcast over a batch axis.
"""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np


def _np_if_else(cond, a, b):
    return np.where(cond, a, b)


NUMPY = SimpleNamespace(
    name="numpy",
    sin=np.sin, cos=np.cos, tan=np.tan, sqrt=np.sqrt, exp=np.exp, log=np.log,
    atan2=np.arctan2, arccos=np.arccos, fabs=np.abs, tanh=np.tanh,
    fmax=np.maximum, fmin=np.minimum,
    if_else=_np_if_else,
    pi=math.pi,
)


def _casadi_ns():
    import casadi as ca

    return SimpleNamespace(
        name="casadi",
        sin=ca.sin, cos=ca.cos, tan=ca.tan, sqrt=ca.sqrt, exp=ca.exp, log=ca.log,
        atan2=ca.atan2, arccos=ca.acos, fabs=ca.fabs, tanh=ca.tanh,
        fmax=ca.fmax, fmin=ca.fmin,
        if_else=lambda c, a, b: ca.if_else(c, a, b),
        pi=math.pi,
    )


class _LazyCasadi(SimpleNamespace):
    """CasADi namespace created on first use, so ``import softctl`` stays light."""

    def __getattr__(self, item):
        ns = _casadi_ns()
        self.__dict__.update(vars(ns))
        return getattr(ns, item)


CASADI = _LazyCasadi()
