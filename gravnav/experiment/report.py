"""The run report: ``report.md`` and a self-contained ``report.html`` beside ``results.json`` (ALGORITHM.md §8, §10).

Per run: the run facts (run id, source, git revision, seeds), then per scenario its
description, the table of every matcher beside the paper's reference figure and
the full-state PCRLB, notes on the bound and on the paper's ordering, and the
figures of :mod:`gravnav.plots`; the bus figures of a bench run (messages, gaps,
latency); and the resolved config of every scenario as collapsed JSON.

Both files are rendered from the same blocks (:mod:`gravnav.experiment.render`).
``python -m gravnav.experiment.report RUN_DIR`` redraws the figures and rewrites
both files from ``RUN_DIR/results.json`` and ``RUN_DIR/tracks/``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from gravnav.experiment.render import Block, Bullets, Details, Figure, Heading, Paragraph, Table, to_html, to_markdown
from gravnav.experiment.results import PAPER_ABLATION, exact_bound_label, paper_reference_for

#: The paper's ordering claim: PC-MAPF-GM < ICCP < TERCOM < INS in RMSE.
PAPER_ORDER = ("pc-mapf-gm", "iccp", "tercom", "ins")

#: Title and caption of each figure kind of :data:`gravnav.plots.FIGURE_KINDS`.
FIGURE_TEXT = {
    "tracks": ("Tracks over the gravity anomaly map",
               "Gravity anomaly map (finest scale of the matcher's reference map) with the true track, the INS track "
               "and every matcher's track, first seed (cf. the paper's Figures 2 and 6)."),
    "error": ("Horizontal error versus matching sample",
              "Horizontal error versus matching sample of every matcher with the full-state PCRLB (dashed); over several "
              "seeds the per-sample RMS over the seeds, the quantity the bound bounds (cf. the paper's Figures 3 and 7)."),
    "suitability": ("Suitability and search region",
                    "Suitability of the finest scale with the true track and the region searched: the discs of the "
                    "search radius the matcher reported, around the INS position of every matching sample; right, every "
                    "recorded radius against the true INS error (the truth is inside the disc while the error is below "
                    "the radius)."),
    "ablation": ("Ablation",
                 "Ablation (the paper's Table 4): RMSE and success rate of pf, pf+suit, pf+suit+ms and pc-mapf-gm with "
                 "95% confidence intervals over the seeds, beside the paper's figures."),
    "montecarlo": ("Monte Carlo spread",
                   "Monte Carlo spread: RMSE of every seed per matcher, with the paper's figure and the full-state PCRLB."),
}


def _fmt(x, spec=".0f", none="–"):
    return none if x is None else format(x, spec)


def paper_source(reference: str) -> str:
    """Where in the paper the reference figures of ``reference`` are reported."""
    return {"ablation": "Table 4", "scenarios": "Table 5", "lake": "§4.2, the lake trial of Figure 7"}.get(
        reference, "§4.1, the simulation of Figure 3")


def ordering_note(matchers: dict, paper: dict) -> str:
    """An honest sentence on whether the paper's ordering of RMSEs is reproduced."""
    present = [m for m in PAPER_ORDER if m in matchers and m in paper and matchers[m].get("rmse_m") is not None]
    if len(present) < 2:
        return ""
    ours = sorted(present, key=lambda m: matchers[m]["rmse_m"])
    theirs = sorted(present, key=lambda m: paper[m])
    if ours == theirs:
        return f"The paper's ordering ({' < '.join(theirs)}) is reproduced."
    return (
        f"The paper's ordering ({' < '.join(theirs)}) is **not** reproduced: here "
        f"{' < '.join('%s (%.0f m)' % (m, matchers[m]['rmse_m']) for m in ours)}. "
        "The baselines are faithful implementations (ALGORITHM.md §6); see §10 for why an honest "
        "world with a correlated map error and Schuler-correlated INS drift does not give the paper's figures."
    )


