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
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import logging
import os
import threading
import time

log = logging.getLogger("experiments")

_HIT = "/jax/compilation_cache/cache_hits"
_REQUESTS = "/jax/compilation_cache/compile_requests_use_cache"
_counts = {_HIT: 0, _REQUESTS: 0}
_listening = False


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
        except BaseException as e:  # re-raised where the program is needed
            future.set_exception(e)
            return
        log.info(f"{what}: compiled in {time.monotonic() - start:.1f} s, beside the training")
        future.set_result(compiled)

    threading.Thread(target=work, name=f"compile {what}", daemon=True).start()
    return future
