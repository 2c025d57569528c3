"""Model cards: a short markdown file next to each shipped checkpoint."""

from __future__ import annotations

import json
from pathlib import Path


def _command(run: dict, dataset_hours: float) -> str:
    """The run's command; where the dataset has grown since, with the budget that gives that run's data
    (the first hours in seed order are the episodes the smaller dataset held)."""
    command = run["command"]
    if "--max-train-hours" not in command and run["train_hours"] < dataset_hours:
        command += f" --max-train-hours {run['train_hours']:g}"
    return command


def _reproduce(card: dict) -> list[str]:
    runs, hours = card["runs"], card["data"]["train_hours"]
    if len(runs) == 1:
        return [f"    {_command(runs[0], hours)}"]
    lines = ["Runs in order, each resuming the one before (from its `last.pt`):", ""]
    for run in runs:
        lines.append(
            f"    {_command(run, hours)}   # {run['train_hours']} h of training data, from epoch {run['from_epoch']}"
        )
    return lines


def write_card(checkpoint: Path, card: dict, test_metrics: dict | None = None) -> Path:
    """``<checkpoint>.md``: data, seeds, command and metrics; test metrics once evaluated."""
    path = Path(checkpoint).with_suffix(".md")
    lines = [
        f"# Physical decoder: `{card['model']}`",
        "",
        f"Checkpoint `{Path(checkpoint).name}` (paper Sec. III-A; trained by `services/decoder/train.py`).",
        "",
        "## Reproduce",
        "",
        *_reproduce(card),
        "",
        "## Data",
        "",
        "```json",
        json.dumps(card["data"], indent=1),
        "```",
        "",
        "## Training",
        "",
        "```json",
        json.dumps(card["training"], indent=1),
        "```",
        "",
        "## Validation (best epoch)",
        "",
        "```json",
        json.dumps(card["validation"], indent=1),
        "```",
        "",
        f"Learning curve: `{card['model']}_training.png`.",
    ]
    if test_metrics:
        lines += ["", "## Test split (`make eval-decoder`)", "", "```json", json.dumps(test_metrics, indent=1), "```"]
    path.write_text("\n".join(lines) + "\n")
    return path