# ------------------------------------------------------------------ sections
def run_facts(results: dict) -> list[Block]:
    """Title, description and the facts that identify the run."""
    seeds = results["seeds"]
    source = results.get("source", "experiment")
    facts = [
        f"run id: `{results['run_id']}`",
        "source: " + ("distributed bench over zenoh (`gravnav bench`)" if source == "bench"
                      else "offline experiment (`gravnav experiment`)"),
        f"preset: `{results['preset']}`",
        f"git revision: `{results.get('git_revision', 'unknown')}`",
        f"created: {results.get('created', '?')}",
        f"seed{'s' if len(seeds) > 1 else ''}: {', '.join(map(str, seeds))}" + (f" ({len(seeds)} seeds)" if len(seeds) > 1 else ""),
    ]
    if results.get("wall_s") is not None:
        facts.append(f"wall time: {results['wall_s']:.1f} s")
    first_sc = next(iter(results.get("scenarios", {}).values()), {})
    score_from = int(first_sc.get("config", {}).get("experiment", {}).get("score_from", 59))
    facts.append(f"errors are scored at matching samples from number {score_from + 1} on "
                 f"({'the paper starts matching at the 60th' if score_from == 59 else 'the end of the first matching window'}); "
                 "success = error within the scenario's success radius; figures are means over seeds unless marked."
                 + (" On a real track only the fixes taken while the ship is on the grid are scored (experiment.score_on = "
                    "'grid'); the others are counted apart." if any(sc.get("cruise") for sc in results.get("scenarios", {}).values())
                    else ""))
    blocks: list[Block] = [Heading(1, f"gravnav run `{results['run_id']}` — {results['preset']}")]
    if results.get("description"):
        blocks.append(Paragraph(results["description"]))
    blocks.append(Bullets(tuple(facts)))
    return blocks


def cruise_text(sc: dict) -> str:
    """The facts of a real cruise: grid, track, speed and interval from the data, measured gravity, calibration."""
    f, cfg = sc["cruise"], sc["config"]
    grid = (f"`{f['grid']}` at its own spacing" if f["grid_spacing"] == "native"
            else f"`{f['grid']}` resampled to {f['grid_spacing']:g} m (asked by map.grid_spacing_m)")
    region = ("its whole extent" if f["region"] is None
              else "the region lon {:g}..{:g}, lat {:g}..{:g} deg".format(*f["region"]))
    text = (f"Map {grid} ({f['cell_m'][0]:.0f} m cells), over {region}. Track `{f['track']}`"
            + (f", records [{f['slice'][0]}, {f['slice'][1]})" if f["slice"] else "")
            + f": {f['run_records']} records over {f['duration_h']:.2f} h at {f['speed_kn']:.1f} kn and a matching "
            f"sample every {f['match_interval_s']:g} s (both from the data); {f['gravity_records']} measured free-air "
            f"readings are the gravimeter (no synthetic noise), {f['on_grid_gravity_records']} of them on the grid.")
    c = f.get("calibration")
    if c:
        text += (f" The first {c['hours']:g} h ({c['records']} records) are a calibration leg sailed with GPS, never "
                 "scored: " + ("the misfit measured there is the matchers' belief." if c.get("misfit")
                               else "too few gravity readings on the grid there, so the belief is the declared figures."))
    m = sc.get("misfit_estimated")
    if m:
        text += (f" Ship minus grid along the scored GPS track (estimated, for the bound and this report only): datum "
                 f"{m['datum_mgal']:+.1f} mGal, sigma {m['sigma_mgal']:.1f} mGal, {m['correlated_fraction'] * 100:.0f}% "
                 f"of it correlated over {m['correlation_m'] / 1e3:.1f} km ({m['n_used']:.0f} residuals).")
    text += f" Success radius {cfg['experiment'].get('success_radius_m', 500.0):g} m."
    return text


