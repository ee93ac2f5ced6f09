"""PNG pictures of a scenario and of a run (matplotlib, imported lazily: the ``plot`` extra)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _imshow(ax, m, cmap, label, **kw):
    x0, x1, y0, y1 = m.extent
    im = ax.imshow(m.values, origin="lower", extent=(x0 / 1e3, x1 / 1e3, y0 / 1e3, y1 / 1e3), cmap=cmap,
                   interpolation="bilinear", **kw)
    ax.set_xlabel("east [km]")
    ax.set_ylabel("north [km]")
    ax.figure.colorbar(im, ax=ax, label=label, shrink=0.8)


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
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_run(out_dir: Path, results: dict) -> list[Path]:
    """Error versus matching sample for every matcher (first seed of each scenario)."""
    plt = _plt()
    out_dir = Path(out_dir)
    written = []
    for name, sc in results["scenarios"].items():
        seed = results["seeds"][0]
        f = out_dir / "tracks" / f"{name}-seed{seed}.npz"
        if not f.exists():
            continue
        d = np.load(f)
        fig, ax = plt.subplots(figsize=(10, 4.5), constrained_layout=True)
        k = np.arange(len(d["t"]))
        for label in sc["matchers"]:
            if label in d:
                ax.plot(k, np.linalg.norm(d[label] - d["truth"], axis=-1), lw=1, label=label)
        if "pcrlb" in d:
            ax.plot(k, d["pcrlb"], "k--", lw=1.2, label="full-state PCRLB")
        ax.set_xlabel("matching sample")
        ax.set_ylabel("horizontal error [m]")
        ax.set_title(f"{name}, seed {seed}")
        ax.legend(fontsize=8, ncol=3)
        p = out_dir / f"error-{name}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)
    return written
