"""Credit flow control on real zenoh sessions (services/runtime/flow_control.py).

A source's :class:`Credits` and consumers' :class:`ProgressReporter` s on a loopback
router: the source blocks exactly when it would run more than the window ahead of
the slowest gating consumer; a consumer whose session goes leaves the credit set at
once; a newcomer gates once its progress reaches the window; a consumer that holds
the stream back past the stall limit leaves; a done consumer never holds.
"""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import pytest

from messages import keys
from services.runtime.flow_control import Credits, ProgressReporter
from services.runtime.service import ServiceRuntime
from services.runtime.zenoh_config import zenoh_config

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bus_helpers import free_port, wait_until  # noqa: E402

RUN = "credit-run"
W = 10
NS = 1_000_000_000


@pytest.fixture
def bus():
    ep = f"tcp/127.0.0.1:{free_port()}"
    with ServiceRuntime("router", config=zenoh_config("router", listen=[ep]), handle_signals=False):
        yield ep


def runtime(ep: str, service: str) -> ServiceRuntime:
    return ServiceRuntime(service, config=zenoh_config("client", connect=[ep]), run_id=RUN, handle_signals=False)


def report(*reporters: ProgressReporter) -> None:
    """Each reporter's first report, once the source's progress subscriber has reached its session (a report put
    before that is lost; the services' heartbeat sends again, these tests send once)."""
    for r in reporters:
        assert r.pub.wait_for_subscribers(10.0)
        r.send()


class Source:
    """A source publishing epoch k (t = k s) in a thread, on credit: ``published`` is how far it got.

    ``sample_every``: also a sample completed by every this many-th epoch (0, n, 2 n, ...)."""

    def __init__(self, credits: Credits, sample_every: int | None = None):
        self.credits, self.published, self.sample_every = credits, -1, sample_every
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        k = 0
        while not self.stop.is_set() and k < 10_000:
            self.credits.before_epoch(k * NS)
            self.published = k
            if self.sample_every and k % self.sample_every == 0:
                self.credits.sample_published(k * NS)
            k += 1
            time.sleep(0.001)


def test_the_source_runs_at_most_the_window_ahead_and_a_consumer_that_goes_leaves_at_once(bus):
    with runtime(bus, "simulator") as src, runtime(bus, "matcher-a") as a, runtime(bus, "matcher-b") as b:
        credits = Credits(src, RUN, window=W, stall_s=30.0)
        ra, rb = ProgressReporter(a, RUN, every_epochs=1), ProgressReporter(b, RUN, every_epochs=1)
        report(ra, rb)
        assert credits.join(["matcher-a", "matcher-b"], timeout_s=5.0) == []
        source = Source(credits)
        source.thread.start()
        # nobody handles anything: the source stops at the window (epochs 0 .. W-1 published, W waits)
        assert wait_until(lambda: source.published == W - 1, 5.0)
        time.sleep(0.3)
        assert source.published == W - 1
        # a handles up to epoch 25, b up to epoch 4: b is the slowest, the source may go to 4 + W
        ra.handled(26, 25 * NS)
        rb.handled(5, 4 * NS)
        assert wait_until(lambda: source.published == 4 + W, 5.0), source.published
        time.sleep(0.3)
        assert source.published == 4 + W
        # b's session goes (a crash): it leaves the credit set at once, and a alone holds the source at 25 + W
        b.close()
        assert wait_until(lambda: source.published == 25 + W, 5.0), source.published
        time.sleep(0.3)
        assert source.published == 25 + W
        stats = credits.summary()
        source.stop.set()
        ra.finish()  # a done consumer never holds: the source ends
        source.thread.join(5.0)
        assert not source.thread.is_alive()
    print(f"\ncredits: {stats}")
    assert stats["credit_leaves"] == 1 and stats["credit_waits"] >= 3 and stats["credit_stalls"] == 0


