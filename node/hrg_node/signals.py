"""SIGINT, SIGTERM and SIGHUP in every program of the rig: each interrupts the program the same way, once.

:func:`install` (first thing in ``main``): the first of the three raises :class:`Interrupted` (a
``KeyboardInterrupt`` carrying the signal's name) in the main thread, or, inside :func:`deferred`, is only
recorded (:func:`reason`) for code that polls for it (``hrg-run`` supervising its nodes, a node writing its
results).  Later signals are ignored (and, once the exit code is decided, held: :func:`exiting`): the
clean-up the first one started is bounded and runs to its end.
A signal the program inherited as ignored (``nohup``) stays ignored.  The program exits 130 (``guarded``
in :mod:`hrg_node.cli`).

Why :func:`blocked`: the kernel may hand a process-directed signal to any thread that does not block it,
and one taken by another thread (the BLAS threads numpy starts when it is imported) does not wake the main
thread from ``select``: a node waiting for its peer would notice the signal only when that wait ends (up to
``run.silence_timeout_s``).  ``hrg-run`` starts its nodes inside :func:`blocked`, so they start with the
three blocked (a mask survives exec), every thread their imports start inherits that, and :func:`install`
unblocks them in the main thread only; a signal that came meanwhile is delivered then.

:func:`die_with_parent`: a node started by ``hrg-run`` gets SIGTERM from the kernel when ``hrg-run`` dies
(``kill -9``), ``PR_SET_PDEATHSIG``: it writes its results marked interrupted and exits.

This module imports nothing heavy: ``hrg-run`` installs the handlers before it loads the rest.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import threading
from typing import Iterator

EXIT_INTERRUPTED = 130  # the exit code of a program a signal interrupted
SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
PARENT_ENV = "HRG_RUN_PID"  # set by hrg-run for its nodes: the pid whose death is theirs
_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


class Interrupted(KeyboardInterrupt):
    """SIGINT, SIGTERM or SIGHUP (its name: ``str(exc)``), raised where the main thread is."""


class _State:
    reason: str | None = None  # the name of the first signal received
    raising = True             # False inside deferred(): a signal is only recorded


_state = _State()


def install(raising: bool = True) -> None:
    """Install the handlers of :data:`SIGNALS` (those not inherited as ignored), nothing received yet.

    The three are unblocked in the calling (main) thread, so that one held since exec is delivered now.

    :param raising: a signal raises at once (True), or is only recorded as in :func:`deferred` until
        :func:`raising` (False)
    """
    for sig in SIGNALS:
        if signal.getsignal(sig) is not signal.SIG_IGN:
            signal.signal(sig, _handler)
    _state.reason, _state.raising = None, raising
    signal.pthread_sigmask(signal.SIG_UNBLOCK, SIGNALS)


def _handler(signum: int, frame) -> None:
    if _state.reason is not None:
        return
    _state.reason = signal.Signals(signum).name
    if _state.raising:
        raise Interrupted(_state.reason)


def exiting() -> None:
    """The exit code of an interrupted program is decided: later signals are held (blocked) until the
    process is gone.  (Python's exit restores their default action: a second signal, hrg-run's SIGTERM after
    the terminal's SIGINT, would kill a node in its last milliseconds, exit code -15.)"""
    if _state.reason is not None:
        signal.pthread_sigmask(signal.SIG_BLOCK, SIGNALS)


def reason() -> str | None:
    """The name of the signal that interrupted the program.

    :returns: e.g. "SIGTERM", or None if none came
    """
    return _state.reason


def _on_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """A section in which a signal is only recorded (:func:`reason`), for code that polls for it or must
    finish (results written).  Off the main thread (where handlers do not run) it changes nothing."""
    if not _on_main_thread():
        yield
        return
    before, _state.raising = _state.raising, False
    try:
        yield
    finally:
        _state.raising = before


@contextlib.contextmanager
def raising() -> Iterator[None]:
    """Within :func:`deferred`, a section a signal interrupts (a loop that polls nothing); one recorded
    before it raises at once."""
    before, _state.raising = _state.raising, True
    try:
        if _state.reason is not None:
            raise Interrupted(_state.reason)
        yield
    finally:
        _state.raising = before


@contextlib.contextmanager
def blocked() -> Iterator[None]:
    """:data:`SIGNALS` blocked in the calling thread: a process started here starts with them blocked."""
    old = signal.pthread_sigmask(signal.SIG_BLOCK, SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def child_env() -> dict[str, str]:
    """The environment of a node started by this process: it dies with it (:func:`die_with_parent`).

    :returns: this process's environment with :data:`PARENT_ENV` set
    """
    return {**os.environ, PARENT_ENV: str(os.getpid())}


def die_with_parent() -> None:
    """When started by ``hrg-run`` (:data:`PARENT_ENV`): SIGTERM when it dies (``PR_SET_PDEATHSIG``), at
    once if it died already.  The variable is removed, so nothing this process starts inherits it."""
    parent = os.environ.pop(PARENT_ENV, None)
    if parent is None:
        return
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
    if str(os.getppid()) != parent:  # it died before the prctl: the signal it would have sent
        os.kill(os.getpid(), signal.SIGTERM)


def term_with_parent() -> None:
    """``preexec_fn`` of a program the rig starts that is not one of its nodes (a user's firmware): SIGTERM
    when the rig dies (``PR_SET_PDEATHSIG`` is kept across exec), whatever the program does with it."""
    ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
