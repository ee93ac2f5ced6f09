"""PNG figures of a scenario and of a run folder (matplotlib, Agg backend, imported lazily: the ``plot`` extra).

``plot_run(out_dir, results)`` writes, for every scenario ``NAME`` of a results dict
(``gravnav.experiment.results``) whose tracks are in ``out_dir/tracks/``, the figures
that apply (see :data:`FIGURE_KINDS`):

``tracks-NAME.png``
    The gravity anomaly map (finest scale of the matcher's reference map) with the
    true track, the INS track and every matcher's track (the paper's Figures 2 and 6).
``error-NAME.png``
    Horizontal error versus matching sample of every matcher with the full-state
    PCRLB (Figures 3 and 7); over several seeds the per-sample RMS over the seeds,
    which is the quantity the bound bounds.
``suitability-NAME.png``
    The suitability map of the finest scale with the true track and the region the
    matcher searched: the union of the discs of radius ``search_radius_m`` (the
    radius the matcher itself reported in its fix diagnostics, stored in the tracks
    as ``<label>.search_radius_m``) around the INS position of every matching sample.
    The radius drawn is PC-MAPF-GM's ``R_k = R_INS (1 + mu_R (1 - A_bar))`` when that
    matcher ran, else the first of pf+suit+ms, pf+suit, pf, tercom, iccp (TERCOM and
    ICCP: their ``kappa sqrt(lambda_max(P_INS))`` window, clipped); beside it, every
    recorded radius and the true INS error versus matching sample (the truth lies in
    the searched disc while the INS error is below the radius).
``ablation-NAME.png``
    RMSE and success rate of pf, pf+suit, pf+suit+ms and pc-mapf-gm with 95%
    confidence intervals, beside the paper's Table 4 (ablation runs only).
``montecarlo-NAME.png``
    Per-seed RMSE of every matcher (box and points), with the paper's figure and the
    PCRLB (runs with more than one seed).

Every figure tolerates a matcher track shorter than the truth or holding NaN (a fix
lost on the bus), a single seed, and a reference map that cannot be rebuilt (the
map figures then draw the tracks on a blank background).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

_log = logging.getLogger(__name__)

#: Figure kinds of a run folder, in report order; file ``<kind>-<scenario>.png``.
FIGURE_KINDS = ("tracks", "error", "suitability", "ablation", "montecarlo")
#: Labels of the paper's ablation (Table 4), in the order modules are added.
ABLATION_LABELS = ("pf", "pf+suit", "pf+suit+ms", "pc-mapf-gm")
#: Whose search radius the suitability figure draws, first found.
RADIUS_PREFERENCE = ("pc-mapf-gm", "pf+suit+ms", "pf+suit", "pf", "tercom", "iccp")
#: Resolution of the saved figures [dots per inch].
DPI = 110
#: Grid points across the longer side of the view when rasterizing the search band.
_BAND_GRID = 320

_PALETTE = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink", "tab:olive",
            "tab:cyan", "tab:gray", "gold", "navy", "darkgreen", "maroon", "teal", "indigo", "sienna")
_INS_COLOUR = "tab:red"


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def figure_path(out_dir: Path, kind: str, scenario: str) -> Path:
    """Where :func:`plot_run` writes figure ``kind`` of ``scenario``."""
    return Path(out_dir) / f"{kind}-{scenario}.png"


# ------------------------------------------------------------------ inputs
def load_tracks(out_dir: Path, scenario: str, seeds) -> dict[int, dict[str, np.ndarray]]:
    """The stored tracks ``tracks/<scenario>-seed<k>.npz`` of every seed that has them, by seed."""
    out = {}
    for seed in seeds:
        f = Path(out_dir) / "tracks" / f"{scenario}-seed{seed}.npz"
        if f.is_file():
            with np.load(f) as d:
                out[int(seed)] = {k: d[k] for k in d.files}
    return out


def scenario_maps(results: dict, scenario: str):
    """The reference :class:`~gravnav.maps.pyramid.MultiScaleMap` of a scenario, rebuilt from its stored config.

    Returns None when the config cannot be read or the map not be built (e.g. its
    grid file is not on this machine). Cached per process by
    :func:`gravnav.scenario.world.reference_maps`.
    """
    from gravnav.configio import from_dict
    from gravnav.scenario.config import ScenarioConfig
    from gravnav.scenario.world import reference_maps

    try:
        cfg = from_dict(ScenarioConfig, results["scenarios"][scenario]["config"])
        return reference_maps(cfg.map)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        _log.warning("no reference map for the figures of %s: %s", scenario, exc)
        return None


def matcher_colours(labels) -> dict[str, str]:
    """A fixed colour per matcher label (INS-only red, the others from a palette in order)."""
    colours, i = {}, 0
    for label in labels:
        if label == "ins":
            colours[label] = _INS_COLOUR
        else:
            colours[label] = _PALETTE[i % len(_PALETTE)]
            i += 1
    return colours


def horizontal_error(track: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """``|track - truth|`` per matching sample [m] over the shorter of the two (NaN stays NaN)."""
    n = min(len(track), len(truth))
    return np.hypot(*(np.asarray(track[:n], float) - np.asarray(truth[:n], float)).T)


def _padded(arrays: list[np.ndarray]) -> np.ndarray:
    """Stack 1-D arrays of unequal length, padding with NaN, shape (n, max len)."""
    n = max((len(a) for a in arrays), default=0)
    out = np.full((len(arrays), n), np.nan)
    for i, a in enumerate(arrays):
        out[i, : len(a)] = a
    return out


def _nan_rms(stack: np.ndarray) -> np.ndarray:
    """RMS over axis 0 ignoring NaN (NaN where every entry is NaN)."""
    finite = np.isfinite(stack)
    n = finite.sum(axis=0)
    ss = np.where(finite, stack, 0.0) ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, np.sqrt(ss.sum(axis=0) / np.maximum(n, 1)), np.nan)


def _seed_mean(tracks: dict[int, dict], seeds, key: str) -> np.ndarray | None:
    """The per-sample mean over the seeds of the track ``key`` (a bound), or None where no seed has it."""
    per_seed = [tracks[s][key] for s in seeds if key in tracks[s]]
    if not per_seed:
        return None
    return np.nanmean(_padded(per_seed), axis=0) if len(per_seed) > 1 else np.asarray(per_seed[0], float)


def _is_ins(label: str, row: dict) -> bool:
    return row.get("matcher", label) == "ins"


def _save(fig, path: Path) -> Path:
    plt = _plt()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


# ------------------------------------------------------------------ map panels
def _imshow(ax, m, cmap, label, orientation="vertical", **kw):
    """Show a node-registered grid in km (pixel centres on the nodes) with its colour bar."""
    x0, x1, y0, y1 = m.extent
    hx, hy = 0.5 * m.dx, 0.5 * m.dy
    im = ax.imshow(m.values, origin="lower", extent=((x0 - hx) / 1e3, (x1 + hx) / 1e3, (y0 - hy) / 1e3, (y1 + hy) / 1e3),
                   cmap=cmap, interpolation="bilinear", **kw)
    ax.set_xlabel("east [km]")
    ax.set_ylabel("north [km]")
    ax.figure.colorbar(im, ax=ax, label=label, shrink=0.8, orientation=orientation, pad=0.02)
    return im


def _colour_range_in_view(im, m, lo, hi) -> None:
    """Stretch the colours of ``im`` (grid ``m``) to the 1..99 percentiles of the nodes in the box ``lo``..``hi`` [m]."""
    x = m.x0 + m.dx * np.arange(m.shape[1])
    y = m.y0 + m.dy * np.arange(m.shape[0])
    block = m.values[np.ix_((y >= lo[1]) & (y <= hi[1]), (x >= lo[0]) & (x <= hi[0]))]
    block = block[np.isfinite(block)]
    if block.size > 1:
        vmin, vmax = np.percentile(block, [1, 99])
        if vmax > vmin:
            im.set_clim(vmin, vmax)


def _outlined():
    """Path effects that give a line a thin black edge (a white line then shows on any background and in legends)."""
    from matplotlib import patheffects

    return [patheffects.Stroke(linewidth=3.6, foreground="black"), patheffects.Normal()]


def _view(ax, point_sets, grid=None, pad_frac=0.08, min_pad_km=10.0):
    """Zoom ``ax`` to the finite points of ``point_sets`` [m] with a margin, within the map when given."""
    pts = np.concatenate([np.asarray(p, float).reshape(-1, 2) for p in point_sets]) / 1e3
    pts = pts[np.isfinite(pts).all(axis=1)]
    if not len(pts):
        return None
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = max(min_pad_km, pad_frac * float((hi - lo).max()))
    lo, hi = lo - pad, hi + pad
    if grid is not None:
        x0, x1, y0, y1 = (v / 1e3 for v in grid.extent)
        lo = np.maximum(lo, [x0, y0])
        hi = np.minimum(hi, [x1, y1])
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal", adjustable="box")
    return lo * 1e3, hi * 1e3


def _first(tracks: dict[int, dict]) -> tuple[int, dict]:
    seed = min(tracks)
    return seed, tracks[seed]


def _matcher_labels(sc: dict, d: dict) -> list[str]:
    return [label for label in sc["matchers"] if label in d]


# ------------------------------------------------------------------ figures
def plot_tracks(out_dir: Path, results: dict, scenario: str, *, tracks=None, maps=None) -> Path | None:
    """Gravity map with the true, INS and every matcher's track of the first stored seed (Figs 2, 6)."""
    sc = results["scenarios"][scenario]
    tracks = tracks if tracks is not None else load_tracks(out_dir, scenario, results["seeds"])
    if not tracks:
        return None
    seed, d = _first(tracks)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(10, 8), constrained_layout=True)
    grid = maps.finest if maps is not None else None
    im = _imshow(ax, grid, "viridis", "gravity anomaly [mGal]") if grid is not None else None
    if grid is None:
        ax.set_xlabel("east [km]")
        ax.set_ylabel("north [km]")
    colours = matcher_colours(sc["matchers"])
    truth, ins = d["truth"] / 1e3, d["ins"] / 1e3
    ax.plot(truth[:, 0], truth[:, 1], "-", color="white", lw=2.4, label="true track", zorder=5,
            path_effects=_outlined())
    ax.plot(ins[:, 0], ins[:, 1], "--", color=_INS_COLOUR, lw=1.5, label="INS", zorder=6)
    shown = [d["truth"], d["ins"]]
    for label in _matcher_labels(sc, d):
        if _is_ins(label, sc["matchers"][label]):
            continue  # the INS-only matcher's track is the INS track
        p = d[label] / 1e3
        ax.plot(p[:, 0], p[:, 1], "-", color=colours[label], lw=1.1, label=label, zorder=7)
        shown.append(d[label])
    ax.plot(*truth[0], "*", color="yellow", mec="black", ms=14, zorder=9, label="start")
    view = _view(ax, shown, grid)
    if im is not None and view is not None:
        _colour_range_in_view(im, grid, *view)
    ax.set_title(f"{scenario}: tracks over the gravity anomaly map (seed {seed})"
                 + ("" if grid is not None else " - reference map unavailable"))
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=min(5, len(shown) + 1), fontsize=8,
              facecolor="0.85")
    return _save(fig, figure_path(out_dir, "tracks", scenario))


