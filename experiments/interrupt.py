"""Ctrl-C and SIGTERM during training: the first stops after the generation in flight, the second
stops at once.

Python runs a signal handler only when the main thread executes bytecode, and the main thread
spends a generation waiting inside XLA: a handler alone would answer after the generation (on a
CPU, minutes). So the handler is a no-op and the work happens in a watcher thread that reads the
signal numbers CPython writes to `signal.set_wakeup_fd` at the moment they arrive:

  first signal   says how long the generation in flight is expected to take (from the measured
                 generation times) and asks the loop to stop, checkpoint and exit (128 + signal);
  second signal  says which checkpoint is the last complete one and ends the process with
                 `os._exit(EXIT_ABORTED)` at once. Orbax writes a checkpoint under a temporary
                 name and renames it when complete, so what was complete stays complete; the run
                 directory's lock goes with the process.

The same signal again within `DUPLICATE_S` of the first is the same request, not a second one:
`timeout` sends its signal to the command and then to the command's whole process group (and
some job schedulers signal every process of a job), so one stop arrives twice within
microseconds. A second Ctrl-C meant as one comes later than that, or is simply pressed again.
"""

from __future__ import annotations

import logging
import math
import os
import signal
import socket
import statistics
import sys
import threading
import time
from collections.abc import Callable

log = logging.getLogger("experiments")

EXIT_ABORTED = 5  # a second signal: stopped at once, the generation in flight is lost
DUPLICATE_S = 0.25  # the first signal repeated within this many seconds is the same request


def fmt_duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}h{m:02d}m" if h else (f"{m}m{s:02d}s" if m else f"{s}s")


class GenerationClock:
    """Wall time of each jitted call, split into calls before and after learning starts."""

    def __init__(self):
        self.started: float | None = None  # the call in flight
        self.learning_now = False
        self.times: dict[bool, list[float]] = {False: [], True: []}

    def start(self, learning: bool) -> None:
        self.started, self.learning_now = time.monotonic(), learning

    def stop(self) -> None:
        if self.started is not None:
            self.times[self.learning_now].append(time.monotonic() - self.started)
        self.started = None

    def expected(self, learning: bool) -> float | None:
        """Median of the last calls of that kind (the other kind's if none yet), or None."""
        recent = self.times[learning][-5:] or self.times[not learning][-5:]
        return statistics.median(recent) if recent else None

    def in_flight(self) -> str:
        """'the generation in flight ...' with its expected duration and what is left of it."""
        if self.started is None:
            return "between generations"
        elapsed = time.monotonic() - self.started
        expected = self.expected(self.learning_now)
        if expected is None:
            return (
                f"the first generation has run {fmt_duration(elapsed)}; its length is not "
                "measured yet"
            )
        left = expected - elapsed
        if not self.times[self.learning_now]:
            basis = "measured before learning started: learning generations take longer"
        else:
            basis = "the median of the last ones"
        more = f"about {fmt_duration(left)} more" if left > 0 else "it should end any moment"
        return (
            f"the generation in flight started {fmt_duration(elapsed)} ago and generations take "
            f"{fmt_duration(expected)} ({basis}): {more}"
        )


def _drain(reader: socket.socket) -> bytes:
    """What else the socket holds right now, without waiting."""
    reader.setblocking(False)
    data = b""
    try:
        while more := reader.recv(64):
            data += more
    except BlockingIOError:
        pass
    finally:
        reader.setblocking(True)
    return data


class StopRequest:
    """Signal handling for the training loop (see the module's docstring).

    `signum` is set by the first signal; `describe_checkpoint()` names the last complete one.
    Outside the main thread (no signal handlers there), it does nothing.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, clock: GenerationClock, describe_checkpoint: Callable[[], str]):
        self.clock, self.describe_checkpoint = clock, describe_checkpoint
        self.signum: int | None = None
        self._previous: dict[int, object] = {}
        self._wakeup = None
        self._thread: threading.Thread | None = None
        self._closing = False
        self._first_at = 0.0  # time.monotonic() of the first signal

    def __enter__(self):
        if threading.current_thread() is not threading.main_thread():
            return self
        for signum in self.SIGNALS:
            if signal.getsignal(signum) is signal.SIG_IGN:
                continue  # e.g. SIGINT of a background job or under nohup: stay deaf to it
            self._previous[signum] = signal.signal(signum, lambda *_: None)
        if not self._previous:
            return self
        reader, writer = socket.socketpair()
        writer.setblocking(False)
        self._old_fd = signal.set_wakeup_fd(writer.fileno(), warn_on_full_buffer=False)
        self._wakeup = (reader, writer)
        self._thread = threading.Thread(target=self._watch, name="stop-request", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        if self._wakeup is not None:
            signal.set_wakeup_fd(self._old_fd)
            self._closing = True
            reader, writer = self._wakeup
            writer.send(b"\0")  # wakes the watcher, which sees `_closing`
            self._thread.join(timeout=5)
            reader.close()
            writer.close()
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        return False

    def _watch(self) -> None:
        reader = self._wakeup[0]
        while True:
            data = reader.recv(64)
            received = time.monotonic()  # before any logging: the duplicate window starts here
            data += _drain(reader)  # a duplicate sent microseconds later is usually there now
            if self._closing or not data:
                return
            for signum in data:
                if signum in self._previous:
                    self._handle(signum, received)

    def _handle(self, signum: int, received: float) -> None:
        name = signal.Signals(signum).name
        if self.signum is None:
            self.signum, self._first_at = signum, received
            log.warning(
                f"{name}: stopping after the generation in flight and saving a checkpoint; "
                f"{self.clock.in_flight()}. Send {name} again to stop at once without saving "
                "the generation in flight"
            )
            return
        if signum == self.signum and received - self._first_at < DUPLICATE_S:
            log.info(f"{name} again at once: the same request (sent to the process and to its "
                     "process group, as `timeout` does); still stopping after the generation in "
                     f"flight. Send {name} again to stop at once")
            return
        message = (
            f"{name} again: stopping at once (exit status {EXIT_ABORTED}); the generation in "
            f"flight is lost, {self.describe_checkpoint()}"
        )
        log.warning(message)
        for handler in logging.getLogger().handlers:  # run.log included
            handler.flush()
        sys.stderr.flush()
        os._exit(EXIT_ABORTED)
