"""``report.md``: the results table of every scenario beside the paper's figures (ALGORITHM.md §8, §10)."""

from __future__ import annotations

from pathlib import Path

from gravnav.experiment.results import PAPER_ABLATION, PAPER_REFERENCE

#: The paper's ordering claim: PC-MAPF-GM < ICCP < TERCOM < INS in RMSE.
PAPER_ORDER = ("pc-mapf-gm", "iccp", "tercom", "ins")


def _fmt(x, spec=".0f", none="–"):
    return none if x is None else format(x, spec)


def paper_reference_for(reference: str, scenario: str) -> dict:
    if reference == "scenarios":
        return PAPER_REFERENCE.get(scenario, {})
    if reference == "ablation":
        return PAPER_REFERENCE["ablation"]
    return PAPER_REFERENCE.get(reference, PAPER_REFERENCE["simulation"]) if reference else {}


def ordering_note(matchers: dict, paper: dict) -> str:
    """An honest sentence on whether the paper's ordering of RMSEs is reproduced."""
    present = [m for m in PAPER_ORDER if m in matchers and m in paper]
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


def scenario_section(name: str, sc: dict, reference: str, n_seeds: int) -> list[str]:
    cfg = sc["config"]
    tr = cfg["trajectory"]
    lines = [f"## Scenario `{name}`", ""]
    lines.append(
        f"Map `{cfg['map']['source'] if cfg['map']['source'] != 'synthetic' else 'synthetic ' + str(cfg['map']['synthetic'])}`; "
        f"{tr['kind']} track, {tr['duration_h']:g} h at {tr['speed_kn']:g} kn; map error "
        f"{cfg['world']['map_error_sigma_mgal']:g} mGal correlated over {cfg['world']['map_error_correlation_m'] / 1000:g} km; "
        f"gravimeter noise {cfg['gravimeter']['noise_mgal']:g} mGal; {n_seeds} seed(s)."
    )
    if sc.get("gradient_rms_mgal_per_km") is not None:
        lines.append(f"RMS map gradient along the true track: {sc['gradient_rms_mgal_per_km']:.2f} mGal/km.")
    lines.append("")
    paper = paper_reference_for(reference, name)
    ins = sc["matchers"].get("ins", {}).get("rmse_m")
    bound = sc.get("pcrlb_rmse_m")
    lines.append(
        "| matcher | RMSE [m] | ±std | 95% CI | final [m] | p95 [m] | success | RMSE/INS | RMSE/PCRLB | ms/step (median, p95) | NEES | in 95% | diverged runs | paper RMSE [m] |"
    )
    lines.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for label, row in sc["matchers"].items():
        s = row["summary"]["rmse_m"]
        ci = f"{_fmt(s['ci95_low'])}–{_fmt(s['ci95_high'])}" if s.get("ci95_low") is not None else "–"
        lines.append(
            f"| {label} | {row['rmse_m']:.0f} | {_fmt(s.get('std'))} | {ci} | {row['final_m']:.0f} | {row['p95_m']:.0f} | "
            f"{row['success_rate'] * 100:.1f}% | {_fmt(row['rmse_m'] / ins if ins else None, '.2f')} | "
            f"{_fmt(row['rmse_m'] / bound if bound else None, '.2f')} | {row['step_ms_median']:.2f}, {row['step_ms_p95']:.2f} | "
            f"{_fmt(row.get('nees_mean'), '.1f')} | {_fmt(row.get('inside_95') * 100 if row.get('inside_95') is not None else None, '.0f')}"
            f"{'%' if row.get('inside_95') is not None else ''} | {row['diverged_runs']} | {_fmt(paper.get(label), '.2f')} |"
        )
    lines.append("")
    if bound is not None:
        lines.append(
            f"Accuracy limit: full-state PCRLB {bound:.0f} m"
            + (f"; white-map-error bound {sc['pcrlb_white_rmse_m']:.0f} m (optimistic)" if sc.get("pcrlb_white_rmse_m") else "")
            + (f"; 2-D random-walk bound {sc['pcrlb_rw_rmse_m']:.0f} m (diagnostic only, not a bound for this world)" if sc.get("pcrlb_rw_rmse_m") else "")
            + "."
        )
        better = [l for l, r in sc["matchers"].items() if r["rmse_m"] < 0.9 * bound]
        if better:
            lines.append(
                f"**Warning:** {', '.join(better)} beat the full-state bound by more than 10%: that signals an inverse crime "
                "or truth leaking into a matcher (ALGORITHM.md §10)."
            )
    note = ordering_note(sc["matchers"], paper)
    if note:
        lines += ["", note]
    if reference == "ablation":
        lines += ["", "Paper Table 4 (success rate, s/step): " + "; ".join(
            f"{k} {v[0] * 100:.1f}% / {v[1]:.2f} s" for k, v in PAPER_ABLATION.items())]
    if paper:
        pm = paper.get("pc-mapf-gm")
        rows = []
        for other in ("tercom", "iccp", "ins"):
            if pm and other in paper and "pc-mapf-gm" in sc["matchers"] and other in sc["matchers"]:
                rows.append(
                    f"PC-MAPF-GM / {other.upper()}: paper {pm / paper[other]:.2f}, here "
                    f"{sc['matchers']['pc-mapf-gm']['rmse_m'] / sc['matchers'][other]['rmse_m']:.2f}"
                )
        if rows:
            lines += ["", "Ratios (maps and tracks differ from the paper's, so compare ratios, not metres): " + "; ".join(rows) + "."]
    lines.append("")
    return lines


def write_report(out_dir: Path, results: dict, extra_sections: list[str] | None = None) -> Path:
    """Write ``report.md`` for ``results`` into ``out_dir``."""
    lines = [
        f"# gravnav run `{results['run_id']}` — {results['preset']}",
        "",
        results.get("description") or "",
        "",
        f"- git revision: `{results['git_revision']}`",
        f"- created: {results['created']}",
        f"- seeds: {', '.join(map(str, results['seeds']))}",
        "- errors are scored at matching samples from the 60th on (the paper starts matching there); "
        "success = error <= 500 m; all figures are means over seeds unless marked.",
        "",
    ]
    for name, sc in results["scenarios"].items():
        lines += scenario_section(name, sc, results.get("reference", ""), len(results["seeds"]))
    lines += extra_sections or []
    lines += [
        "Data: Gulf of Alaska marine free-air anomaly grid from GMT's public data cache; synthetic fields are gravnav's own.",
        "",
    ]
    path = Path(out_dir) / "report.md"
    path.write_text("\n".join(lines))
    return path
