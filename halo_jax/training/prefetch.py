"""A background host thread that prepares the next batches while the device trains on this one."""

from __future__ import annotations

import queue
import threading
from typing import Callable

__all__ = ["Prefetcher", "prefetched"]


class Prefetcher:
    """Maps `fn` over `items` on a host thread into a bounded queue (order preserved).

    Iterate it to get the results; an exception raised by `fn` is re-raised in the consumer;
    `close()` stops the thread (call it when the consumer stops early).
    """

    _END = object()

    def __init__(self, fn: Callable, items, depth: int = 2):
        self._q: queue.Queue = queue.Queue(maxsize=max(1, depth))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(fn, list(items)), daemon=True)
        self._thread.start()

    def _run(self, fn, items):
        try:
            for it in items:
                if self._stop.is_set():
                    return
                self._q.put(fn(it))
        except BaseException as err:  # surfaced in the consumer
            self._q.put(err)
            return
        self._q.put(self._END)

    def __iter__(self):
        while True:
            item = self._q.get()
            if item is self._END:
                return
            if isinstance(item, BaseException):
                raise item
            yield item

    def close(self):
        self._stop.set()
        while self._thread.is_alive():
            try:
                self._q.get_nowait()
            except queue.Empty:
                self._thread.join(timeout=0.05)


def prefetched(fn: Callable, items, depth: int = 2):
    """Generator over `Prefetcher(fn, items, depth)` that closes it however the loop ends."""
    pf = Prefetcher(fn, items, depth)
    try:
        yield from pf
    finally:
        pf.close()
