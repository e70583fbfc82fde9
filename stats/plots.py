"""Figures of a statistics file, in the spirit of the paper's: per-type statistics, height
profiles per destination class, and the training types in descriptor space (PNG, matplotlib)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .schema import Stats  # noqa: E402


def plot_all(stats: Stats, out: Path) -> list[Path]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return [p for p in (_types(stats, out / "types.png"), _profiles(stats, out / "height_profiles.png"),
                        _shapes(stats, out / "shapes.png")) if p is not None]


def _types(stats: Stats, path: Path) -> Path | None:
    types = {k: v for k, v in stats.types.items() if v.demos}
    if not types:
        return None
    names = list(types)
    fields = (("commitment_radius", "commitment radius $\\rho_e$ [cm] ($Q_{.25}$)"),
              ("entry_altitude", "entry altitude $\\bar z$ [cm] ($Q_{.5}$)"),
              ("gripper_band", "gripper width at carry start [cm] ($Q_{.95}$)"))
    fig, axes = plt.subplots(1, 3, figsize=(14, 0.35 * len(names) + 1.8), sharey=True)
    y = np.arange(len(names))
    for ax, (key, label) in zip(axes, fields):
        values = [100 * (getattr(types[n], key) or 0.0) for n in names]
        ax.barh(y, values, color="#4C72B0")
        ax.set_xlabel(label)
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(y, [f"{n} ({types[n].demos})" for n in names])
    axes[0].invert_yaxis()
    fig.suptitle(f"Per-type demonstration statistics ({stats.demos} demonstrations)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _profiles(stats: Stats, path: Path) -> Path | None:
    classes = stats.classes
    if not classes:
        return None
    names = list(classes)
    cols = min(len(names), 3)
    rows = (len(names) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.5 * cols, 3.2 * rows), squeeze=False)
    for ax, name in zip(axes.ravel(), names):
        c = classes[name]
        prof = c.profile
        title = f"{name} ({c.demos})" + (" masked" if c.masked else "")
        if prof:
            d = 100 * np.asarray(prof.distance)
            ax.plot(d, 100 * np.asarray(prof.median), "o-", ms=3, color="#4C72B0", label="median $m_f$")
            ax.plot(d, 100 * np.asarray(prof.lower), "o--", ms=3, color="#C44E52", label="lower $Q_{.05}$")
        else:
            ax.text(0.5, 0.5, "too little evidence", ha="center", va="center", transform=ax.transAxes)
        ax.axhline(0, color="k", lw=0.6)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("distance to destination [cm]")
        ax.set_ylabel("object bottom above surface [cm]")
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    axes.ravel()[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _shapes(stats: Stats, path: Path) -> Path | None:
    types = {k: v for k, v in stats.types.items() if v.shape}
    if not types:
        return None
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for name, t in types.items():
        shape = t.shape
        ax.scatter(100 * shape.widths[0], 100 * shape.height, s=30 + 120 * shape.top_fill,
                   color="#4C72B0" if t.demos else "#999999")
        ax.annotate(name, (100 * shape.widths[0], 100 * shape.height), fontsize=8, xytext=(4, 3),
                    textcoords="offset points")
    ax.set_xlabel("largest width [cm]")
    ax.set_ylabel("height [cm]")
    ax.set_title("Object types in descriptor space (size: top fill; grey: no demonstrations)", fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