def scenario_facts(name: str, sc: dict, n_seeds: int) -> str:
    cfg = sc["config"]
    tr, m = cfg["trajectory"], cfg["map"]
    if sc.get("cruise"):
        text = cruise_text(sc)
    else:
        text = (
            f"Map `{m['source'] if m['source'] != 'synthetic' else 'synthetic ' + str(m['synthetic'])}`; "
            + (f"{tr['kind']} track, {tr['duration_h']:g} h at {tr['speed_kn']:g} kn; map error " if tr["kind"] != "track"
               else f"the real track shape of `{tr['track']}`, {tr['duration_h']:.2f} h; map error ")
            + f"{cfg['world']['map_error_sigma_mgal']:g} mGal correlated over {cfg['world']['map_error_correlation_m'] / 1000:g} km"
            + (f", datum {cfg['world']['datum_offset_mgal']:+g} mGal" if cfg["world"].get("datum_offset_mgal") else "")
            + f"; gravimeter noise {cfg['gravimeter']['noise_mgal']:g} mGal; success radius "
            f"{cfg['experiment'].get('success_radius_m', 500.0):g} m; {n_seeds} seed{'s' if n_seeds != 1 else ''}."
        )
        mf = sc.get("misfit_estimated")
        if mf and tr["kind"] == "track":
            text += (f" Truth minus map along the true track as the misfit estimator sees it: datum {mf['datum_mgal']:+.1f} "
                     f"mGal, sigma {mf['sigma_mgal']:.1f} mGal over {mf['correlation_m'] / 1e3:.1f} km (seed means).")
    b = cfg.get("belief")
    if isinstance(b, dict) and "map_error_sigma_mgal" in b:  # what the matchers were told (ALGORITHM.md §11)
        text += (f" The matchers were told (belief): map error {b['map_error_sigma_mgal']:.3g} mGal over "
                 f"{b['map_error_correlation_m'] / 1000:.3g} km, gravimeter {b['gravimeter_sigma_mgal']:g} mGal, "
                 f"datum {b['datum_mgal']:.3g} ± {b['datum_sigma_mgal']:.3g} mGal"
                 + (", INS grade as declared." if b.get("ins") is None else ", their own INS grade."))
    if sc.get("gradient_rms_mgal_per_km") is not None:
        text += f" RMS map gradient along the true track: {sc['gradient_rms_mgal_per_km']:.2f} mGal/km."
    return text


