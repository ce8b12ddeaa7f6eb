"""softctl: model-based control and design of soft pneumatic arms.

Importing the package is light: CasADi, matplotlib and the hardware drivers are
imported only when a function that needs them is called.
"""
from .errors import (SoftctlError, InputError, ShapeError, LimitError, GeometryError,
                     ParameterError, UnknownNameError, FileFormatError, UnreachableError,
                     HardwareError, SafetyError)

__version__ = "0.1.0"

__all__ = ["SoftctlError", "InputError", "ShapeError", "LimitError", "GeometryError",
           "ParameterError", "UnknownNameError", "FileFormatError", "UnreachableError",
           "HardwareError", "SafetyError", "__version__"]
