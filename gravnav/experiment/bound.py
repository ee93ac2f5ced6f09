"""The accuracy limit of one seeded world: PCRLBs along the true track (ALGORITHM.md §7).

The full-state bound uses the simulator's own INS error model (the world, not a
matcher's belief), the reference-map gradient at the true positions, the map error
as a Gauss-Markov state along track, and the white noise of a matching sample:
the raw gravimeter noise averaged over the ``match_interval`` (``sigma_g /
sqrt(n_avg)``), since that is what a matching sample carries. The white bound
(map error as white noise) and the 2-D random-walk bound are reported beside it,
labelled.
"""

from __future__ import annotations

import numpy as np

from gravnav.pcrlb import (
    along_track_distance,
    ins_interval_transitions,
    interval_headings,
    pcrlb_full_state,
    pcrlb_random_walk_2d,
    pcrlb_white,
)
from gravnav.sampling import MatchingSample
from gravnav.world.ins import InsErrorModel


def accuracy_bounds(world, samples: list[MatchingSample], *, score_from: int, per_sample: bool = False) -> dict:
    """PCRLB figures of ``world`` over the matching samples from ``score_from`` on.

    Returns
    -------
    dict
        ``pcrlb_rmse_m`` (full state), ``pcrlb_white_rmse_m``, ``pcrlb_rw_rmse_m`` [m],
        ``gradient_rms_mgal_per_km`` along the true track; with ``per_sample`` also
        ``pcrlb_per_sample_m`` (sqrt of the trace at every sample).
    """
    from gravnav.scenario.world import latitude_of

    cfg = world.config
    traj = world.trajectory
    t = np.array([s.t for s in samples])
    idx = np.searchsorted(traj.t, t - 1e-9)
    p_true = traj.p[idx]
    grad = world.reference.gradient(p_true)
    model = InsErrorModel(cfg.ins, latitude_of(world.reference))
    trans = ins_interval_transitions(model, interval_headings(traj.heading, idx), traj.dt)
    n_avg = max(1, int(round(cfg.sampling.match_interval_s * cfg.sampling.sample_rate_hz)))
    sigma_v = cfg.gravimeter.noise_mgal / np.sqrt(n_avg)
    sigma_map = cfg.world.map_error_sigma_mgal
    dist = along_track_distance(traj.p)[idx]
    full = pcrlb_full_state(
        trans, grad, dist, sigma_map_mgal=max(sigma_map, 1e-6), map_corr_m=cfg.world.map_error_correlation_m,
        sigma_v_mgal=sigma_v, match_start=score_from,
    )
    white = pcrlb_white(trans, grad, sigma_map_mgal=sigma_map, sigma_v_mgal=sigma_v, bias_sigma_mgal=None,
                        P0=None, match_start=score_from)
    q = np.array([s.Q_step for s in samples])
    rw = pcrlb_random_walk_2d(grad, q, samples[0].P_ins + 1e-6 * np.eye(2), float(np.hypot(sigma_v, sigma_map)),
                              match_start=score_from)
    g_track = world.reference.gradient(traj.p)
    out = {
        "pcrlb_rmse_m": full.pcrlb_rmse_m,
        "pcrlb_white_rmse_m": white.pcrlb_rmse_m,
        "pcrlb_rw_rmse_m": rw.pcrlb_rmse_m,
        "gradient_rms_mgal_per_km": float(np.sqrt(np.nanmean(np.sum(g_track**2, axis=-1))) * 1000.0),
    }
    if per_sample:
        out["pcrlb_per_sample_m"] = full.rmse_bound_m
    return out