def results_table(sc: dict, paper: dict, n_seeds: int) -> Table:
    """Every matcher's row beside the paper's RMSE, and the full-state PCRLB as the last row.

    The spread columns (std, 95% CI of the RMSE over seeds) appear with more than one seed.
    """
    rows_in = sc["matchers"]
    ins = rows_in.get("ins", {}).get("rmse_m")
    bound = sc.get("pcrlb_rmse_m")
    has_nees = any(r.get("nees_mean") is not None for r in rows_in.values())
    has_gaps = any("message_gaps" in r for r in rows_in.values())
    has_bias = any(r.get("bias") is not None for r in rows_in.values())
    has_no_map = any(r.get("no_map_fixes") for r in rows_in.values())
    spread = n_seeds > 1
    header = ["matcher", "RMSE [m]"] + (["±std", "95% CI"] if spread else [])
    header += ["final [m]", "p95 [m]", "success", "RMSE/INS", "RMSE/PCRLB", "ms/step (median, p95)"]
    header += ["NEES", "in 95%"] if has_nees else []
    header += ["bias (final mGal)"] if has_bias else []
    header += ["diverged runs"] + (["no-map fixes"] if has_no_map else []) + (["message gaps"] if has_gaps else [])
    header += ["paper RMSE [m]"] if paper else []
    has_off = any(r.get("off_grid_fixes") for r in rows_in.values())
    header += ["off-grid fixes", "off-grid RMSE [m]"] if has_off else []
    rows = []
    for label, row in rows_in.items():
        s = row.get("summary", {}).get("rmse_m", {})
        ci = f"[{_fmt(s['ci95_low'])}, {_fmt(s['ci95_high'])}]" if s.get("ci95_low") is not None else "–"
        cells = [label, _fmt(row["rmse_m"])] + ([_fmt(s.get("std")), ci] if spread else []) + [
            _fmt(row["final_m"]), _fmt(row["p95_m"]),
            _fmt(None if row.get("success_rate") is None else row["success_rate"] * 100, ".1f") + "%",
            _fmt(row["rmse_m"] / ins if ins and row.get("rmse_m") is not None else None, ".2f"),
            _fmt(row["rmse_m"] / bound if bound and row.get("rmse_m") is not None else None, ".2f"),
            f"{_fmt(row.get('step_ms_median'), '.2f')}, {_fmt(row.get('step_ms_p95'), '.2f')}",
        ]
        if has_nees:
            inside = row.get("inside_95")
            cells += [_fmt(row.get("nees_mean"), ".1f"), "–" if inside is None else f"{inside * 100:.0f}%"]
        if has_bias:
            final = row.get("bias_final_mgal")
            cells.append(f"{row.get('bias') or '–'}" + (f" ({final:.2f})" if final is not None else ""))
        cells.append(str(row["diverged_runs"]))
        if has_no_map:
            cells.append(str(row.get("no_map_fixes", 0)))
        if has_gaps:
            cells.append(str(row.get("message_gaps", "–")))
        if paper:
            cells.append(_fmt(paper.get(label), ".2f"))
        if has_off:
            cells += [str(row.get("off_grid_fixes", 0)), _fmt(row.get("off_grid_rmse_m"))]
        rows.append(tuple(cells))
    if bound is not None:
        label = "**full-state PCRLB (estimated misfit)**" if sc.get("pcrlb_noise") == "estimated" else "**full-state PCRLB**"
        rows.append(tuple([label, f"**{bound:.0f}**"] + ["–"] * (len(header) - 2)))
        if sc.get("pcrlb_gaussian_rmse_m"):
            label = f"**full-state PCRLB ({exact_bound_label(sc)})**"
            rows.append(tuple([label, f"**{sc['pcrlb_gaussian_rmse_m']:.0f}**"] + ["–"] * (len(header) - 2)))
        if sc.get("pcrlb_estimated_rmse_m"):
            label = f"**full-state PCRLB (estimated misfit, the shape the data prefers: {sc['pcrlb_estimated_shape']})**"
            rows.append(tuple([label, f"**{sc['pcrlb_estimated_rmse_m']:.0f}**"] + ["–"] * (len(header) - 2)))
    numeric = tuple(i > 0 and h != "bias (final mGal)" for i, h in enumerate(header))
    return Table(tuple(header), tuple(rows), numeric)


def column_notes(sc: dict) -> str:
    """One sentence per column whose meaning is not obvious from its header."""
    rows = sc["matchers"].values()
    notes = ["success: share of scored fixes within the success radius",
             "RMSE/PCRLB: how far above the accuracy limit (below 1 is suspect)",
             "ms/step: compute time per matching sample"]
    if any(r.get("nees_mean") is not None for r in rows):
        notes.append("NEES: mean normalized estimation error squared of the reported covariance (2 when consistent), "
                     "in 95%: share of fixes whose truth lies inside the 95% ellipse")
    if any(r.get("bias") is not None for r in rows):
        notes.append("bias: datum-offset handling (none, mean, state; ALGORITHM.md §9), in brackets the last "
                     "estimated offset [mGal], mean over seeds")
    notes.append("diverged runs: runs with any step flagged diverged")
    if any(r.get("no_map_fixes") for r in rows):
        notes.append("no-map fixes: fixes coasting on the INS where the map has no coverage (all seeds)")
    if any("message_gaps" in r for r in rows):
        notes.append("message gaps: fixes lost on the bus")
    if any(r.get("off_grid_fixes") for r in rows):
        notes.append(f"off-grid: fixes after the first window taken while the ship was off the grid (all seeds) and their "
                     f"RMSE; {'not scored in the other columns' if sc.get('score_on', 'grid') == 'grid' else 'scored too'} "
                     f"(experiment.score_on = {sc.get('score_on', 'grid')!r})")
    return "Columns: " + "; ".join(notes) + "."


