"""The batch prefetcher (halo_jax.training.prefetch): order, errors, early close."""

import threading

import pytest

from halo_jax.training.prefetch import Prefetcher, prefetched


def test_results_in_order_and_bounded():
    seen = []
    lock = threading.Lock()

    def fn(i):
        with lock:
            seen.append(i)
        return i * i

    assert list(Prefetcher(fn, range(20), depth=2)) == [i * i for i in range(20)]
    assert seen == list(range(20))


def test_an_error_in_the_thread_reaches_the_consumer():
    def fn(i):
        if i == 3:
            raise ValueError("bad item 3")
        return i

    got = []
    with pytest.raises(ValueError, match="bad item 3"):
        for x in Prefetcher(fn, range(10)):
            got.append(x)
    assert got == [0, 1, 2]


def test_stopping_early_closes_the_thread():
    calls = []
    gen = prefetched(lambda i: calls.append(i) or i, range(1000), depth=1)
    assert [next(gen) for _ in range(3)] == [0, 1, 2]
    gen.close()
    n = len(calls)
    assert n < 1000
    threading.Event().wait(0.1)
    assert len(calls) == n  # the thread stopped
