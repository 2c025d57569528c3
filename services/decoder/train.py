"""Train one decoder network: ``python -m services.decoder.train --model friction|stiffness|baseline``.

Batch 64, Adam (lr 1e-3, weight decay 1e-5), up to 100 epochs with early stopping on a flat
validation loss. Inputs and labels are normalised by running statistics updated while the data
is ingested: the first epoch of a run ingests the episodes not ingested before (all of them at
first; those a grown dataset added, on resuming). The loss is weighted by label-interval
frequency. A checkpoint is written every epoch (``<out>/last.pt``) and a rerun of the same
command resumes from it, with a fresh patience and, after its first epoch, its best validation
loss scored anew under its own loss weights and label statistics.
The best epoch is exported to ``models/decoder/<model>.pt`` with a model card.
"""

from __future__ import annotations

import argparse
import copy
import json
import shlex
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from services.decoder.dataset import (
    DATASET_ROOT,
    LABEL_FIELDS,
    WindowSet,
    height_pattern,
    label_weights,
    load_split,
    manifest,
    require_episodes,
)
from services.decoder.model_card import write_card
from services.decoder.physical_decoder import MODEL_CLASSES, Checkpoint, DecoderConfig
from services.decoder.report_figures import plot_training_curve
from shared.argument_types import bounded
from shared.atomic_file import write_replacing

KIND = {"friction": "twin", "stiffness": "twin", "baseline": "baseline"}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m services.decoder.train", description=__doc__.splitlines()[0])
    p.add_argument("--model", choices=sorted(KIND), required=True)
    p.add_argument("--data", type=Path, default=DATASET_ROOT)
    p.add_argument("--out", type=Path, help="run folder (default runs/decoder/<model>)")
    p.add_argument("--export", type=Path, help="exported checkpoint (default models/decoder/<model>.pt)")
    p.add_argument("--no-export", action="store_true")
    p.add_argument("--epochs", type=bounded(1, whole=True), default=100)
    p.add_argument("--batch", type=bounded(1, whole=True), default=64)
    p.add_argument("--lr", type=bounded(0, above=True), default=1e-3)
    p.add_argument("--weight-decay", type=bounded(0), default=1e-5)
    p.add_argument(
        "--huber-beta", type=bounded(0, above=True), default=0.1, help="smooth-L1 knee in normalised label units"
    )
    p.add_argument(
        "--stride",
        type=bounded(1, whole=True),
        default=10,
        help="an epoch visits every stride-th window (random offset)",
    )
    p.add_argument("--val-stride", type=bounded(1, whole=True), default=25)
    p.add_argument(
        "--patience", type=bounded(1, whole=True), default=8, help="epochs without a val improvement before stopping"
    )
    p.add_argument("--min-delta", type=bounded(0), default=0.005, help="relative val-loss improvement that counts")
    p.add_argument(
        "--max-train-hours",
        type=bounded(0, above=True),
        help="use only the first N sim-hours of train (learning curve)",
    )
    p.add_argument("--max-minutes", type=bounded(0), help="stop after the epoch that passes this wall time")
    p.add_argument("--history", type=bounded(1, whole=True), default=50)
    p.add_argument("--hidden", type=bounded(1, whole=True), default=100)
    p.add_argument("--seed", type=bounded(0, 2**32 - 1, whole=True), default=0)
    p.add_argument("--threads", type=bounded(1, whole=True), default=1)
    p.add_argument("--fresh", action="store_true", help="ignore an existing last.pt")
    args = p.parse_args(argv)
    require_episodes(p, args.data, ("train", "val"))
    args.out = args.out or Path("runs/decoder") / args.model
    args.export = args.export or Path("models/decoder") / f"{args.model}.pt"
    return args


def batch_tensors(windows: WindowSet, ends: np.ndarray):
    p, g, v, y = windows.batch(ends)
    return torch.from_numpy(p), torch.from_numpy(g), torch.from_numpy(v), torch.from_numpy(y)


