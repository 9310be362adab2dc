"""What the runner says while XLA compiles (minutes for a Brax task on a CPU).

`compile_notice(what, cache_dir)` logs "compiling ..." at once, then the elapsed time every
`every_s` seconds from a background thread, and counts JAX's persistent-cache events while it
lasts: `.cache` is then " (from the compile cache)" if every compilation was served from the cache,
" (partly from the compile cache)" if some were, else "". The first message says whether the cache
has entries at all (a directory listing); whether one matches this program JAX only knows once it
has hashed the program, which is what the event count reports afterwards.
"""

from __future__ import annotations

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
