"""Helpers of the CLI tests (not collected: no test_ prefix)."""
from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

from softctl.cli.main import main


def run(capsys, *args):
    """``softctl ARGS`` in-process: ``(exit status, stdout, stderr)``."""
    with pytest.raises(SystemExit) as ei:
        main(list(args))
    out = capsys.readouterr()
    return ei.value.code, out.out, out.err


def opts(options: dict) -> list[str]:
    """``{"a": 1}`` -> ``["--opt", "a=1"]``."""
    return sum((["--opt", f"{k}={v}"] for k, v in options.items()), [])


def pip(*args):
    """pip of the test environment, in a subprocess."""
    return subprocess.run([sys.executable, "-m", "pip", *args], capture_output=True, text=True, timeout=300)


def softctl(*args, timeout: float = 300):
    """``softctl ARGS`` in a subprocess (sees freshly installed plug-ins)."""
    return subprocess.run([sys.executable, "-m", "softctl.cli.main", *args], capture_output=True, text=True,
                          timeout=timeout)


def interrupt_when(proc, ready, sig=signal.SIGINT, wait: float = 60, timeout: float = 60):
    """Send ``sig`` to the running ``proc`` once ``ready()`` is true (within ``wait`` s, the
    process still running: else an AssertionError with its output); ``(stdout, stderr)`` once it
    has ended. A process still running when this returns or fails is killed."""
    try:
        deadline = time.monotonic() + wait
        while not ready():
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.02)
        proc.send_signal(sig)
        return proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