class WeightedLoss:
    """Interval-frequency-weighted smooth L1 on normalised labels. The paper names no loss; the
    targets are judged by MAE, which L1 minimises, and the quadratic knee (beta) keeps the
    gradient smooth near zero error."""

    def __init__(self, target: str, labels: np.ndarray, beta: float):
        self.groups = label_weights(target, labels)
        self.beta = beta

    def weights(self, labels: torch.Tensor) -> torch.Tensor:
        y = labels.numpy()
        return torch.from_numpy(np.concatenate([w(y[:, 4 * i : 4 * i + 4]) for i, w in enumerate(self.groups)], axis=1))

    def __call__(self, label_norm, prediction: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        """The loss of `prediction`, labels normalised by `label_norm`, against `labels`."""
        target = label_norm.normalize(labels)
        per = F.smooth_l1_loss(prediction, target, reduction="none", beta=self.beta)
        return (self.weights(labels) * per).mean()


@torch.no_grad()
def validate(
    model, loss_fn: WeightedLoss, windows: WindowSet, ends: np.ndarray, target: str, scale=None, batch: int = 512
) -> dict:
    """Validation loss and MAE. The loss is in the label units of `scale` (a RunningNorm; the
    model's own by default), so that models of other label statistics compare."""
    model.eval()
    scale = model.label_norm if scale is None else scale
    total, errors = 0.0, []
    for i in range(0, len(ends), batch):
        p, g, v, y = batch_tensors(windows, ends[i : i + batch])
        estimate = model.label_norm.denormalize(model(p, g, v)["normalized"])
        total += float(loss_fn(scale, scale.normalize(estimate), y)) * len(y)
        errors.append((estimate - y).abs().numpy())
    err = np.concatenate(errors)
    metrics = {"val_loss": total / len(ends)}
    for i, name in enumerate(LABEL_FIELDS[target]):
        metrics[f"val_mae_{name.removeprefix('gt_')}"] = float(err[:, 4 * i : 4 * i + 4].mean())
    model.train()
    return metrics


def train(args: argparse.Namespace) -> dict:
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    train_set = WindowSet(load_split(args.data, "train", args.max_train_hours), args.history, args.model)
    val_set = WindowSet(load_split(args.data, "val"), args.history, args.model)
    pattern = height_pattern(train_set.episodes + val_set.episodes)  # before training: mixed data fails now
    print(
        f"[{args.model}] train {train_set.hours:.2f} h ({len(train_set)} steps), val {val_set.hours:.2f} h",
        file=sys.stderr,
    )
    cfg = DecoderConfig(
        proprio_dim=train_set.proprio.shape[1],
        extero_dim=train_set.extero.shape[1],
        outputs=train_set.labels.shape[1],
        history=args.history,
        hidden=args.hidden,
    )
    torch.manual_seed(args.seed)
    model = MODEL_CLASSES[KIND[args.model]](cfg)
    optimizer = torch.optim.Adam(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    loss_fn = WeightedLoss(args.model, train_set.labels, args.huber_beta)
    val_ends = val_set.ends(args.val_stride)
    rng = np.random.default_rng(args.seed)
    state = {
        "epoch": 0,
        "history": [],
        "best_val": float("inf"),
        "best_epoch": -1,
        "best_state": None,
        "best_history": None,  # the best epoch's metrics (its loss rescored when a resumed run rescores it)
        "best_statistics_hours": None,  # the hours its normalisation statistics had ingested
        "runs": [],
        "ingested": {},  # the episodes the normalisation statistics were updated with: name -> hours
    }
    last = args.out / "last.pt"
    if last.exists() and not args.fresh:
        saved = torch.load(last, map_location="cpu", weights_only=False)
        model.load_state_dict(saved["model"])
        optimizer.load_state_dict(saved["optimizer"])
        # The learning rate is this run's: a resumed run may go on at a lower one (--lr).
        for group in optimizer.param_groups:
            group["lr"] = args.lr
        rng.bit_generator.state = saved["rng"]
        torch.set_rng_state(saved["torch_rng"])
        state = saved["state"]
        print(f"[{args.model}] resumed after epoch {state['epoch']}", file=sys.stderr)
        _resume(state, args.model)
    state["runs"].append(
        {"command": _command(), "train_hours": round(train_set.hours, 3), "from_epoch": state["epoch"], "lr": args.lr}
    )
    to_ingest = np.array([e.name not in state["ingested"] for e in train_set.episodes])
    rescore = state["best_state"] is not None  # the best so far, once this run's statistics are final
    if to_ingest.any() and state["epoch"] > 0:
        print(f"[{args.model}] statistics ingest {int(to_ingest.sum())} new episodes", file=sys.stderr)
    started = time.monotonic()
    while state["epoch"] < args.epochs:
        epoch = state["epoch"]
        t0 = time.monotonic()
        ends = rng.permutation(train_set.ends(args.stride, int(rng.integers(args.stride))))
        n_batches = len(ends) // args.batch
        running = 0.0
        model.train()
        for b in range(n_batches):
            rows = ends[b * args.batch : (b + 1) * args.batch]
            p, g, v, y = batch_tensors(train_set, rows)
            if to_ingest.any():  # the run's first pass ingests new data: running statistics follow it
                new = torch.from_numpy(to_ingest[train_set.episode_of(rows)])
                model.update_statistics(p[new], g[new], y[new])
            loss = loss_fn(model.label_norm, model(p, g, v)["normalized"], y)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            running += float(loss.detach())
            if (b + 1) % 100 == 0 or b + 1 == n_batches:
                rate = (b + 1) * args.batch / (time.monotonic() - t0)
                print(
                    f"\r[{args.model}] epoch {epoch + 1}/{args.epochs} batch {b + 1}/{n_batches} "
                    f"loss {running / (b + 1):.4f} ({rate:.0f} windows/s)",
                    end="",
                    file=sys.stderr,
                )
        print(file=sys.stderr)
        state["ingested"].update({e.name: e.steps * e.dt / 3600.0 for e in train_set.episodes})
        to_ingest[:] = False
        if rescore:
            # Under this run's loss weights and label statistics, as every epoch of it is scored.
            best = copy.deepcopy(model)
            best.load_state_dict(state["best_state"])
            state["best_val"] = validate(best, loss_fn, val_set, val_ends, args.model, model.label_norm)["val_loss"]
            state["best_history"] = {**state["best_history"], "val_loss": state["best_val"]}
            rescore = False
        metrics = validate(model, loss_fn, val_set, val_ends, args.model)
        metrics.update(
            epoch=epoch + 1,
            train_loss=running / max(n_batches, 1),
            seconds=time.monotonic() - t0,
            windows=n_batches * args.batch,
        )
        state["history"].append(metrics)
        improved = metrics["val_loss"] < state["best_val"] * (1.0 - args.min_delta)
        if metrics["val_loss"] < state["best_val"]:
            state["best_val"], state["best_epoch"] = metrics["val_loss"], epoch + 1
            state["best_state"] = {k: t.clone() for k, t in model.state_dict().items()}
            # What the card says of the exported network: its own statistics and validation.
            state["best_history"] = metrics
            state["best_statistics_hours"] = sum(state["ingested"].values())
        if improved:
            state["since_improved"] = 0
        else:
            state["since_improved"] = state.get("since_improved", 0) + 1
        state["epoch"] = epoch + 1
        checkpoint = {
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "rng": rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "state": state,
            "config": cfg.to_dict(),
        }
        write_replacing(last, partial(torch.save, checkpoint))
        print(
            json.dumps(
                {"model": args.model, **{k: round(v, 5) if isinstance(v, float) else v for k, v in metrics.items()}}
            ),
            flush=True,
        )
        plot_training_curve(state["history"], args.out / "curve.png", args.model)
        if state["since_improved"] >= args.patience:
            print(f"[{args.model}] validation flat for {args.patience} epochs: stopping", file=sys.stderr)
            break
        if args.max_minutes is not None and (time.monotonic() - started) / 60.0 > args.max_minutes:
            print(f"[{args.model}] wall-time budget of {args.max_minutes} min reached: stopping", file=sys.stderr)
            break
    result = {
        "config": cfg,
        "state": state,
        "train_hours": train_set.hours,
        "statistics_hours": state["best_statistics_hours"],
        "val_hours": val_set.hours,
        "train_seeds": sorted({e.seed for e in train_set.episodes}),
        "val_seeds": sorted({e.seed for e in val_set.episodes}),
        "height_pattern": pattern,
    }
    if not args.no_export:
        export(args, result)
    return result


def _resume(state: dict, model_name: str) -> None:
    """Make a resumed run's stopping rule its own: the run gets the full patience (its best so far
    is scored anew after its first epoch, under its own loss weights and label statistics)."""
    state["since_improved"] = 0
    if not isinstance(state.get("ingested"), dict):  # a checkpoint from before the record: which episodes is unknown
        print(
            f"[{model_name}] the checkpoint does not say which episodes its statistics ingested: "
            "this run ingests all (those ingested before count twice)",
            file=sys.stderr,
        )
        state["ingested"] = {}
    if state["best_state"] is not None and "best_history" not in state:  # likewise: the best's metrics as scored
        state["best_history"] = state["history"][state["best_epoch"] - 1]
        state["best_statistics_hours"] = None


def _command() -> str:
    return "python -m services.decoder.train " + " ".join(shlex.quote(a) for a in sys.argv[1:])


def export(args: argparse.Namespace, result: dict) -> None:
    state = result["state"]
    best = state["best_history"]
    card = {
        "model": args.model,
        # Every run that led here, in order; a resumed run continues the one before it.
        "runs": state["runs"],
        "data": {
            "root": str(args.data),
            "train_hours": round(result["train_hours"], 3),
            # What the exported network's normalisation had ingested (None: not recorded).
            "statistics_hours": None if result["statistics_hours"] is None else round(result["statistics_hours"], 3),
            "val_hours": round(result["val_hours"], 3),
            "train_seeds": result["train_seeds"],
            "val_seeds": result["val_seeds"],
            "dataset_command": manifest(args.data).get("command", ""),
        },
        "training": {
            "seed": args.seed,
            "epochs_run": state["epoch"],
            "best_epoch": state["best_epoch"],
            "batch": args.batch,
            "lr": args.lr,
            "weight_decay": args.weight_decay,
            "stride": args.stride,
            "stopped": "early stop (flat validation)"
            if state.get("since_improved", 0) >= args.patience
            else ("epoch limit" if state["epoch"] >= args.epochs else "wall-time budget"),
        },
        "validation": {k: round(v, 5) for k, v in best.items() if k.startswith("val_")},
    }
    args.export.parent.mkdir(parents=True, exist_ok=True)
    pattern = result["height_pattern"]
    Checkpoint(
        args.model,
        KIND[args.model],
        result["config"],
        state["best_state"],
        card,
        None if pattern is None else pattern.tolist(),
    ).save(args.export)
    plot_training_curve(state["history"], args.export.with_name(f"{args.model}_training.png"), args.model)
    write_card(args.export, card)
    print(f"[{args.model}] exported {args.export}", file=sys.stderr)


def main(argv: list[str] | None = None) -> None:
    train(parse_args(argv))


if __name__ == "__main__":
    main()