def test_a_newcomer_gates_once_its_progress_reaches_the_window(bus):
    with runtime(bus, "simulator") as src, runtime(bus, "matcher-a") as a:
        credits = Credits(src, RUN, window=W, stall_s=30.0)
        ra = ProgressReporter(a, RUN, every_epochs=1)
        report(ra)
        credits.join(["matcher-a"], timeout_s=5.0)
        source = Source(credits)
        source.thread.start()
        ra.handled(51, 50 * NS)
        assert wait_until(lambda: source.published == 50 + W, 5.0)
        with runtime(bus, "matcher-late") as late:  # a restarted matcher: far behind, it must not hold the stream
            rl = ProgressReporter(late, RUN, every_epochs=1)
            assert rl.pub.wait_for_subscribers(10.0)
            rl.handled(3, 2 * NS)
            rl.send()
            ra.handled(101, 100 * NS)
            assert wait_until(lambda: source.published == 100 + W, 5.0), source.published
            # now it handles what it gets, the oldest epoch of the source's window (101 .. 110): it gates from here on
            rl.handled(100, 101 * NS)
            assert wait_until(lambda: ("matcher-late", late.instance) in credits.gating, 5.0)
            ra.handled(201, 200 * NS)
            assert wait_until(lambda: source.published == 101 + W, 5.0)
            time.sleep(0.3)
            assert source.published == 101 + W  # held by the newcomer, not run away from it
            rl.finish()
            assert wait_until(lambda: source.published == 200 + W, 5.0)
        source.stop.set()
        ra.finish()
        source.thread.join(5.0)
        assert credits.summary()["credit_joins"] == 1


def test_a_sample_consumer_with_every_sample_published_never_holds_the_stream(bus):
    # a sample every 3 W epochs (a matching interval longer than the window): a matcher that has handled the last
    # sample published does not hold the source; a consumer of raw epochs still does, at most an interval later
    with runtime(bus, "simulator") as src, runtime(bus, "matcher-a") as a, runtime(bus, "recorder") as r:
        credits = Credits(src, RUN, window=W, stall_s=30.0)
        ra, rr = ProgressReporter(a, RUN, every_epochs=1), ProgressReporter(r, RUN, every_epochs=1)
        report(ra, rr)
        credits.join(["matcher-a", "recorder"], timeout_s=5.0)
        rr.handled(5 * W + 1, 5 * W * NS)  # the recorder has handled epochs 0 .. 5 W
        source = Source(credits, sample_every=3 * W)
        source.thread.start()
        assert wait_until(lambda: source.published == W - 1, 5.0)  # the matcher has not handled sample 0 yet
        time.sleep(0.3)
        assert source.published == W - 1

        def keep_up():  # the matcher handles each sample as it comes
            n = 0
            while not source.stop.is_set():
                if credits.last_sample_end is not None and credits.last_sample_end > ra.t_ns:
                    n += 1
                    ra.handled(n * 100, credits.last_sample_end)
                time.sleep(0.005)

        threading.Thread(target=keep_up, daemon=True).start()
        # the recorder holds the source once it is a window behind and a sample past it was published (epoch 6 W)
        assert wait_until(lambda: source.published == 6 * W, 5.0), source.published
        time.sleep(0.3)
        assert source.published == 6 * W
        source.stop.set()
        ra.finish(), rr.finish()
        source.thread.join(5.0)


def test_a_consumer_that_holds_the_stream_past_the_stall_limit_leaves(bus):
    with runtime(bus, "simulator") as src, runtime(bus, "recorder") as rec:
        credits = Credits(src, RUN, window=W, stall_s=0.5)
        rr = ProgressReporter(rec, RUN, every_epochs=1)
        report(rr)
        credits.join(["recorder"], timeout_s=5.0)
        source = Source(credits)
        t0 = time.monotonic()
        source.thread.start()
        assert wait_until(lambda: source.published > 3 * W, 5.0)  # it waited ~0.5 s, then went on without it
        waited = time.monotonic() - t0
        source.stop.set()
        source.thread.join(5.0)
        stats = credits.summary()
    print(f"\nstalled consumer left after {waited:.2f} s: {stats}")
    assert stats["credit_stalls"] == 1 and 0.5 <= waited < 3.0


def test_progress_keys_carry_the_service_name(bus):
    with runtime(bus, "matcher-x") as x, runtime(bus, "watcher") as w:
        got = []
        w.subscribe(keys.progress_all(RUN), lambda data, key: got.append(key), raw=True)
        time.sleep(0.2)
        report(ProgressReporter(x, RUN))
        assert wait_until(lambda: got, 5.0)
        assert got == [keys.progress(RUN, "matcher-x", x.instance)]
