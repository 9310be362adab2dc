"""What the runner says while XLA compiles (minutes for a Brax task on a CPU), and what it
compiles while it trains.

`compile_notice(what, cache_dir)` logs "compiling ..." at once, then the elapsed time every
`every_s` seconds from a background thread, and counts JAX's persistent-cache events while it
lasts: `.cache` is then " (from the compile cache)" if every compilation was served from the cache,
" (partly from the compile cache)" if some were, else "". The first message says whether the cache
has entries at all (a directory listing); whether one matches this program JAX only knows once it
has hashed the program, which is what the event count reports afterwards.

`compile_beside(what, lower)` compiles a program that is needed later (the final evaluation's)
in a background thread while the run goes on; `beside(what, compile_)` runs any such compile.
A process must not finalize while one runs (the interpreter aborts, exit 134, and XLA's compile
cannot be interrupted): at exit Python waits for them (`atexit`), and `exit_now`, the command
line's way out while one runs, ends the process at once instead.
"""

from __future__ import annotations

import atexit
import concurrent.futures
import contextlib
import logging
import os
import sys
import threading
import time

log = logging.getLogger("experiments")

_HIT = "/jax/compilation_cache/cache_hits"
_REQUESTS = "/jax/compilation_cache/compile_requests_use_cache"
_counts = {_HIT: 0, _REQUESTS: 0}
_listening = False
_compiling: set[threading.Thread] = set()  # `beside`'s threads still compiling


def _listen() -> None:
    global _listening
    if _listening:
        return
    import jax

    def on_event(event: str, **_) -> None:
        if event in _counts:
            _counts[event] += 1

    jax.monitoring.register_event_listener(on_event)
    _listening = True


class _Notice:
    cache = ""


@contextlib.contextmanager
def compile_notice(what: str, cache_dir: str | None, every_s: float = 30.0):
    _listen()
    before = dict(_counts)
    entries = 0
    if cache_dir:
        with contextlib.suppress(OSError):
            entries = len(os.listdir(os.path.expanduser(cache_dir)))
    cache = f"; the compile cache has {entries} entries" if entries else ""
    log.info(f"{what} ...{cache}")
    start, done = time.monotonic(), threading.Event()

    def tick() -> None:
        while not done.wait(every_s):
            log.info(f"  still compiling: {time.monotonic() - start:.0f} s")

    ticker = threading.Thread(target=tick, name="compile-notice", daemon=True)
    ticker.start()
    notice = _Notice()
    try:
        yield notice
    finally:
        done.set()
        ticker.join()
        hits = _counts[_HIT] - before[_HIT]
        misses = _counts[_REQUESTS] - before[_REQUESTS] - hits
        if hits and not misses:
            notice.cache = " (from the compile cache)"
        elif hits:
            notice.cache = " (partly from the compile cache)"


def compile_beside(what: str, lower) -> concurrent.futures.Future:
    """`lower().compile()` in a background thread (`beside`)."""
    return beside(what, lambda: lower().compile())


def beside(what: str, compile_) -> concurrent.futures.Future:
    """`compile_()` in a background thread, so that programs needed later (the final
    evaluation's, a smaller batch's) compile while the run trains; the future holds its result.
    A daemon thread: a run stopped before it is needed does not wait for it."""
    future: concurrent.futures.Future = concurrent.futures.Future()

    def work() -> None:
        start = time.monotonic()
        try:
            compiled = compile_()
            log.info(f"{what}: compiled in {time.monotonic() - start:.1f} s, beside the training")
            future.set_result(compiled)
        except BaseException as e:  # re-raised where the program is needed
            future.set_exception(e)
        finally:
            _compiling.discard(thread)

    thread = threading.Thread(target=work, name=f"compile {what}", daemon=True)
    _compiling.add(thread)
    thread.start()
    return future


def compiling() -> bool:
    """Whether a `beside` compile is still running."""
    return any(t.is_alive() for t in list(_compiling))


@atexit.register
def _wait_for_compiles() -> None:
    """At exit: a process that finalizes while XLA compiles in another thread aborts."""
    for thread in list(_compiling):
        thread.join()


def exit_now(status) -> None:
    """Ends the process with `status` (as `sys.exit` takes it) at once, the output flushed:
    `os._exit`, which does not wait for the `beside` compiles that still run (a run stopped
    early, whose smaller batch or final evaluation nothing needs any more)."""
    code = 0 if status is None else status if isinstance(status, int) else 1
    if not isinstance(status, int | None):
        print(status, file=sys.stderr)
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
