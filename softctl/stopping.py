"""Stop requests: SIGINT (Ctrl-C), SIGTERM (``kill``, systemd stop) and SIGHUP (a closed terminal or
ssh session) all stop softctl the same way, as :class:`Interrupted`.

:class:`Interrupted` is a :class:`KeyboardInterrupt`, so everything that cleans up after Ctrl-C
(the plant venting on exit, the run loop writing its final log row) cleans up after all three.

Three ways a request is handled, process-wide (signal handlers run in the main thread):

* *at once* (the default once :func:`install` ran; ``softctl`` installs it at start): the
  request raises :class:`Interrupted` wherever the main thread is;
* *at the step boundary* (inside :func:`deferred`, which the run loop uses around its steps):
  the first request is only recorded, the loop finishes the step in progress (so its log row
  is complete) and then stops; a second request raises at once (a driver call that hangs);
* *never during a vent* (inside :func:`shielded`, which the plant uses while it vents and
  closes): requests are recorded and act when the vent is over, so no signal can cut a vent
  short. :func:`vent_guard` gives the same to code that never called :func:`install` (a
  user's script around ``with SafeController(...)``): it routes the stop signals here for the
  length of the vent and hands a request that came meanwhile to the script's own handler
  once the vent is over.

Once a run has stopped on a request (:func:`mark_stopped`, which the run loop calls before it
raises), a further request is only recorded: a second Ctrl-C just after the first cannot replace
the stop on its way out (with the run's result, the vent done) by a bare :class:`Interrupted`.

Exit status of a command stopped this way: 128 + the signal number (130 for SIGINT, 143 for
SIGTERM, 129 for SIGHUP), the shell's convention.
"""
from __future__ import annotations

import signal
import threading
from contextlib import contextmanager

#: the signals that mean "stop": Ctrl-C, kill/systemd stop, a closed terminal
STOP_SIGNALS = tuple(s for s in (getattr(signal, "SIGINT", None), getattr(signal, "SIGTERM", None),
                                 getattr(signal, "SIGHUP", None)) if s is not None)


def signal_name(signum: int) -> str:
    """``"SIGINT (Ctrl-C)"``, ``"SIGTERM"``, ``"SIGHUP"``, ... for messages."""
    try:
        name = signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"
    return f"{name} (Ctrl-C)" if signum == signal.SIGINT else name


class Interrupted(KeyboardInterrupt):
    """The process was told to stop by a signal (SIGINT, SIGTERM or SIGHUP).

    Attributes
    ----------
    signum : the signal number
    exit_status : 128 + ``signum``, what the command exits with
    """

    def __init__(self, signum: int = signal.SIGINT, detail: str = ""):
        self.signum = int(signum)
        self.detail = detail
        sep = "" if detail.startswith(",") else " "
        super().__init__(f"{signal_name(self.signum)}{sep + detail if detail else ''}")

    @property
    def signame(self) -> str:
        return signal_name(self.signum)

    @property
    def exit_status(self) -> int:
        return 128 + self.signum


def signum_of(exc: BaseException) -> int:
    """The signal behind a stop: :attr:`Interrupted.signum`, SIGINT for a plain KeyboardInterrupt."""
    return int(getattr(exc, "signum", signal.SIGINT))


class _State:
    def __init__(self):
        self.deferring = 0
        self.shielding = 0
        self.pending: int | None = None
        self.installed = 0
        self.stopped = False        # a run ended on a stop request: later requests are only recorded


_STATE = _State()


def _handler(signum, frame):
    st = _STATE
    if st.shielding:
        if st.pending is None:
            st.pending = signum
        return
    if st.deferring:
        if st.pending is None:
            st.pending = signum
            return
        raise Interrupted(signum, ", a second request: interrupted at once")
    if st.stopped:
        # the run already stopped on a request and vented; its Interrupted is on its way out
        # (the command's one line, its exit status): a further request must not replace it
        if st.pending is None:
            st.pending = signum
        return
    raise Interrupted(signum)


def mark_stopped(stopped: bool = True) -> None:
    """Say that a run ended on a stop request (the run loop calls it before it raises that
    :class:`Interrupted`): until cleared (the next run loop starts, or ``mark_stopped(False)``),
    a further request in *at once* mode is only recorded, so the stop on its way out, with the
    run's result and vent, is what the command reports, not a second bare :class:`Interrupted`
    raised while it unwinds (a second Ctrl-C right after the first)."""
    _STATE.stopped = bool(stopped)


def install():
    """Route the stop signals to this module (main thread only; elsewhere a no-op).

    Returns the undo (restores the previous handlers). Nested calls are counted, so the
    run loop may call it inside ``softctl``, which already did.
    """
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    previous = {s: signal.getsignal(s) for s in STOP_SIGNALS}
    for s in STOP_SIGNALS:
        signal.signal(s, _handler)
    if not _STATE.installed:
        _STATE.stopped = False          # the outermost install: no run has stopped in it yet
    _STATE.installed += 1

    def undo():
        _STATE.installed -= 1
        for s, h in previous.items():
            signal.signal(s, h)

    return undo


def pending() -> int | None:
    """The signal of a recorded (deferred or shielded) stop request, or None."""
    return _STATE.pending


def take_pending() -> int | None:
    """The recorded stop request, now cleared."""
    s, _STATE.pending = _STATE.pending, None
    return s


@contextmanager
def deferred():
    """Within: the first stop request is recorded (see :func:`pending`), a second raises at once."""
    _STATE.deferring += 1
    try:
        yield
    finally:
        _STATE.deferring -= 1


@contextmanager
def shielded():
    """Within: no stop request raises (each is recorded). On leaving, outside :func:`deferred`,
    a recorded request raises :class:`Interrupted` (unless another exception is on its way)."""
    _STATE.shielding += 1
    ok = False
    try:
        yield
        ok = True
    finally:
        _STATE.shielding -= 1
    if ok and not _STATE.shielding and not _STATE.deferring and _STATE.pending is not None \
            and _STATE.installed:
        raise Interrupted(take_pending(), "during the vent (vented first)")


@contextmanager
def vent_guard():
    """Within: no stop signal cuts the block short, whether or not :func:`install` ran.

    Installed (the ``softctl`` command, the run loop): :func:`shielded`. Not installed, in
    the main thread (a script with Python's default Ctrl-C handler, or its own): the stop
    signals are routed here for the length of the block and restored after it; a request
    recorded meanwhile is then raised again with :func:`signal.raise_signal`, so the
    script's own handler acts on it (Python's default: ``KeyboardInterrupt``; SIGTERM's
    default: the process ends), after the vent. In another thread: nothing to guard (only
    the main thread receives signals).
    """
    if _STATE.installed or threading.current_thread() is not threading.main_thread():
        with shielded():
            yield
        return
    # a handler set outside Python (getsignal gives None) cannot be put back: left alone
    previous = {s: h for s in STOP_SIGNALS if (h := signal.getsignal(s)) is not None}
    for s in previous:
        signal.signal(s, _handler)
    _STATE.shielding += 1
    try:
        yield
    finally:
        _STATE.shielding -= 1
        signum = take_pending() if not _STATE.shielding else None
        for s, h in previous.items():
            signal.signal(s, h)
        if signum is not None:
            signal.raise_signal(signum)
