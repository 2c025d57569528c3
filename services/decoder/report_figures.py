"""Matplotlib (Agg) figures of the decoder's training and evaluation reports."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from proto.messages import FOOT_NAMES  # noqa: E402
from shared.report_numbers import three_decimals  # noqa: E402


def plot_training_curve(history: list[dict], path: Path, title: str) -> None:
    epochs = [h["epoch"] for h in history]
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.2))
    ax[0].plot(epochs, [h["train_loss"] for h in history], label="train")
    ax[0].plot(epochs, [h["val_loss"] for h in history], label="validation")
    ax[0].set(xlabel="epoch", ylabel="weighted loss", title=f"{title}: loss")
    ax[0].legend()
    for key in [k for k in history[0] if k.startswith("val_mae_")]:
        ax[1].plot(epochs, [h[key] for h in history], label=key.removeprefix("val_mae_"))
    ax[1].set(xlabel="epoch", ylabel="validation MAE", title=f"{title}: MAE")
    ax[1].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def _grouped_bars(ax, rows: list[dict], series: tuple[tuple[str, str, str], ...]) -> np.ndarray:
    """One group of bars per row, one bar per (key, label, colour) series (a series of None alone
    is left out, a single None drawn as a gap); returns the groups' x positions."""
    x = np.arange(len(rows))
    w = 0.8 / len(series)
    for i, (key, label, color) in enumerate(series):
        if any(r[key] is not None for r in rows):
            values = [r[key] if r[key] is not None else np.nan for r in rows]
            ax.bar(x + (i - (len(series) - 1) / 2) * w, values, w, label=label, color=color)
    return x


OURS_BASELINE = (("mae_ours", "ours", "C0"), ("mae_baseline", "baseline", "C1"))


def plot_histboth(intervals: dict, path: Path) -> None:
    """Paper figure `histboth`: MAE per label interval, ours against the baseline."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    for ax, name in zip(axes, ("friction", "stiffness"), strict=True):
        rows = intervals[name]
        x = _grouped_bars(ax, rows, OURS_BASELINE)
        ax.set_xticks(x, [r["interval"] for r in rows], rotation=45, fontsize=7)
        ax.set(xlabel=f"true {name}", ylabel="MAE", title=f"{name}: test MAE per interval")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_friction_observability(tables: dict, path: Path) -> None:
    """Stance-foot slip speed per friction interval, the friction MAE by time stood on the label,
    by kind of terrain against the best constant, and the spread over the feet each network predicts."""
    fig, (slip, error, terrain, feet) = plt.subplots(1, 4, figsize=(21, 3.8))
    rows = tables["slip_by_friction"]
    x = np.arange(len(rows))
    for key, label in (("slip_median_m_s", "median"), ("slip_p90_m_s", "90th percentile")):
        slip.plot(x, [r[key] if r[key] is not None else np.nan for r in rows], "o-", label=label)
    slip.set_xticks(x, [r["interval"] for r in rows], rotation=45, fontsize=7)
    slip.set(xlabel="true friction", ylabel="stance foot speed (m/s)", title="slip: the plainest sign of friction")
    slip.legend()
    rows = tables["error_by_contact"]
    x = _grouped_bars(error, rows, OURS_BASELINE)
    error.set_xticks(x, [f"{r['stance_steps']} steps\n{100 * r['share']:.0f}%" for r in rows], fontsize=7)
    error.set(
        xlabel="steps of the window stood on the label's terrain (% of foot-windows)",
        ylabel="friction MAE",
        title="before and after contact",
    )
    error.legend()
    rows = tables["error_by_terrain"]
    constant = ("mae_best_constant", "best constant for the cell (reads no window)", "C2")
    x = _grouped_bars(terrain, rows, (*OURS_BASELINE, constant))
    terrain.set_xticks(
        x, [f"{r['terrain']}\nfriction {r['friction']}\n{100 * r['share']:.0f}%" for r in rows], fontsize=7
    )
    terrain.set(ylabel="friction MAE", title="by terrain: generic friction is independent of stiffness")
    tallest = max((r[k] or 0.0) for r in rows for k in ("mae_ours", "mae_baseline", "mae_best_constant"))
    terrain.set_ylim(0, 1.35 * tallest if tallest > 0 else 1.0)  # room for the legend above the bars
    terrain.legend(fontsize=7, loc="upper left")
    rows = tables["error_by_foot_spread"]
    spreads = (
        ("mean_spread_ours", "ours", "C0"),
        ("mean_spread_baseline", "baseline", "C1"),
        ("mean_true_spread", "truth", "0.45"),
    )
    x = _grouped_bars(feet, rows, spreads)
    feet.set_xticks(
        x,
        [
            f"{r['true_spread']}\n{100 * r['share']:.0f}%\n"
            f"MAE {three_decimals(r['mae_ours'])} / {three_decimals(r['mae_baseline'])}"
            for r in rows
        ],
        fontsize=7,
    )
    feet.set(
        xlabel="true spread (% of windows; MAE ours / baseline)",
        ylabel="friction spread over the 4 feet",
        title="telling the feet apart",
    )
    feet.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_phy_sim(series: dict, path: Path) -> None:
    """Paper figure `phy_sim`: per-foot prediction vs truth in the whiteboard and foam episodes."""
    names = list(series)
    fig, axes = plt.subplots(4, len(names), figsize=(6 * len(names), 8), sharex="col", squeeze=False)
    for c, name in enumerate(names):
        s = series[name]
        steps = s["start"] + np.arange(len(s["truth"]))
        for foot in range(4):
            ax = axes[foot, c]
            ax.plot(steps, s["truth"][:, foot], "k-", lw=1.2, label="truth")
            ax.plot(steps, s["ours"][:, foot], "C0-", lw=1.0, label="ours")
            if s.get("baseline") is not None:
                ax.plot(steps, s["baseline"][:, foot], "C1--", lw=0.8, label="baseline")
            ax.set_ylabel(f"{FOOT_NAMES[foot]} {s['parameter']}")
            if foot == 0:
                ax.set_title(f"{name} ({s['parameter']})")
                ax.legend(fontsize=7, loc="best")
        axes[3, c].set_xlabel("step (20 ms)")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def plot_data_curve(points: list[dict], path: Path) -> None:
    """Test MAE against the amount of training data, ours against the baseline, one panel per parameter."""
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    hours = [p["train_hours"] for p in points]
    for ax, parameter in zip(axes, ("friction", "stiffness"), strict=True):
        for key, label, style in ((f"mae_{parameter}", "ours", "o-"), (f"mae_baseline_{parameter}", "baseline", "s--")):
            # None where no baseline checkpoint was evaluated.
            have = [(h, p[key]) for h, p in zip(hours, points, strict=True) if p.get(key) is not None]
            if have:
                ax.plot(*zip(*have, strict=True), style, label=label)
        ax.set(xlabel="training data (sim-hours)", ylabel="test MAE", title=parameter)
        ax.legend()
    fig.suptitle("learning curve against the amount of data")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
