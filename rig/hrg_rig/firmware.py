"""The firmware supervisor: how every command of hrg-hil that starts a user's firmware starts, watches and
stops it (``hrg-run loop --firmware``, ``conformance``, ``replay``, ``latency``, the pytest fixture's
``rig.start_firmware``).

* Before anything starts, ``--firmware CMD`` is split into words and its program checked: a missing or
  non-executable one is one ``error:`` line, exit code 2 (:func:`firmware_command`).
* The firmware is started with python-can's bus options appended, its stdout and stderr going to
  ``firmware.log`` in the run's folder (:class:`Firmware`).
* While the run lasts it is polled every :data:`POLL_S`.  A firmware ends on ``HRG_STATUS`` DONE or SAFE a
  moment before the emulator does; so when it exits, the emulator gets :data:`EXIT_GRACE_S` to end by itself
  (:data:`DONE_GRACE_S` after an exit with code 0: the emulator may be writing its results).  If it has not,
  the firmware's exit ended the run: the emulator is stopped, and the command ends as a fault (exit code 3)
  named by :meth:`Firmware.failure`, with the log's last lines (:func:`explain`).  A firmware that exits
  in its head start (:data:`START_S`) never sees the emulator started.
* When the run is over, a firmware still running gets :data:`DONE_GRACE_S` to end by itself, then SIGTERM
  and, :data:`KILL_GRACE_S` later, SIGKILL; an exit after the rig's own signal is not a failure.
* Every result file carries :meth:`Firmware.status`: the command, its exit code or signal, whether the rig
  stopped it, the log's path.
"""

from __future__ import annotations

import argparse
import os
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from hrg_node import signals
from hrg_node.cli import EXIT_FAULT, OutputError, write_json

LOG_NAME = "firmware.log"
POLL_S = 0.05          # how often the processes are looked at
START_S = 1.0          # a firmware started before the emulator gets this long first (and fails at once if it exits)
EXIT_GRACE_S = 2.0     # after a firmware's failing exit, the emulator is stopped this much later (a firmware
                       # that exits on SAFE: the emulator is writing its results, on a loaded host for a while)
DONE_GRACE_S = 5.0     # a firmware's exit 0 mid-run / the emulator's end: the other process ends by itself within this
KILL_GRACE_S = 5.0     # SIGTERM, then SIGKILL this much later
TAIL_LINES = 5


class FirmwareFailed(Exception):
    """The firmware ended the run: it exited (or never started, or never answered) before the run was over.

    ``str`` is one line; :attr:`status` and :attr:`tail` are the firmware's as they are when read (after the
    rig has stopped it).

    :param message: the line
    :param firmware: the firmware
    """

    def __init__(self, message: str, firmware: "Firmware"):
        super().__init__(message)
        self.firmware = firmware

    @property
    def status(self) -> dict[str, Any]:
        """The firmware's :meth:`Firmware.status`, read now."""
        return self.firmware.status()

    @property
    def tail(self) -> list[str]:
        """The last lines of the firmware's output (:meth:`Firmware.tail`), read now."""
        return self.firmware.tail()


def add_firmware_argument(p: argparse.ArgumentParser, without: str) -> None:
    """Add ``--firmware CMD``: the command that starts the firmware, the bus options appended.

    :param p: the subcommand's parser
    :param without: what happens without it, for the help
    """
    p.add_argument("--firmware", metavar="CMD", help="command that starts the firmware; the bus options "
                   "(python-can's -i/-c/--bus-kwargs) are appended, its output goes to firmware.log in the run's "
                   f"folder. {without}")


def firmware_command(args: argparse.Namespace) -> list[str] | None:
    """``--firmware`` split into words, its program checked.

    :param args: the parsed arguments
    :returns: the words (:func:`split_command`), or None without ``--firmware``
    :raises OutputError: one error line (exit code 2), for an empty command, a missing or non-executable program
    """
    if args.firmware is None:
        return None
    return split_command(args.firmware, "--firmware")


def split_command(cmd: str | list[str], what: str) -> list[str]:
    """A firmware command as words, its program found and executable.

    :param cmd: the command, a shell-quoted string or words
    :param what: the option or key that gave it, for the message
    :returns: the words
    :raises OutputError: one line, for bad quoting, an empty command, a missing, non-executable or folder program
    """
    try:
        words = shlex.split(cmd) if isinstance(cmd, str) else [str(w) for w in cmd]
    except ValueError as exc:
        raise OutputError(f"{what} {cmd!r}: {exc}") from None
    if not words:
        raise OutputError(f"{what}: empty command")
    program = words[0]
    if os.sep in program:
        path = Path(program)
        if not path.exists():
            raise OutputError(f"{what} {program}: no such file")
        if path.is_dir() or not os.access(path, os.X_OK):
            raise OutputError(f"{what} {program}: not an executable file (chmod +x, or name its interpreter first)")
    elif shutil.which(program) is None:
        raise OutputError(f"{what} {program}: no such program on PATH")
    return words