def _shape_words(sc: dict) -> str:
    """``gm3, by 1.3 in log-likelihood: the data cannot tell the shapes apart`` (gravnav.misfit_shape)."""
    shapes = sc.get("misfit_shapes") or {}
    words = str(sc.get("pcrlb_estimated_shape"))
    if shapes.get("lead") is not None:
        words += (f", ahead of the next by {shapes['lead']:.1f} in log-likelihood"
                  + ("" if shapes.get("decisive") else ": the data hardly tells the shapes apart"))
    return words


def scenario_notes(name: str, sc: dict, reference: str, paper: dict) -> list[Block]:
    """The bound, the inverse-crime warning, the paper's ordering, Table 4 and the ratios."""
    out: list[Block] = []
    bound = sc.get("pcrlb_rmse_m")
    if bound is not None:
        out.append(Paragraph(
            f"Accuracy limit: full-state PCRLB {bound:.0f} m"
            + (" with the misfit model estimated from the data (datum state, Gauss-Markov misfit, white remainder, "
               "each shape with its own maximum-likelihood fit; labelled estimated: the truth of a real cruise is "
               "unknown)" if sc.get("pcrlb_noise") == "estimated" else "")
            + (f"; with the map error smooth at zero lag (second-order Gauss-Markov, the closer stand-in for a "
               f"Gaussian-correlated error) {sc['pcrlb_smooth_rmse_m']:.0f} m" if sc.get("pcrlb_smooth_rmse_m") else "")
            + (f"; with the misfit's own covariance (no stand-in: "
               + ("a Gaussian shape fitted to the data" if sc.get("pcrlb_noise") == "estimated"
                  else "the simulated error exactly, the bound of this world"
                  + ("" if sc.get("pcrlb_gaussian_kernel", "gaussian") == "gaussian" else
                     f", a {sc['pcrlb_gaussian_kernel']} process along the track: mpf's own model, so the gap to it "
                     "is the filter's own"))
               + f") {sc['pcrlb_gaussian_rmse_m']:.0f} m" if sc.get("pcrlb_gaussian_rmse_m") else "")
            + (f"; the estimated bound, of the shape the data prefers ({_shape_words(sc)}), "
               f"{sc['pcrlb_estimated_rmse_m']:.0f} m" if sc.get("pcrlb_estimated_rmse_m") else "")
            + (f"; white-map-error bound {sc['pcrlb_white_rmse_m']:.0f} m (optimistic)" if sc.get("pcrlb_white_rmse_m") else "")
            + (f"; 2-D random-walk bound {sc['pcrlb_rw_rmse_m']:.0f} m (diagnostic only, not a bound for this world)"
               if sc.get("pcrlb_rw_rmse_m") else "")
            + "."
        ))
        # the stand-ins differ; beating the lowest (the Gaussian one: the world's own where simulated) is the signal
        lowest = min(bound, sc.get("pcrlb_smooth_rmse_m") or bound, sc.get("pcrlb_gaussian_rmse_m") or bound)
        better = [label for label, r in sc["matchers"].items() if r.get("rmse_m") is not None and r["rmse_m"] < 0.9 * lowest]
        if better:
            out.append(Paragraph(
                f"**Warning:** {', '.join(better)} beat the full-state bounds by more than 10%: that signals an inverse "
                "crime or truth leaking into a matcher (ALGORITHM.md §10)."
            ))
    note = ordering_note(sc["matchers"], paper)
    if note:
        out.append(Paragraph(note))
    if sc.get("ablation"):
        out.append(ablation_table(sc["ablation"]))
        out.append(Paragraph(
            "What each module adds: paired per-seed differences on the same worlds (with minus without; "
            "negative RMSE = the module helps), mean and 95% t-interval over the seeds. An interval that "
            "contains 0 means the module's effect is not distinguishable on these seeds."))
    if reference == "ablation":
        out.append(Paragraph("Paper Table 4 (success rate, s/step): " + "; ".join(
            f"{k} {v[0] * 100:.1f}% / {v[1]:.2f} s" for k, v in PAPER_ABLATION.items()) + "."))
    pm = paper.get("pc-mapf-gm")
    ratios = []
    for other in ("tercom", "iccp", "ins"):
        if (pm and other in paper and "pc-mapf-gm" in sc["matchers"] and other in sc["matchers"]
                and sc["matchers"]["pc-mapf-gm"].get("rmse_m") and sc["matchers"][other].get("rmse_m")):
            ratios.append(
                f"PC-MAPF-GM / {other.upper()}: paper {pm / paper[other]:.2f}, here "
                f"{sc['matchers']['pc-mapf-gm']['rmse_m'] / sc['matchers'][other]['rmse_m']:.2f}"
            )
    if ratios:
        out.append(Paragraph("Ratios (maps and tracks differ from the paper's, so compare ratios, not metres): "
                             + "; ".join(ratios) + "."))
    return out