def plot_errors(out_dir: Path, results: dict, scenario: str, *, tracks=None, log_y: bool | None = None) -> Path | None:
    """Horizontal error versus matching sample for every matcher, with the PCRLB dashed (Figs 3, 7).

    Parameters
    ----------
    log_y : bool or None
        Logarithmic error axis; None chooses it when the curves span more than
        1.5 decades.
    """
    from gravnav.experiment.results import exact_bound_label
    from gravnav.experiment.runner import DEFAULT_SCORE_FROM

    sc = results["scenarios"][scenario]
    tracks = tracks if tracks is not None else load_tracks(out_dir, scenario, results["seeds"])
    if not tracks:
        return None
    seeds = sorted(tracks)
    first = tracks[seeds[0]]
    labels = _matcher_labels(sc, first)
    colours = matcher_colours(sc["matchers"])
    curves: dict[str, np.ndarray] = {}
    if not any(_is_ins(label, sc["matchers"][label]) for label in labels):
        curves["INS"] = _nan_rms(_padded([horizontal_error(tracks[s]["ins"], tracks[s]["truth"]) for s in seeds]))
        colours["INS"] = _INS_COLOUR
    for label in labels:
        errs = [horizontal_error(tracks[s][label], tracks[s]["truth"]) for s in seeds if label in tracks[s]]
        curves[label] = _nan_rms(_padded(errs))
    bound, exact = (_seed_mean(tracks, seeds, key) for key in ("pcrlb", "pcrlb_gaussian"))
    plt = _plt()
    fig, ax = plt.subplots(figsize=(11, 5), constrained_layout=True)
    for label, e in curves.items():
        row = sc["matchers"].get(label)
        name = f"{label} (RMSE {row['rmse_m']:.0f} m)" if row and row.get("rmse_m") is not None else label
        ax.plot(np.arange(len(e)), e, "-", color=colours[label], lw=1.2, label=name)
    if bound is not None:
        ax.plot(np.arange(len(bound)), bound, "--", color="black", lw=1.6,
                label="full-state PCRLB" + (" (first-order misfit)" if exact is not None else ""))
    if exact is not None:
        ax.plot(np.arange(len(exact)), exact, ":", color="black", lw=1.6,
                label=f"full-state PCRLB ({exact_bound_label(sc)})")
    score_from = int(sc.get("config", {}).get("experiment", {}).get("score_from", DEFAULT_SCORE_FROM))
    ax.axvline(score_from, color="0.4", ls=":", lw=1.0, label=f"scoring starts (sample {score_from})")
    values = np.concatenate([c[np.isfinite(c) & (c > 0)] for c in [*curves.values(), *(b for b in (bound, exact)
                                                                                        if b is not None)]])
    if log_y is None:
        log_y = bool(values.size) and np.percentile(values, 99) > 10**1.5 * max(np.percentile(values, 1), 1e-9)
    if log_y and values.size:
        ax.set_yscale("log")
    else:
        ax.set_ylim(bottom=0)
    ax.set_xlabel("matching sample")
    ax.set_ylabel("horizontal error [m]" + (" (RMS over seeds)" if len(seeds) > 1 else ""))
    ax.set_title(f"{scenario}: horizontal error, "
                 + (f"RMS over {len(seeds)} seeds ({seeds[0]}..{seeds[-1]})" if len(seeds) > 1 else f"seed {seeds[0]}"))
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    return _save(fig, figure_path(out_dir, "error", scenario))


