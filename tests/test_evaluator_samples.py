"""The bus evaluator takes the source's matching samples (bit for bit the offline ones) and forms them itself only
when some are missing."""

import logging

import numpy as np
import pytest

from gravnav.conventions import s_to_ns
from gravnav.scenario.config import load_scenario
from gravnav.scenario.world import build_world
from messages.codec import decode, encode
from messages.sequence import Stamper
from messages.types import Control, Sample
from services.evaluator import Evaluation
from services.runtime.world_source import sample_fields


class _Publisher:
    def put(self, msg) -> None:
        pass


class _Runtime:
    """What an Evaluation needs of its runtime, without a bus."""

    service, instance = "evaluator", "evaluator-test"

    def __init__(self):
        self.stamper = Stamper(run_id="run", publisher=self.instance)

    def publisher(self, key, **kwargs):
        return _Publisher()


@pytest.fixture(scope="module")
def world():
    return build_world(load_scenario("paper-sim", {"trajectory": {"duration_h": 1.0}}), 5)


def _evaluation(world) -> Evaluation:
    info = type("Info", (), {"publisher": "source-1"})()
    return Evaluation(_Runtime(), "run", info, ["ins"], build_world(world.config, world.seed, sensors=False),
                      logging.getLogger("test"))


def _bus_samples(world) -> list[Sample]:
    """The world's samples as the source publishes them (encoded and decoded: what arrives)."""
    stamper = Stamper(run_id="run", publisher="source-1")
    out = []
    for s in world.matching_samples():
        out.append(decode(encode(stamper.make(Sample, **sample_fields(s, s_to_ns(s.t))))))
    return out


def _end_of_stream(n_samples: int) -> Control:
    return Stamper(run_id="run", publisher="source-1").make(Control, command="end_of_stream",
                                                            detail={"sample": n_samples - 1})


def test_the_source_samples_are_the_offline_ones_bit_for_bit(world):
    ev, offline = _evaluation(world), world.matching_samples()
    msgs = _bus_samples(world)
    for m in msgs + msgs[:3]:  # a sample that comes twice counts once
        ev.on_sample(m)
    ev.book.eos = _end_of_stream(len(msgs))
    got = ev.run_samples()
    assert len(got) == len(offline) == len(msgs)
    for a, b in zip(got, offline):
        assert a.k == b.k and a.t == b.t and a.z == b.z and a.n_z == b.n_z and a.dt == b.dt and a.speed == b.speed
        for name in ("p_ins", "delta_s", "P_ins", "Q_step"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        # the whole INS error state's matrices (3.5 KB a sample) are not kept: scoring and the bound use none
        assert a.Phi_ins is None and a.Q_ins is None and a.P_ins_full is None
    assert ev.world.ins is None  # the sensors were never simulated


def test_a_missing_sample_makes_it_form_them_from_the_whole_world(world, caplog):
    ev, offline = _evaluation(world), world.matching_samples()
    msgs = _bus_samples(world)
    for m in msgs[:10] + msgs[11:]:
        ev.on_sample(m)
    ev.book.eos = _end_of_stream(len(msgs))
    with caplog.at_level(logging.WARNING):
        got = ev.run_samples()
    assert "samples_formed_here" in caplog.text
    assert [s.k for s in got] == [s.k for s in offline] and ev.world.ins is not None
    np.testing.assert_array_equal(np.array([s.p_ins for s in got]), np.array([s.p_ins for s in offline]))


def test_the_fix_book_keeps_the_truth_at_the_samples_not_at_every_epoch():
    """The evaluator's truth grows with the samples: every epoch of the last TRUTH_KEPT_SAMPLES samples, and
    the truth at every sample's and fix's time, whatever order the truth and the samples come in."""
    import numpy as np

    from messages.types import Fix
    from services.evaluator import TRUTH_KEPT_SAMPLES, FixBook

    book = FixBook()
    ns = 1_000_000_000
    n_samples, per = 200, 60
    tags = []
    for k in range(n_samples):
        epochs = [(k * per + i) * ns for i in range(1, per + 1)]
        tag, end = epochs[per // 2], epochs[-1]
        tags.append(tag)
        if k % 2:  # the sample may come before the truth of its epochs (two subscriber threads)
            book.add_sample_time(tag, end)
        for t in epochs:
            book.add_truth(t, np.array([t / ns, 0.0]))
        if not k % 2:
            book.add_sample_time(tag, end)
    assert all(t in book.truth for t in tags)  # every sample's truth, old or new
    assert len(book.truth) <= n_samples + (TRUTH_KEPT_SAMPLES + 1) * per  # not the 12 000 epochs
    oldest_kept = (n_samples - TRUTH_KEPT_SAMPLES) * per * ns
    assert all(t in book.truth for t in range(oldest_kept + ns, n_samples * per * ns, ns))
    # a fix at an epoch that is no sample's time keeps its truth; a late epoch of old samples is not stored
    fix = Fix(run_id="r", publisher="matcher-x-1", seq=0, stamp_ns=0, matcher="x", k=3, t_ns=5 * ns,
              position=np.zeros(2), covariance=None, matched=True, compute_ms=0.1, diagnostics={})
    book.add_fix(fix)
    book.add_truth(5 * ns, np.array([5.0, 0.0]))
    book.add_truth(7 * ns, np.array([7.0, 0.0]))
    assert 5 * ns in book.truth and 7 * ns not in book.truth
    assert book.score(fix)[0] == 5.0