def ablation_table(steps: list[dict]) -> Table:
    """One row per module: the paired RMSE and success-rate differences with their 95% intervals."""
    def cell(sm, scale=1.0, unit=""):
        if sm.get("mean") is None or not np.isfinite(sm["mean"]):
            return "–"
        txt = f"{sm['mean'] * scale:+.0f}{unit}" if scale == 1.0 else f"{sm['mean'] * scale:+.1f}{unit}"
        if sm.get("ci95_low") is not None and np.isfinite(sm["ci95_low"]):
            fmt = "{:+.0f}" if scale == 1.0 else "{:+.1f}"
            txt += f" [{fmt.format(sm['ci95_low'] * scale)}, {fmt.format(sm['ci95_high'] * scale)}]"
        return txt

    rows = [[st["module"], f"{st['without']} → {st['with']}", str(st["seeds"]),
             cell(st["rmse_delta_m"], unit=" m"), f"{st.get('rmse_ratio', float('nan')):.3f}",
             cell(st["success_delta"], scale=100.0, unit=" pt")] for st in steps]
    return Table(("module", "step", "seeds", "ΔRMSE (95% CI)", "RMSE ratio", "Δsuccess (95% CI)"),
                 tuple(tuple(r) for r in rows), (False, False, True, True, True, True))


def scenario_figures(out_dir: Path, name: str, images: list[Path] | None) -> list[Block]:
    """The figures of scenario ``name`` that exist (those in ``images``, or on disk when None), in report order."""
    from gravnav.plots import FIGURE_KINDS, figure_path

    wanted = None if images is None else {Path(p).resolve() for p in images}
    figs: list[Block] = []
    for kind in FIGURE_KINDS:
        path = figure_path(out_dir, kind, name)
        if (wanted is None and path.is_file()) or (wanted is not None and path.resolve() in wanted):
            figs.append(Figure(Path(path.name), *FIGURE_TEXT[kind]))
    return figs


def scenario_section(out_dir: Path, name: str, sc: dict, results: dict, images: list[Path] | None) -> list[Block]:
    reference = results.get("reference", "")
    track = sc["config"].get("trajectory", {}).get("kind") == "track"  # real tracks are not the paper's runs
    paper = {} if track else paper_reference_for(reference, name)
    blocks: list[Block] = [Heading(2, f"Scenario `{name}`")]
    if sc["config"].get("description"):
        blocks.append(Paragraph(sc["config"]["description"]))
    blocks.append(Paragraph(scenario_facts(name, sc, len(results["seeds"]))))
    blocks.append(Heading(3, "Results"))
    blocks.append(results_table(sc, paper, len(results["seeds"])))
    blocks.append(Paragraph(column_notes(sc)))
    if paper:
        blocks.append(Paragraph(f"The paper's RMSE column is its reported figure for the same method ({paper_source(reference)}); "
                                "its maps and tracks are not ours."))
    blocks += scenario_notes(name, sc, reference, paper)
    figs = scenario_figures(out_dir, name, images)
    if figs:
        blocks.append(Heading(3, "Figures"))
        blocks += figs
    return blocks


