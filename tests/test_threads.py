"""The thread budget: what one task may keep busy, its share under a batch backend, inline work at 1."""

from __future__ import annotations

import threading

import pytest

from agbr_rerun import threads


def test_budget_environment_and_share(monkeypatch):
    monkeypatch.delenv(threads.ENV_VAR, raising=False)
    assert threads.count() == max(1, min(threads.MAX_THREADS, threads.cores()))
    monkeypatch.setenv(threads.ENV_VAR, "1")
    assert threads.count() == 1
    monkeypatch.setenv(threads.ENV_VAR, "99")
    assert threads.count() == threads.MAX_THREADS
    monkeypatch.setenv(threads.ENV_VAR, "zero")  # not a number: ignored
    assert threads.count() == max(1, min(threads.MAX_THREADS, threads.cores()))
    with threads.budget(3):
        assert threads.count() == 3
        with threads.budget(1):
            assert threads.count() == 1
        assert threads.count() == 3
    assert threads.share(1) == threads.cores()
    assert threads.share(10 * threads.cores()) == 1
    env = threads.worker_environ(threads.cores())
    assert env == {threads.ENV_VAR: "1", "POLARS_MAX_THREADS": "1"}


def test_budget_of_one_runs_inline():
    with threads.budget(1):
        done = threads.submit(threading.get_ident)
        assert done.done() and done.result() == threading.get_ident()
        failed = threads.submit(int, "x")
        assert failed.done() and isinstance(failed.exception(), ValueError)
        assert threads.map_ordered(lambda _: threading.get_ident(), range(3)) == [threading.get_ident()] * 3


def test_map_ordered_keeps_order_and_raises_the_first_failure_in_order():
    def work(i: int) -> int:
        if i in (5, 3):
            raise ValueError(f"item {i}")
        return i * i

    with threads.budget(2):
        assert threads.map_ordered(lambda i: i * i, range(9)) == [i * i for i in range(9)]
        with pytest.raises(ValueError, match="item 3"):
            threads.map_ordered(work, range(9))
        on = set(threads.map_ordered(lambda _: threading.get_ident(), range(4)))
        assert threading.get_ident() not in on  # the pool's threads did the work


def test_local_pool_gives_every_process_its_share(monkeypatch):
    """The spawned worker (its environment) and this process (while it runs its tasks) both count their
    share of the cores, not all of them."""
    from agbr_rerun.batch import LocalPool

    monkeypatch.delenv(threads.ENV_VAR, raising=False)
    with LocalPool(2) as pool:
        counts = [r for _, r in pool.map_unordered(threads.count, [()] * 6)]
    assert counts == [threads.share(2)] * 6
    assert threads.count() == max(1, min(threads.MAX_THREADS, threads.cores()))  # restored after the batch


def test_background_runs_beside_the_caller_whatever_the_budget():
    """Even at budget 1 (where `submit` runs inline) the work runs on another thread; its value or error
    comes back through the Future."""
    started, release = threading.Event(), threading.Event()

    def wait_for_caller():
        started.set()
        return release.wait(10)

    with threads.budget(1):
        fut = threads.background(wait_for_caller)
        assert started.wait(10) and not fut.done()  # the caller goes on while it runs
        release.set()
        assert fut.result(10) is True

        def fail():
            raise ValueError("no")

        with pytest.raises(ValueError, match="no"):
            threads.background(fail).result(10)