def search_band_mask(centres: np.ndarray, radii: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """True at grid points ``(x, y)`` [m] inside any disc ``|p - centres_k| <= radii_k`` [m], shape (len(y), len(x)).

    ``x`` and ``y`` must be increasing; each disc touches only the grid block of its bounding box.
    """
    ok = np.isfinite(centres).all(axis=1) & np.isfinite(radii) & (radii > 0)
    inside = np.zeros((len(y), len(x)), dtype=bool)
    for (cx, cy), r in zip(centres[ok], radii[ok]):
        j0, j1 = np.searchsorted(x, cx - r), np.searchsorted(x, cx + r, side="right")
        i0, i1 = np.searchsorted(y, cy - r), np.searchsorted(y, cy + r, side="right")
        if j0 >= j1 or i0 >= i1:
            continue
        dx2 = (x[j0:j1] - cx) ** 2
        dy2 = (y[i0:i1] - cy) ** 2
        inside[i0:i1, j0:j1] |= dy2[:, None] + dx2[None, :] <= r * r
    return inside


def plot_suitability(out_dir: Path, results: dict, scenario: str, *, tracks=None, maps=None) -> Path | None:
    """Suitability of the finest scale with the true track and the searched band; radius versus sample beside."""
    sc = results["scenarios"][scenario]
    tracks = tracks if tracks is not None else load_tracks(out_dir, scenario, results["seeds"])
    if not tracks:
        return None
    seed, d = _first(tracks)
    radii = {label: np.asarray(d[label + ".search_radius_m"], dtype=float) for label in sc["matchers"]
             if label + ".search_radius_m" in d and np.ndim(d[label + ".search_radius_m"]) == 1
             and np.isfinite(np.asarray(d[label + ".search_radius_m"], dtype=float)).any()}
    drawn = next((label for label in RADIUS_PREFERENCE if label in radii), next(iter(radii), None))
    plt = _plt()
    fig, (ax, ax_r) = plt.subplots(1, 2, figsize=(14, 6), width_ratios=(1.35, 1), constrained_layout=True)
    suit = maps.suitability[-1] if maps is not None else None
    if suit is not None:
        _imshow(ax, suit, "magma", "suitability A [-]", orientation="horizontal", vmin=0.0, vmax=1.0)
    else:
        ax.set_xlabel("east [km]")
        ax.set_ylabel("north [km]")
    truth, ins = d["truth"], d["ins"]
    shown = [truth, ins]
    if drawn is not None:
        r = np.asarray(radii[drawn], float)
        n = min(len(r), len(ins))
        ok = np.isfinite(r[:n]) & np.isfinite(ins[:n]).all(axis=1)
        rmax = float(np.nanmax(r[:n][ok])) if ok.any() else 0.0
        shown += [ins[:n][ok] + [rmax, rmax], ins[:n][ok] - [rmax, rmax]]
    view = _view(ax, shown, suit)
    if drawn is not None and view is not None:
        (x0, y0), (x1, y1) = view
        side = max(x1 - x0, y1 - y0)
        step = side / _BAND_GRID
        x, y = np.arange(x0, x1 + step, step), np.arange(y0, y1 + step, step)
        mask = search_band_mask(ins[:n], r[:n], x, y).astype(float)
        ext = (x[0] / 1e3, x[-1] / 1e3, y[0] / 1e3, y[-1] / 1e3)
        ax.contourf(x / 1e3, y / 1e3, mask, levels=[0.5, 1.5], colors=["cyan"], alpha=0.15, zorder=3)
        ax.contour(x / 1e3, y / 1e3, mask, levels=[0.5], colors=["cyan"], linewidths=1.4, zorder=4)
        ax.set_xlim(ext[0], ext[1])
        ax.set_ylim(ext[2], ext[3])
        ax.plot([], [], "s", color="cyan", alpha=0.5, ms=10, label=f"searched by {drawn}")
    ax.plot(truth[:, 0] / 1e3, truth[:, 1] / 1e3, "-", color="white", lw=2.0, label="true track", zorder=5,
            path_effects=_outlined())
    ax.plot(ins[:, 0] / 1e3, ins[:, 1] / 1e3, "--", color=_INS_COLOUR, lw=1.2, label="INS (disc centres)", zorder=6)
    ax.legend(loc="upper left", fontsize=8, facecolor="0.85", framealpha=0.9)
    ax.set_title(f"{scenario}: suitability (finest scale), seed {seed}"
                 + ("" if suit is not None else " - reference map unavailable"))
    colours = matcher_colours(sc["matchers"])
    ins_err = horizontal_error(ins, truth)
    ax_r.plot(np.arange(len(ins_err)), ins_err, "--", color="black", lw=1.4, label="true INS error |p_INS - p_true|")
    styles = ("--", "-.", ":", (0, (5, 1, 1, 1)))
    for i, (label, r) in enumerate(radii.items()):  # equal radii (e.g. pf and tercom) stay distinguishable
        r = np.atleast_1d(np.asarray(r, dtype=float))
        if r.ndim != 1 or r.size < 2:
            continue  # a matcher without a per-sample search radius (e.g. mpf)
        ax_r.plot(np.arange(len(r)), r, linestyle="-" if label == drawn else styles[i % len(styles)],
                  color=colours[label], lw=2.2 if label == drawn else 1.3,
                  label=f"{label} search radius" + (" (drawn)" if label == drawn else ""))
    ax_r.set_xlabel("matching sample")
    ax_r.set_ylabel("[m]")
    ax_r.set_ylim(bottom=0)
    ax_r.grid(True, alpha=0.3)
    ax_r.set_title("search radius (disc around the INS position)" if radii else "no matcher recorded a search radius")
    ax_r.legend(loc="upper left", fontsize=8)
    return _save(fig, figure_path(out_dir, "suitability", scenario))


def _ci_errorbars(rows: list[dict], key: str, scale: float = 1.0, upper: float = np.inf):
    """Asymmetric error bars ``(2, n)`` from the 95% CI of ``summary[key]``, clipped to ``[0, upper]`` (zero where absent)."""
    lo, hi = [], []
    for row in rows:
        s = row.get("summary", {}).get(key, {})
        mean = row[key]
        low, high = s.get("ci95_low"), s.get("ci95_high")
        lo.append(max(0.0, mean - max(low, 0.0)) * scale if low is not None else 0.0)
        hi.append(max(0.0, min(high, upper) - mean) * scale if high is not None else 0.0)
    return np.array([lo, hi])


def applies_ablation(results: dict, scenario: str) -> bool:
    """The ablation figure applies to an ablation run, or to any scenario with 3 or more of its labels."""
    present = [label for label in ABLATION_LABELS if label in results["scenarios"][scenario]["matchers"]]
    return len(present) >= 2 and (results.get("reference") == "ablation" or len(present) >= 3)


def plot_ablation(out_dir: Path, results: dict, scenario: str) -> Path | None:
    """Bars of RMSE and success rate of the ablation labels with 95% CIs, beside the paper's Table 4."""
    from gravnav.experiment.results import PAPER_ABLATION, PAPER_REFERENCE

    if not applies_ablation(results, scenario):
        return None
    sc = results["scenarios"][scenario]
    labels = [label for label in ABLATION_LABELS if label in sc["matchers"]]
    rows = [sc["matchers"][label] for label in labels]
    n_seeds = len(results["seeds"])
    paper_rmse = PAPER_REFERENCE["ablation"]
    plt = _plt()
    fig, (ax, ax_s) = plt.subplots(1, 2, figsize=(12, 4.8), constrained_layout=True)
    x = np.arange(len(labels))
    w = 0.38
    ours = [r["rmse_m"] for r in rows]
    ax.bar(x - w / 2, ours, w, yerr=_ci_errorbars(rows, "rmse_m"), capsize=4, color="tab:blue",
           label=f"gravnav (mean of {n_seeds} seed{'s' if n_seeds > 1 else ''}" + (", 95% CI)" if n_seeds > 1 else ")"))
    ax.bar(x + w / 2, [paper_rmse.get(label, np.nan) for label in labels], w, color="0.75", hatch="//",
           edgecolor="0.35", label="paper (Table 4)")
    bound = sc.get("pcrlb_rmse_m")
    if bound:
        ax.axhline(bound, color="black", ls="--", lw=1.2, label=f"full-state PCRLB {bound:.0f} m")
    ax.set_xticks(x, [f"{label}\n{v:.0f} m" + (f"\npaper {paper_rmse[label]:.0f} m" if label in paper_rmse else "")
                      for label, v in zip(labels, ours)])
    ax.set_ylim(bottom=0)
    ax.set_ylabel("RMSE [m]")
    ax.set_title(f"{scenario}: ablation, RMSE")
    ax.legend(fontsize=8)
    succ = [r["success_rate"] * 100 for r in rows]
    ax_s.bar(x - w / 2, succ, w, yerr=_ci_errorbars(rows, "success_rate", 100.0, upper=1.0), capsize=4,
             color="tab:green", label="gravnav" + (" (95% CI)" if n_seeds > 1 else ""))
    ax_s.bar(x + w / 2, [PAPER_ABLATION[label][0] * 100 if label in PAPER_ABLATION else np.nan for label in labels], w,
             color="0.75", hatch="//", edgecolor="0.35", label="paper (Table 4)")
    radius = results["scenarios"][scenario]["config"]["experiment"].get("success_radius_m", 500.0)
    ax_s.set_xticks(x, [f"{label}\n{v:.1f}%" + (f"\npaper {PAPER_ABLATION[label][0] * 100:.1f}%"
                                                   if label in PAPER_ABLATION else "") for label, v in zip(labels, succ)])
    ax_s.set_ylim(0, 105)
    ax_s.set_ylabel(f"success rate (error <= {radius:g} m) [%]")
    ax_s.set_title("ablation, success rate")
    ax_s.legend(fontsize=8)
    for a in (ax, ax_s):
        a.grid(True, axis="y", alpha=0.3)
    return _save(fig, figure_path(out_dir, "ablation", scenario))


def plot_monte_carlo(out_dir: Path, results: dict, scenario: str) -> Path | None:
    """Per-seed RMSE of every matcher (box + points) with the paper's figure and the PCRLB; None for 1 seed."""
    from gravnav.experiment.results import paper_reference_for

    sc = results["scenarios"][scenario]
    per = {label: np.array([r["rmse_m"] for r in row.get("per_seed", []) if r.get("rmse_m") is not None], float)
           for label, row in sc["matchers"].items()}
    per = {label: v[np.isfinite(v)] for label, v in per.items()}
    if len(results["seeds"]) < 2 or not any(len(v) > 1 for v in per.values()):
        return None
    labels = list(per)
    paper = paper_reference_for(results.get("reference", ""), scenario)
    colours = matcher_colours(labels)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(7.0, 1.1 * len(labels) + 3), 5), constrained_layout=True)
    x = np.arange(len(labels))
    box = max(len(v) for v in per.values()) >= 5  # a box of fewer points says less than the points
    if box:
        ax.boxplot([per[label] if len(per[label]) else [np.nan] for label in labels], positions=x, widths=0.55,
                   showfliers=False, medianprops={"color": "black"})
    for xi, label in zip(x, labels):
        v = per[label]
        jitter = np.linspace(-0.18, 0.18, len(v)) if len(v) > 1 else np.zeros(len(v))  # deterministic spread
        ax.plot(xi + jitter, v, "o", color=colours[label], ms=6, alpha=0.85, mec="black", mew=0.5)
        if len(v) and not box:
            ax.plot([xi - 0.28, xi + 0.28], [v.mean()] * 2, "-", color="black", lw=1.5)
    if not box:
        ax.plot([], [], "-", color="black", lw=1.5, label="mean over seeds")
    known = [(xi, paper[label]) for xi, label in zip(x, labels) if label in paper]
    if known:
        ax.plot(*zip(*known), "D", color="gold", ms=8, mec="black", label="paper RMSE")
    bound = sc.get("pcrlb_rmse_m")
    if bound:
        ax.axhline(bound, color="black", ls="--", lw=1.2, label=f"full-state PCRLB {bound:.0f} m")
    allv = np.concatenate([v for v in per.values() if len(v)] + ([np.array([bound])] if bound else []))
    if allv.size and allv.min() > 0 and allv.max() / allv.min() > 30:
        ax.set_yscale("log")
    ax.set_xticks(x, labels, rotation=30 if len(labels) > 6 else 0, ha="right" if len(labels) > 6 else "center")
    ax.set_ylabel("RMSE per seed [m]")
    ax.set_title(f"{scenario}: Monte Carlo spread over {len(results['seeds'])} seeds")
    ax.grid(True, axis="y", which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, figure_path(out_dir, "montecarlo", scenario))


