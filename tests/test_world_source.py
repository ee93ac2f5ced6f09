"""The source's stream formed ahead of its publication (services/runtime/world_source.py)."""

from __future__ import annotations

import pytest

from services.runtime.world_source import Ahead


def test_ahead_yields_every_item_in_order_across_chunks():
    assert list(Ahead(iter(range(2503)), chunk=100)) == list(range(2503))
    assert list(Ahead(iter([]))) == []


def test_ahead_raises_the_producers_error_after_what_it_produced():
    def broken():
        yield from range(5)
        raise ValueError("world went away")

    got = []
    with pytest.raises(ValueError, match="world went away"):
        for item in Ahead(broken(), chunk=2):
            got.append(item)
    assert got == [0, 1, 2, 3, 4]


def test_ahead_says_when_every_item_is_formed_and_a_stop_ends_the_wait():
    import threading

    gate = threading.Event()

    def slow():
        yield 1
        gate.wait(5.0)
        yield 2

    stream = Ahead(slow(), chunk=1)
    stop = threading.Event()
    stop.set()
    assert not stream.wait_formed(stop, poll_s=0.01)  # not formed yet, and told to stop: gives up
    assert not stream.formed.is_set()
    gate.set()
    assert stream.wait_formed(threading.Event(), poll_s=0.01)
    assert list(stream) == [1, 2]  # waiting consumed nothing


def test_ahead_is_formed_after_a_failure_too():
    import threading

    def broken():
        yield 1
        raise ValueError("gone")

    stream = Ahead(broken())
    assert stream.wait_formed(threading.Event(), poll_s=0.01)
    with pytest.raises(ValueError, match="gone"):
        list(stream)
