"""Exceptions raised by softctl.

Every error a user can provoke with bad input subclasses a standard exception
(:class:`ValueError` or :class:`TypeError`), so generic handlers keep working, and
carries a message that names the offending value and the limit it broke. The CLI
turns any :class:`SoftctlError` into one line on stderr and exit status 2.
"""
from __future__ import annotations


class SoftctlError(Exception):
    """Base class of every error softctl raises on purpose."""


class InputError(SoftctlError, ValueError):
    """A value given by the user is malformed: wrong shape, NaN/inf, not a number."""


class ShapeError(InputError):
    """An array has the wrong shape (for example the wrong number of pressures)."""


class LimitError(InputError):
    """A value lies outside the limit it must respect (pressure, length, bending)."""


class GeometryError(InputError):
    """Model parameters describe an arm that cannot exist or that the model does not cover."""


class ParameterError(InputError):
    """Unknown parameter name or parameter value of the wrong kind."""


class UnknownNameError(InputError):
    """A model, driver, trajectory or other named item does not exist."""


class FileFormatError(InputError):
    """A file (CSV, TOML) is malformed; the message names line and column where it can."""


class UnreachableError(InputError):
    """A target lies outside what the arm can reach."""


class NumericalError(InputError):
    """The given values drive a model out of its numerical range: its result is not finite."""


class HardwareError(SoftctlError, RuntimeError):
    """Communication with a pressure controller or sensor failed."""


class VentError(HardwareError):
    """Venting failed after retries: the device may still be pressurised."""


class SafetyError(SoftctlError, RuntimeError):
    """The safety layer refused a command or tripped (watchdog, invalid command)."""