def bus_section(results: dict) -> list[Block]:
    """What the bus carried in a bench run: run times, the recorder, per matcher and per stream."""
    bus, bench = results.get("bus"), results.get("bench")
    if not bus and not bench:
        return []
    bus, bench = bus or {}, bench or {}
    blocks: list[Block] = [Heading(2, "Bus")]
    facts = []
    if bench:
        facts.append(f"bench wall time {_fmt(bench.get('wall_s'), '.1f')} s ({_fmt(bench.get('ready_s'), '.1f')} s until "
                     f"every service was ready, {_fmt(bench.get('stream_s'), '.1f')} s streaming)")
        rt = bench.get("realtime") or 0.0
        facts.append(f"pacing: {'%g x real time' % rt if rt else 'unpaced (as fast as the slowest matcher takes it)'}")
        if bench.get("router"):
            facts.append(f"router: `{bench['router']}`")
    if bus.get("wall_s") is not None:
        facts.append(f"evaluator wall time {bus['wall_s']:.1f} s")
    eos = bus.get("end_of_stream") or {}
    if eos:
        facts.append("end of stream: " + ", ".join(f"{k} {v}" for k, v in eos.items()))
    streams = bus.get("streams") or []
    if streams:
        facts.append(f"messages seen by the evaluator: {sum(s.get('received', 0) for s in streams)}, "
                     f"sequence gaps {sum(s.get('gaps', 0) for s in streams)}")
    ev = bus.get("evaluator") or {}
    if ev:
        facts.append("evaluator counters: " + ", ".join(f"{k} {v}" for k, v in ev.items()))
    rec = bench.get("recorder") or {}
    if rec:
        gaps = sum(v for k, v in rec.items() if k.startswith("gaps_") and isinstance(v, (int, float)))
        facts.append(f"recorder: {rec.get('written', '?')} messages written to `{bench.get('session_mcap', 'session.mcap')}`,"
                     f" gaps {gaps:g}")
    if bench.get("exit_codes"):
        codes = bench["exit_codes"]
        facts.append("exit codes: " + (", ".join(f"{k} {v}" for k, v in codes.items()) if isinstance(codes, dict)
                                       else str(codes)))
    if facts:
        blocks.append(Bullets(tuple(facts)))
    matchers = bus.get("matchers") or {}
    if matchers:
        blocks.append(Heading(3, "Matchers on the bus"))
        header = ("matcher", "status", "fixes received", "fixes published", "message gaps", "sensor gaps seen",
                  "malformed dropped", "latency ms (median, p99)", "in matcher ms (median, p99)")
        rows = []
        for label, r in matchers.items():
            rows.append((
                label, str(r.get("matcher_status", "–")), str(r.get("fixes_received", "–")),
                str(r.get("fixes_published") if r.get("fixes_published") is not None else "–"),
                str(r.get("message_gaps", "–")),
                str(r.get("sensor_gaps_seen_by_matcher") if r.get("sensor_gaps_seen_by_matcher") is not None else "–"),
                str(r.get("dropped_malformed_by_matcher") if r.get("dropped_malformed_by_matcher") is not None else "–"),
                f"{_fmt(r.get('latency_ms_median'), '.1f')}, {_fmt(r.get('latency_ms_p99'), '.1f')}",
                f"{_fmt(r.get('processing_ms_median'), '.2f')}, {_fmt(r.get('processing_ms_p99'), '.2f')}",
            ))
        blocks.append(Table(header, tuple(rows), (False, False) + (True,) * 7))
        blocks.append(Paragraph("Latency: gravity sample published to the fix that uses it published. Unpaced, the "
                                "simulator runs as fast as the slowest matcher takes it, so this is mostly time queued "
                                "in transport buffers; a paced run (`--realtime X`) measures what a vehicle would see."))
    if streams:
        blocks.append(Heading(3, "Streams seen by the evaluator"))
        rows = tuple((str(s.get("kind")), f"`{s.get('publisher')}`", str(s.get("received", "–")), str(s.get("gaps", "–")),
                      str(s.get("late", "–")), str(s.get("duplicates", "–"))) for s in streams)
        blocks.append(Table(("kind", "publisher", "received", "gaps", "late", "duplicates"), rows,
                            (False, False, True, True, True, True)))
    return blocks