class Firmware:
    """One firmware process: started with the bus options appended, its output to a log.

    :param cmd: the firmware's command, as words
    :param bus_args: the bus options appended to it
    :param log: where its stdout and stderr go
    """

    def __init__(self, cmd: list[str], bus_args: list[str], log: Path):
        self.cmd, self.bus_args, self.log = list(cmd), list(bus_args), Path(log)
        self.proc: subprocess.Popen | None = None
        self.stopped_by_rig = False
        self.start_error: str | None = None
        self.ended_run = False   # its exit ended the run: the emulator still ran (and was stopped), or never started

    def start(self) -> None:
        """Start it, its output to the log.

        :raises FirmwareFailed: with its reason, for a program that cannot be started
        """
        self.log.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log, "wb") as out:
            try:
                # it dies with the rig (kill -9 of hrg-run leaves no firmware behind), any program it is
                self.proc = subprocess.Popen([*self.cmd, *self.bus_args], stdin=subprocess.DEVNULL, stdout=out,
                                             stderr=subprocess.STDOUT, preexec_fn=signals.term_with_parent)
            except OSError as exc:
                self.start_error = f"{self.cmd[0]}: {exc.strerror or exc}"
                raise FirmwareFailed(self.failure(), self) from None

    def poll(self) -> int | None:
        """Its exit code.

        :returns: the code (negative: the signal), or None while it runs or before it started
        """
        return None if self.proc is None else self.proc.poll()

    def stop(self) -> None:
        """End it if it still runs: :data:`DONE_GRACE_S` to end by itself, SIGTERM, SIGKILL."""
        if self.proc is None:
            return
        deadline = time.monotonic() + DONE_GRACE_S
        while self.proc.poll() is None and time.monotonic() < deadline:
            time.sleep(POLL_S)
        self.terminate()

    def terminate(self) -> None:
        """SIGTERM now, SIGKILL :data:`KILL_GRACE_S` later (an exit after either is not a failure)."""
        if self.proc is None or self.proc.poll() is not None:
            return
        self.stopped_by_rig = True
        self.proc.terminate()
        try:
            self.proc.wait(timeout=KILL_GRACE_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()

    def status(self) -> dict[str, Any]:
        """The firmware's part of every result: command, exit code or signal, who stopped it, the log.

        :returns: ``command``, ``pid``, ``exit_code``, ``signal``, ``running``, ``stopped_by_rig``, ``start_error``,
            ``failure`` and ``log``
        """
        code = self.poll()
        return {"command": [*self.cmd, *self.bus_args], "pid": self.proc.pid if self.proc else None,
                "exit_code": code if code is not None and code >= 0 else None,
                "signal": signal.Signals(-code).name if code is not None and code < 0 else None,
                "running": self.proc is not None and code is None, "stopped_by_rig": self.stopped_by_rig,
                "start_error": self.start_error, "failure": self.failure(), "log": str(self.log)}

    def describe_exit(self) -> str:
        """Its exit, in words.

        :returns: "is running", "was killed by SIGNAME" or "exited with code N"
        """
        code = self.poll()
        if code is None:
            return "is running"
        return f"was killed by {signal.Signals(-code).name}" if code < 0 else f"exited with code {code}"

    def failure(self) -> str | None:
        """Why the firmware failed the run, one line.

        It could not be started, or its exit ended the run (:attr:`ended_run`: the emulator had to be stopped, or
        was never started).  A firmware that exits because the run ended (``HRG_STATUS`` DONE, or SAFE: the
        emulator's own error says why) has its exit in :meth:`status`, and is no failure of its own.

        :returns: the line, or None if it did not fail the run
        """
        if self.start_error:
            return f"the firmware ({shlex.join(self.cmd)}) could not be started: {self.start_error}"
        if not self.ended_run or self.stopped_by_rig:
            return None
        return f"the firmware ({shlex.join(self.cmd)}) {self.describe_exit()} before the run ended ({self.log})"

    def tail(self, n: int = TAIL_LINES) -> list[str]:
        """The last lines of its output.

        :param n: how many non-empty lines
        :returns: the lines, of the log's last 16 kB ([] where it cannot be read)
        """
        try:
            text = self.log.read_bytes()[-16384:].decode(errors="replace")
        except OSError:
            return []
        return [ln for ln in text.splitlines() if ln.strip()][-n:]

    def failed(self) -> FirmwareFailed:
        """The exception for its failure.

        :returns: :class:`FirmwareFailed` with :meth:`failure`'s line (or its exit)
        """
        return FirmwareFailed(self.failure() or f"the firmware {self.describe_exit()}", self)


def explain(prog: str, exc: FirmwareFailed) -> str:
    """The error of a run the firmware ended: one ``prog: error:`` line, then the log's last lines.

    :param prog: the program, for the line
    :param exc: the failure
    :returns: the text to print
    """
    lines = [f"{prog}: error: {exc}"]
    if exc.tail:
        lines.append(f"  last lines of {exc.status.get('log')}:")
        lines += [f"  | {ln}" for ln in exc.tail]
    return "\n".join(lines)


def report_failure(prog: str, exc: FirmwareFailed, path: Path, report: dict[str, Any]) -> int:
    """Report a command the firmware ended: its report written, :func:`explain` printed.

    :param prog: the program
    :param exc: the failure
    :param path: the command's JSON report
    :param report: what the report holds so far; ``firmware_status``, ``error`` and ``passed`` False are added
    :returns: the exit code 3 (a fault at run time)
    """
    write_json(path, {**report, "firmware_status": exc.status, "error": str(exc), "passed": False})
    print(explain(prog, exc), file=sys.stderr)
    return EXIT_FAULT


def watch(emulator_cmd: list[str], firmware: Firmware | None, lead_s: float, stop: threading.Event,
          emulator_stderr=None, keep_fds: tuple[int, ...] = ()) -> int:
    """Run the emulator beside the firmware until the emulator ends (:func:`follow`).

    A firmware that exits in its lead never sees the emulator started (:class:`FirmwareFailed` at once).  An
    interrupt here sets ``stop``.  At the end the firmware is stopped (:meth:`Firmware.stop`; at once after an
    interrupt).  The emulator holds ``keep_fds`` and, as every node the rig starts, dies with it
    (:mod:`hrg_node.signals`).

    :param emulator_cmd: the emulator's command
    :param firmware: the firmware, or None: one already on the bus, not started here
    :param lead_s: > 0: the firmware starts that long before the emulator, < 0: that long after it, 0: at once
    :param stop: set to end both (and set here by an interrupt)
    :param emulator_stderr: where the emulator's stderr goes (default: inherited)
    :param keep_fds: file descriptors the emulator keeps (the ``--out`` lock)
    :returns: the emulator's exit code (-1 if an interrupt came before it started)
    :raises FirmwareFailed: if the firmware exits in its lead or cannot be started
    """
    emu: subprocess.Popen | None = None
    try:
        if firmware is not None and lead_s >= 0:
            firmware.start()
            _wait_alive(firmware, lead_s, stop)
        with signals.blocked():   # a node, as hrg-run starts its nodes (hrg_node.signals): it dies with the rig
            emu = subprocess.Popen(emulator_cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                   stderr=emulator_stderr, env=signals.child_env(), pass_fds=keep_fds)
        if firmware is not None and lead_s < 0:
            deadline = time.monotonic() - lead_s
            while emu.poll() is None and time.monotonic() < deadline and not stop.is_set():
                time.sleep(POLL_S)
            firmware.start()
        return follow(emu, firmware, stop)
    except KeyboardInterrupt as exc:  # SIGINT, or SIGTERM/SIGHUP (raise_on_signals)
        stop.reason = str(exc) or "SIGINT"
        stop.set()
        return -1
    finally:
        if emu is not None and emu.poll() is None:
            emu.kill()
            emu.wait()
        if firmware is not None:
            if stop.is_set():
                firmware.terminate()
            else:
                firmware.stop()


def follow(emu: subprocess.Popen, firmware: Firmware | None, stop: threading.Event,
           timeout: float | None = None) -> int:
    """Watch the running emulator and the firmware until the emulator ends.

    A firmware exit before then stops the emulator (SIGTERM: it writes its results, marked interrupted),
    :data:`EXIT_GRACE_S` after a failing exit, :data:`DONE_GRACE_S` after exit 0, and marks the firmware's
    exit as mid-run (:meth:`Firmware.failure`).  ``stop`` set, or an interrupt here (which sets it), ends
    both: SIGTERM, SIGKILL :data:`KILL_GRACE_S` later.

    :param emu: the emulator's process
    :param firmware: the firmware, or None
    :param stop: set to end both
    :param timeout: the longest wait [s] (None: no limit)
    :returns: the emulator's exit code
    :raises subprocess.TimeoutExpired: after ``timeout`` (both still running)
    """
    t0 = time.monotonic()
    ended_at: float | None = None   # when the firmware exited while the emulator ran
    stopping_at: float | None = None
    while emu.poll() is None:
        try:
            now = time.monotonic()
            if timeout is not None and now - t0 > timeout:
                raise subprocess.TimeoutExpired(emu.args, timeout)
            if stop.is_set() and stopping_at is None:
                stopping_at = now
                emu.terminate()
                if firmware is not None:
                    threading.Thread(target=firmware.terminate, daemon=True).start()
            elif stopping_at is not None and now - stopping_at > KILL_GRACE_S:
                emu.kill()
            code = firmware.poll() if firmware is not None else None
            if code is not None and ended_at is None:
                ended_at = now
            if ended_at is not None and stopping_at is None and \
                    now - ended_at > (EXIT_GRACE_S if code != 0 else DONE_GRACE_S):
                firmware.ended_run = True
                stopping_at = now
                emu.terminate()
            time.sleep(POLL_S)
        except KeyboardInterrupt as exc:
            stop.reason = str(exc) or "SIGINT"
            stop.set()
    return emu.returncode


def _wait_alive(firmware: Firmware, seconds: float, stop: threading.Event) -> None:
    """Wait ``seconds`` while the firmware runs; its exit in that time is :class:`FirmwareFailed`."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and not stop.is_set():
        if firmware.poll() is not None:
            firmware.ended_run = True
            raise firmware.failed()
        time.sleep(POLL_S)
