"""The source's matching samples as a matcher's input: bus ``sample`` messages to the library's samples.

The run's source forms every matching sample with the sampler of the offline runner
(``gravnav.sampling.MatchingSampler``, ALGORITHM.md §1, §5) and publishes it on
``gravnav/<run>/sample`` with the belief INS error model's matrices (since wire contract
v3), so a built-in matcher consumes the samples instead of forming them again from
every raw epoch: :func:`library_sample` gives back, bit for bit, the
``MatchingSample`` the offline runner feeds the same matcher.

:class:`SampleFeed` puts a matcher's stream of samples on the run's grid:

* a matcher that joined mid-run (restarted without a checkpoint) starts at the
  first sample it sees, with the run's ``k`` as its offset (``k_offset``): that
  sample is handed over as a first sample (library ``k = 0``: no displacement,
  identity transition, zero increment), so the matcher re-initializes around the
  INS solution there;
* a sample whose ``k`` jumps past the next one (samples lost on the bus: a link
  cut, a restart from a checkpoint) is *bridged* from the last sample handled,
  ``p`` and ``t`` the tags' INS positions and times::

      delta_s = p_k - p_prev,  dt = t_k - t_prev,  speed = |delta_s| / dt,
      (Phi, Q, Q_step) = the belief propagator started at P_full(prev), advanced by dt at
                         the heading of delta_s (atan2(east, north); 0 when it is ~0),

  the filter keeps its state and is carried across the gap by the INS, as the
  sampler carries it across a gap of raw epochs; ``gaps``, ``samples_skipped``
  and ``epochs_missing`` (the raw epochs of the lost samples' intervals) count it.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from gravnav.conventions import ns_to_s
from messages.types import Sample

#: Below this INS displacement [m] the heading of a bridged gap is not defined (held at 0).
STILL_M = 1e-6


def library_sample(msg: Sample, k: int, *, full_state: bool = True):
    """The library's :class:`~gravnav.sampling.MatchingSample` of a bus sample, with library index ``k``.

    ``full_state=False`` leaves out the whole INS error state's matrices (``Phi_ins``, ``Q_ins``,
    ``P_ins_full``: 3.5 KB a sample), which scoring and the bound do not use."""
    from gravnav.sampling import MatchingSample

    sample = MatchingSample(
        k=int(k), t=ns_to_s(msg.t_ns), p_ins=np.array(msg.ins_position, dtype=float),
        delta_s=np.array(msg.ins_displacement, dtype=float), P_ins=np.array(msg.ins_covariance, dtype=float),
        Q_step=np.array(msg.ins_increment_covariance, dtype=float), z=float(msg.anomaly_mgal),
        speed=float(msg.speed_m_s), dt=float(msg.dt_s), Phi_ins=np.array(msg.ins_transition, dtype=float),
        Q_ins=np.array(msg.ins_process_noise, dtype=float), P_ins_full=np.array(msg.ins_error_covariance, dtype=float),
        n_z=int(msg.n_readings))
    return sample if full_state else dataclasses.replace(sample, Phi_ins=None, Q_ins=None, P_ins_full=None)


def first_sample(sample, match_interval_s: float):
    """``sample`` as the first of a matcher's stream: no displacement, identity transition, zero increments."""
    n = sample.Phi_ins.shape[0]
    return dataclasses.replace(sample, k=0, delta_s=np.zeros(2), Q_step=np.zeros((2, 2)), dt=float(match_interval_s),
                               Phi_ins=np.eye(n), Q_ins=np.zeros((n, n)))


def bridged_sample(prev, sample, belief):
    """``sample`` with its motion and INS error model taken from ``prev``'s tag (samples in between were lost)."""
    from gravnav.world.ins import InsCovariancePropagator

    delta_s = np.asarray(sample.p_ins, dtype=float) - np.asarray(prev.p_ins, dtype=float)
    dt = float(sample.t) - float(prev.t)
    heading = float(np.arctan2(delta_s[0], delta_s[1])) if np.hypot(*delta_s) > STILL_M else 0.0
    propagator = InsCovariancePropagator(belief, prev.P_ins_full)
    propagator.advance(heading, dt)
    Phi, Q = propagator.interval_transition()
    return dataclasses.replace(sample, delta_s=delta_s, dt=dt, speed=float(np.hypot(*delta_s) / dt), Phi_ins=Phi,
                               Q_ins=Q, Q_step=propagator.increment_covariance())


class SampleFeed:
    """A matcher's samples from the bus: the run's ``k`` offset of a late joiner, lost samples bridged.

    Parameters
    ----------
    belief : gravnav.world.ins.InsErrorModel
        The run's belief INS model (the sampler's), to carry the filter across lost samples.
    match_interval_s : float
        Matching interval [s].
    epoch_period_s : float
        Period of the raw epochs [s] (``1 / sample_rate_hz``), for ``epochs_missing``.

    Attributes
    ----------
    k_offset : int or None
        The run's ``k`` of this matcher's first sample; None before it.
    gaps, samples_skipped, epochs_missing : int
        Jumps of ``k`` bridged, samples lost in them, and the raw epochs of their intervals.
    stale : int
        Samples refused because they are not after the last one handled (duplicates, reordered).
    """

    def __init__(self, belief, match_interval_s: float, epoch_period_s: float):
        self.belief, self.match_interval_s = belief, float(match_interval_s)
        self.epochs_per_sample = max(int(round(self.match_interval_s / float(epoch_period_s))), 1)
        self.k_offset: int | None = None
        self.prev = None  # the last library sample handed over
        self.gaps = self.samples_skipped = self.epochs_missing = self.stale = 0

    def push(self, msg: Sample):
        """The library sample to step the matcher with for bus sample ``msg``, or None (not after the last one)."""
        if self.k_offset is None:
            self.k_offset = int(msg.k)
        k = int(msg.k) - self.k_offset
        if k < 0 or (self.prev is not None and k <= self.prev.k):
            self.stale += 1
            return None
        sample = library_sample(msg, k)
        if k == 0 and msg.k != 0:
            sample = first_sample(sample, self.match_interval_s)  # joined mid-run: start around the INS here
        elif self.prev is not None and k > self.prev.k + 1:
            lost = k - self.prev.k - 1
            self.gaps += 1
            self.samples_skipped += lost
            self.epochs_missing += lost * self.epochs_per_sample
            sample = bridged_sample(self.prev, sample, self.belief)
        self.prev = sample
        return sample
