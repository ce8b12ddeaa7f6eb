"""The ``softctl`` command line (typer). Entry point: :func:`softctl.cli.main.main`.

Importing this package sets ``OPENBLAS_NUM_THREADS=1`` unless the environment already
sets it (before numpy is loaded, which is when OpenBLAS reads it). The command line's
matrices are small (the MPC's condensed QP has tens of rows): OpenBLAS's worker threads
cost more than they save and take the core a real-time loop needs. Measured on a 2-core
machine with one other busy process, ``softctl track extensa --realtime --rate 1000
--backend c``: 30 % deadline misses with OpenBLAS's default threads, 5 % with one.
A Python program that drives a real-time loop should set the same before importing numpy.
"""
import os as _os

_os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