#: Figure kinds :func:`plot_run` hands to its ``executor`` (drawn there while this process draws the others):
#: the suitability figure (its search band and contours: 0.49 s on the bench machine) against the tracks
#: and error figures here (0.39 + 0.38 s).
EXECUTOR_KINDS = ("suitability",)


def warm_up(map_config=None) -> None:
    """Import matplotlib (Agg) and build ``map_config``'s reference maps into this process's cache.

    What a process that will draw a run's figures does while the run is still going
    (the first task of :func:`plot_run`'s executor, the evaluator after it is ready):
    the figures then cost only their drawing. ``map_config`` is a
    :class:`~gravnav.scenario.config.MapConfig` (None: matplotlib only); a map that
    cannot be built is left to the figures, which say so.
    """
    _plt()
    if map_config is not None:
        from gravnav.scenario.world import reference_maps

        try:
            reference_maps(map_config)
        except (OSError, ValueError) as exc:
            _log.debug("warm-up: no reference map: %s", exc)


def draw_figure(out_dir: Path, results: dict, scenario: str, kind: str, *, tracks=None, maps=None) -> Path | None:
    """Draw one figure ``kind`` (one of :data:`FIGURE_KINDS`) of ``scenario``; None when it does not apply or fails.

    ``tracks`` and ``maps`` default to the stored tracks and the rebuilt reference
    map. A figure that fails is logged and skipped: a picture never costs a run its
    results.
    """
    out_dir = Path(out_dir)
    if kind in ("tracks", "error", "suitability"):
        tracks = tracks if tracks is not None else load_tracks(out_dir, scenario, results["seeds"])
        if kind != "error" and maps is None and tracks:
            maps = scenario_maps(results, scenario)
    makers = {
        "tracks": lambda: plot_tracks(out_dir, results, scenario, tracks=tracks, maps=maps),
        "error": lambda: plot_errors(out_dir, results, scenario, tracks=tracks),
        "suitability": lambda: plot_suitability(out_dir, results, scenario, tracks=tracks, maps=maps),
        "ablation": lambda: plot_ablation(out_dir, results, scenario),
        "montecarlo": lambda: plot_monte_carlo(out_dir, results, scenario),
    }
    try:
        return makers[kind]()
    except Exception as exc:  # a picture must never cost a run its results
        _log.warning("figure %s of %s failed: %s", kind, scenario, exc)
        _log.debug("figure %s of %s failed", kind, scenario, exc_info=True)
        _plt().close("all")
        return None