def config_section(results: dict) -> list[Block]:
    blocks: list[Block] = [Heading(2, "Resolved config")]
    blocks.append(Paragraph("Every field of every scenario as it ran, defaults filled in."))
    for name, sc in results["scenarios"].items():
        blocks.append(Details(f"scenario {name} (JSON)", json.dumps(sc["config"], indent=2), "json"))
    return blocks


def data_note(results: dict) -> list[Block]:
    sources = {str(sc["config"]["map"]["source"]) for sc in results["scenarios"].values()}
    notes = []
    if any("AK_gulf" in s for s in sources):
        notes.append("Gulf of Alaska marine free-air anomaly grid from GMT's public data cache.")
    if "synthetic" in sources:
        notes.append("Synthetic fields are gravnav's own.")
    others = sorted(s for s in sources if s != "synthetic" and "AK_gulf" not in s)
    if others:
        notes.append("Map files: " + ", ".join(f"`{s}`" for s in others) + ".")
    return [Paragraph("Data: " + " ".join(notes))] if notes else []


def report_blocks(out_dir: Path, results: dict, images: list[Path] | None = None) -> list[Block]:
    """Every block of the report of ``results`` (figures looked up in ``out_dir``)."""
    blocks = run_facts(results)
    for name, sc in results["scenarios"].items():
        blocks += scenario_section(Path(out_dir), name, sc, results, images)
    blocks += bus_section(results)
    blocks += config_section(results)
    blocks += data_note(results)
    return blocks


# ------------------------------------------------------------------ files
def write_report(out_dir: Path, results: dict, images: list[Path] | None = None) -> Path:
    """Write ``report.md`` and the self-contained ``report.html`` for ``results`` into ``out_dir``.

    Parameters
    ----------
    out_dir : Path
        The run folder.
    results : dict
        The results dict (``results.json``).
    images : list of Path, optional
        The figures to show (what :func:`gravnav.plots.plot_run` returned); None
        shows the figures of :data:`gravnav.plots.FIGURE_KINDS` present in ``out_dir``.

    Returns
    -------
    Path
        The path of ``report.md``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    blocks = report_blocks(out_dir, results, images)
    md = out_dir / "report.md"
    md.write_text(to_markdown(blocks, out_dir), encoding="utf-8")
    title = f"gravnav run {results['run_id']} — {results['preset']}"
    (out_dir / "report.html").write_text(to_html(blocks, title, out_dir), encoding="utf-8")
    return md


def write_run_report(out_dir: Path, results: dict, *, executor=None) -> list[Path]:
    """Draw the figures (when matplotlib is installed) and write both reports; returns every file written.

    ``executor``: a process pool that draws some of the figures beside this process
    (:func:`gravnav.plots.plot_run`).
    """
    try:
        from gravnav.plots import plot_run

        images = plot_run(out_dir, results, executor=executor)
    except ImportError:  # matplotlib is the optional ``plot`` extra
        images = []
    md = write_report(out_dir, results, images)
    return [*images, md, md.with_suffix(".html")]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m gravnav.experiment.report",
        description="Redraw the figures and rewrite report.md and report.html of a run folder.",
        epilog="example:\n  python -m gravnav.experiment.report runs/paper-sim",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("run_dir", type=Path, help="a run folder holding results.json (and tracks/)")
    args = parser.parse_args(argv)
    path = args.run_dir / "results.json"
    try:
        results = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        print(f"gravnav report: error: cannot read {path}: {exc}", file=sys.stderr)
        return 2
    for p in write_run_report(args.run_dir, results):
        print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
