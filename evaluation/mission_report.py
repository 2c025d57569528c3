"""The mission report: report.json, report.md and PNG plots in the run folder."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from evaluation.confidence_ablation import HOLD_OUTS, AblationCurve, plot_ablation  # noqa: E402
from evaluation.mission_scorer import MissionScorer, finite_mean  # noqa: E402
from proto.messages import FOOT_NAMES  # noqa: E402
from shared.atomic_file import replaced_on_success  # noqa: E402
from shared.report_numbers import three_decimals  # noqa: E402
from shared.service_table import SERVICES  # noqa: E402

TARGETS = {
    "iou_gmm": (">=", 0.82),
    "friction_range_error_confident": ("<=", 0.05),
    "friction_error_confident": ("<=", 0.05),
    "iou_gmm_at_step_20": (">=", 0.8),
}


def _json_value(value):
    """Plain JSON: numpy scalars as numbers, and a NaN or inf (a frame without confident pixels)
    as null, which JSON readers other than Python's accept."""
    if isinstance(value, dict):
        return {k: _json_value(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_value(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def _met(op: str, target: float, value) -> bool | None:
    if value is None:
        return None
    return value >= target if op == ">=" else value <= target


def _plot_iou(scorer: MissionScorer, path: Path) -> None:
    """Online confidence-mask IoU against the learning step, GMM vs Gaussian baseline (the
    offline figure `abl1` is confidence_ablation's), and the dense error over the mission."""
    frames = scorer.trained_frames()
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    if frames:
        steps = np.array([f.training_step for f in frames])
        for attr, label in (("iou_gmm", "GMM threshold (ours)"), ("iou_baseline", "Gaussian threshold (WVN)")):
            values = np.array([getattr(f, attr) for f in frames])
            uniq = np.unique(steps)
            ax[0].plot(uniq, [finite_mean(values[steps == s]) for s in uniq], marker=".", label=label)
        ax[0].axhline(0.82, color="gray", ls="--", lw=0.8, label="paper: 0.82")
        ax[0].set(
            xlabel="learning step",
            ylabel="confidence-mask IoU",
            ylim=(0, 1.02),
            title="IoU vs learning step, online (the mission as it unfolds)",
        )
        ax[0].legend()
        t = np.array([f.stamp_ns / 1e9 for f in frames])
        ax[1].plot(t, [f.friction_error for f in frames], ".", ms=3, label="friction |err| vs truth")
        ax[1].plot(t, [f.friction_range_error for f in frames], ".", ms=3, label="friction range-based err (paper)")
        ax[1].plot(t, [f.friction_error_vs_labels for f in frames], ".", ms=3, label="friction |err| vs decoder labels")
        floor = scorer.vision_summary()["friction_appearance_floor"]
        if floor is not None:
            ax[1].axhline(floor, color="tab:purple", lw=0.8, label="friction appearance floor (mission)")
        ax[1].plot(t, [f.stiffness_error / 9.0 for f in frames], ".", ms=3, label="stiffness |err| / 9")
        ax[1].axhline(0.05, color="gray", ls="--", lw=0.8)
        ax[1].set(xlabel="sim time [s]", ylabel="dense error", title="dense prediction error on confident pixels")
        ax[1].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_decoder(scorer: MissionScorer, path: Path) -> None:
    mae = scorer.decoder_mae()
    fig, ax = plt.subplots(1, 3, figsize=(14, 3.8))
    x = np.arange(len(FOOT_NAMES))
    for i, name in enumerate(("friction", "stiffness")):
        if name in mae:
            ax[i].bar(x, [mae[name][f] for f in FOOT_NAMES])
            ax[i].set(xticks=x, xticklabels=FOOT_NAMES, ylabel="MAE", title=f"online {name} MAE per foot")
    if scorer.decoder_series:
        series = scorer.decoder_series[-1500:]
        t = np.array([s[0] / 1e9 for s in series])
        ax[2].plot(t, [s[1][1] for s in series], lw=0.8, label="FL estimate")
        ax[2].plot(t, [s[2][1] for s in series], lw=1.2, label="FL truth")
        ax[2].set(xlabel="sim time [s]", ylabel="friction", ylim=(-0.02, 1.02), title="front-left friction")
        ax[2].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_frames(scorer: MissionScorer, path: Path) -> None:
    """Figure `vid`: image | dense friction | confidence overlay, a few moments of the mission."""
    samples = scorer.samples[-4:]
    if not samples:
        return
    fig, ax = plt.subplots(len(samples), 4, figsize=(13, 3.2 * len(samples)), squeeze=False)
    for row, s in zip(ax, samples, strict=True):
        row[0].imshow(s.image)
        row[0].set_title(f"frame {s.frame_seq} (step {s.training_step})")
        im = row[1].imshow(np.where(s.confidence, s.friction, np.nan), vmin=0, vmax=1, cmap="viridis")
        row[1].set_title("friction (confident pixels)")
        fig.colorbar(im, ax=row[1], fraction=0.046)
        overlay = s.image_at_prediction.astype(float) / 255.0
        overlay[~s.confidence] *= 0.3
        row[2].imshow(overlay)
        row[2].set_title(f"confidence overlay (IoU {s.iou:.2f})")
        row[3].imshow(s.truth_in_distribution, cmap="gray")
        row[3].set_title("ground-truth in-distribution")
        for a in row:
            a.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _plot_rates(facts: dict, path: Path) -> None:
    fig, ax = plt.subplots(figsize=(7, 3.5))
    names = list(facts["rates_hz"])
    measured = [facts["rates_hz"][n] for n in names]
    target = [facts["rate_targets_hz"][n] for n in names]
    x = np.arange(len(names))
    ax.bar(x - 0.2, target, 0.4, label="target")
    ax.bar(x + 0.2, measured, 0.4, label="measured")
    ax.set(xticks=x, xticklabels=names, ylabel="Hz", title="service output rates in real time")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(
    out: Path, scorer: MissionScorer, facts: dict, scenarios: dict | None, ablation: AblationCurve | None = None
) -> dict:
    vision = scorer.vision_summary()
    measured = {
        "iou_gmm": vision["iou_gmm_mean"],
        "friction_range_error_confident": vision["friction_range_error_confident"],
        "friction_error_confident": vision["friction_error_confident"],
        # As the paper's figure abl1 measures it: a fresh network on a fixed dataset.
        "iou_gmm_at_step_20": ablation.at_step(20) if ablation else None,
    }
    targets = {
        name: {"target": f"{op} {value}", "measured": measured[name], "met": _met(op, value, measured[name])}
        for name, (op, value) in TARGETS.items()
    }
    pixels, constant = vision["friction_range_pixels"], vision["friction_range_error_constant_label"]
    targets["friction_range_error_confident"]["note"] = (
        f"scored pixels by the range their truth is in: {_fmt(pixels)}; one constant per frame, the mean decoder "
        f"label so far, scores {_fmt(constant)}"
        + (
            "; with GROUND pixels alone any prediction in (0.3, 1.0) scores 0"
            if not pixels["WB"] + pixels["between"]
            else ""
        )
    )
    inference = scorer.status.get("inference")
    if inference is not None and {"gmm_fallbacks", "trained_frames"} <= inference.detail.keys():
        # Unimodal errors: WVN's threshold made those frames' GMM masks (services.inference.confidence).
        targets["iou_gmm"]["note"] = (
            f"the GMM fell back to WVN's threshold on {inference.detail['gmm_fallbacks']} of the "
            f"{inference.detail['trained_frames']} frames inference served with trained weights (its last status)"
        )
    # The same IoU read online, where it also waits for the robot to reach each material.
    targets["iou_gmm_at_step_20_online"] = {
        "target": "(reported)",
        "measured": vision["iou_gmm_at_step_20_online"],
        "met": None,
    }
    rate_ok = {n: facts["rates_hz"][n] >= 0.9 * facts["rate_targets_hz"][n] for n in facts["rates_hz"]}
    targets["services_keep_rate"] = {
        "target": ">= 0.9 x table rate (services rated by an output: "
        f"{', '.join(s.name for s in SERVICES if s.rate_topic is not None)})",
        "measured": facts["rates_hz"],
        "met": all(rate_ok.values()),
    }
    report = {
        "facts": facts,
        "decoder_online_mae": scorer.decoder_mae(),
        "vision": vision,
        "graph": scorer.graph.model_dump(mode="json", exclude={"header"}) if scorer.graph else None,
        "training_steps": scorer.training[-1].step if scorer.training else 0,
        "weights_versions": sum(1 for v in scorer.weights_step if v > 0),  # seen (a resumed run skips some)
        "footholds_seen": scorer.footholds,
        "robot": scorer.robot,
        "other_robots_not_scored": sorted(scorer.other_robots),
        "scenarios": scenarios,
        "confidence_ablation": {**ablation.summary(), "curve": asdict(ablation)} if ablation else None,
        "targets": targets,
        "frames": [f.__dict__ for f in scorer.frames],
    }
    with replaced_on_success(out / "report.json") as tmp:
        tmp.write_text(json.dumps(_json_value(report), indent=1, allow_nan=False))
    _plot_iou(scorer, out / "iou_vs_step.png")
    _plot_decoder(scorer, out / "decoder_online.png")
    _plot_frames(scorer, out / "sample_frames.png")
    _plot_rates(facts, out / "service_rates.png")
    if ablation:
        plot_ablation(ablation, out / "confidence_ablation.png")
    with replaced_on_success(out / "report.md") as tmp:
        tmp.write_text(_markdown(report))
    return report


def _fmt(v) -> str:
    if v is None or isinstance(v, float):
        return three_decimals(v)
    if isinstance(v, dict):
        return ", ".join(f"{k} {_fmt(x)}" for k, x in v.items())
    return str(v)


def _markdown(report: dict) -> str:
    f = report["facts"]
    lines = [
        f"# ptp mission report: `{f['scenario']}` (seed {f['seed']})",
        "",
        f"{f['sim_seconds']:.0f} s simulated in {f['wall_seconds']:.0f} s wall (real-time factor "
        f"{f['real_time_factor']:.2f}); {report['training_steps']} learning steps, "
        f"{report['weights_versions']} weight versions, {report['footholds_seen']} foothold labels.",
        "",
        *[
            line
            for name, why in f.get("stages_failed", {}).items()
            for line in (f"**{name} failed** and is left out: `{why}`", "")
        ],
        *([f"**The mission stopped early**: {f['stopped_because']}.", ""] if f["stopped"] != "duration" else []),
        *(
            [f"**Could not start**: {', '.join(f['cannot_start'])} (their logs in `logs/`).", ""]
            if f.get("cannot_start") and f["stopped"] != "cannot_start"  # else the line above says it
            else []
        ),
        "## Targets",
        "",
        "| metric | target | measured | met |",
        "|---|---|---|---|",
    ]
    for name, t in report["targets"].items():
        met = {True: "yes", False: "**no**", None: "-"}[t["met"]]
        lines.append(f"| {name} | {t['target']} | {_fmt(t['measured'])} | {met} |")
    lines += [""] + [f"- {name}: {t['note']}" for name, t in report["targets"].items() if "note" in t]
    lines += [
        "",
        "## Vision (confidence mask and dense prediction)",
        "",
        "IoU: the confidence mask against the pixels of materials the robot had stood on (stable contact) "
        "before the frame. Dense friction error on confident terrain pixels: the paper's range-based error "
        "(WB (0, 0.2), GROUND (0.3, 1.0)), the absolute error against the truth (bounded below by the "
        "decoder's error, since vision learns the decoder's labels), against the mean decoder label "
        "of the pixel's material (what the visual network adds), and the appearance floor (the error "
        "of the best single friction per material over the mission, its median: what looks cannot tell apart).",
        "",
        "| metric | value |",
        "|---|---|",
    ]
    lines += [f"| {k} | {_fmt(v)} |" for k, v in report["vision"].items()]
    lines += ["", "![IoU vs learning step](iou_vs_step.png)", "", "![sample frames](sample_frames.png)", ""]
    if report["confidence_ablation"]:
        lines += _ablation_markdown(report["confidence_ablation"])
    lines += [
        "## Decoder, online against ground truth",
        "",
        "| parameter | overall | " + " | ".join(FOOT_NAMES) + " |",
        "|---|---|" + "---|" * len(FOOT_NAMES),
    ]
    for name, mae in report["decoder_online_mae"].items():
        lines.append(f"| {name} | {mae['overall']:.3f} | " + " | ".join(f"{mae[x]:.3f}" for x in FOOT_NAMES) + " |")
    lines += ["", "![decoder](decoder_online.png)", ""]
    if report["scenarios"]:
        lines += _scenario_markdown(report["scenarios"])
    lines += [
        "## Services",
        "",
        "| service | rate Hz | target Hz | latency p50 / p95 ms | restarts |",
        "|---|---|---|---|---|",
    ]
    for name, target in f["rate_targets_hz"].items():
        rate = f["rates_hz"].get(name)
        lat = f["latency_ms"].get(name)
        lat_s = f"{lat['p50']:.1f} / {lat['p95']:.1f}" if lat else "-"
        lines.append(f"| {name} | {_fmt(rate)} | {target:.1f} | {lat_s} | {f['restarts'].get(name, 0)} |")
    lines += ["", "![rates](service_rates.png)", ""]
    return "\n".join(lines) + "\n"


def _ablation_markdown(ablation: dict) -> list[str]:
    lines = [
        "## Confidence mask against the learning step, on a fixed dataset (paper `abl1`)",
        "",
        "A fresh visual network trained by the trainer's core on the Mission Graph the mission left, less "
        f"{HOLD_OUTS[ablation['hold_out']]} ({ablation['training_images']} images), every published weights "
        f"version scored on the {ablation['images']} held-out ones against the materials stood on that the training nodes "
        "label. Online (above) the IoU by step also waits for the robot to reach each material; here every "
        "one is labelled from step 0, as in the paper's dataset.",
        "",
        "| metric | value |",
        "|---|---|",
    ]
    lines += [f"| {k} | {_fmt(v)} |" for k, v in ablation.items() if k != "curve"]
    return lines + ["", "![abl1](confidence_ablation.png)", ""]


def _scenario_markdown(scenarios: dict) -> list[str]:
    lines = ["## Decoder scenarios (paper `tab:pred_error_real`, `realstiff`)", ""]
    for name, result in scenarios.items():
        lines += [f"### {name}", "", result.get("description", ""), "", "| scene | baseline | ours |", "|---|---|---|"]
        for scene, row in result["scene_error"].items():
            lines.append(
                f"| {scene} | {row['baseline_mean']:.2f} ± {row['baseline_std']:.2f} | {row['ours_mean']:.2f} ± {row['ours_std']:.2f} |"
            )
        lines += ["", f"![{name}]({result['plot']})", ""]
    return lines