def plot_run(out_dir: Path, results: dict, *, executor=None, timeout_s: float = 120.0) -> list[Path]:
    """Write every figure that applies to the run folder ``out_dir`` (see the module docstring).

    A figure that fails is logged and skipped, so a run's results never depend on
    its pictures. With an ``executor`` (a ``concurrent.futures`` process pool, e.g.
    one given :func:`warm_up` as its first task), the :data:`EXECUTOR_KINDS` are drawn
    there while this process draws the others: the same files, sooner on two cores. A figure the executor cannot give within ``timeout_s`` [s]
    (its process died, or hangs) is drawn here. Returns the paths written, in report order.
    """
    out_dir = Path(out_dir)
    jobs = [(name, kind) for name in results["scenarios"] for kind in FIGURE_KINDS]
    futures = {}
    if executor is not None:
        for name, kind in jobs:
            if kind in EXECUTOR_KINDS:
                try:
                    futures[name, kind] = executor.submit(draw_figure, out_dir, results, name, kind)
                except RuntimeError as exc:  # shut down, or its process is gone
                    _log.warning("figure process unavailable (%s): drawing here", exc)
                    break
    drawn: dict[tuple[str, str], Path | None] = {}
    for name in results["scenarios"]:
        tracks = load_tracks(out_dir, name, results["seeds"])
        maps = None
        for kind in FIGURE_KINDS:
            if (name, kind) in futures:
                continue
            if maps is None and tracks and kind in ("tracks", "suitability"):
                maps = scenario_maps(results, name)
            drawn[name, kind] = draw_figure(out_dir, results, name, kind, tracks=tracks, maps=maps)
    for job, future in futures.items():
        try:
            drawn[job] = future.result(timeout=timeout_s)
        except Exception as exc:  # the figure process died or timed out: draw it here
            _log.warning("figure %s of %s not drawn by the figure process (%r): drawing here", job[1], job[0], exc)
            future.cancel()
            drawn[job] = draw_figure(out_dir, results, *job)
    return [drawn[job] for job in jobs if drawn.get(job) is not None]


# ------------------------------------------------------------------ scenario preview
def plot_scenario(world, out: Path) -> Path:
    """Map with the true and INS tracks, and the suitability map, side by side."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.5), constrained_layout=True)
    tr, ins = world.trajectory.p / 1e3, world.ins.p_ins / 1e3
    _imshow(axes[0], world.reference, "viridis", "anomaly [mGal]")
    _imshow(axes[1], world.maps.suitability[-1], "magma", "suitability A [-]", vmin=0, vmax=1)
    for ax in axes:
        ax.plot(tr[:, 0], tr[:, 1], "w-", lw=1.2, label="true track")
        ax.plot(ins[:, 0], ins[:, 1], "r--", lw=1.0, label="INS")
        pad = 15.0
        ax.set_xlim(tr[:, 0].min() - pad, tr[:, 0].max() + pad)
        ax.set_ylim(tr[:, 1].min() - pad, tr[:, 1].max() + pad)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title(f"{world.config.name}: reference map and tracks (seed {world.seed})")
    axes[1].set_title("suitability (finest scale)")
    return _save(fig, out)
