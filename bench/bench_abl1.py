"""Figure abl1's target on the deterministic mission: the lockstep mission (every service core in
one process, stepped in simulation time) for 60 s of the outdoor scenario, then a fresh visual
network trained on the graph it left and scored on the held-out images at each learning step.

`make demo` measures the same on the real-time stack, whose first minute varies run to run.
"""

from __future__ import annotations

from evaluation.lockstep_mission import run_lockstep
from evaluation.mission_report import TARGETS

SECONDS = 60.0
STEPS = 20


def run() -> list[tuple[str, str, str]]:
    _, ablation = run_lockstep(SECONDS, ablation_steps=STEPS)
    gmm, baseline = (None, None) if ablation is None else (ablation.at_step(STEPS), ablation.at_step(STEPS, "baseline"))
    if gmm is None:
        raise RuntimeError(f"the mission left no graph to score at step {STEPS}")
    op, level = TARGETS["iou_gmm_at_step_20"]

    def reached(which: str) -> str:
        step = ablation.step_staying_at(level, which)
        return f"step {step}" if step is not None else f"not staying there by step {STEPS}"

    where = f"lockstep outdoor mission, {SECONDS:.0f} s, {ablation.images} held-out images"
    return [
        (
            f"abl1: GMM mask IoU at learning step {STEPS} ({where})",
            f"{op} {level}",
            f"{gmm:.3f} ({op} {level} from {reached('gmm')})",
        ),
        (
            f"abl1: WVN baseline mask IoU at learning step {STEPS}",
            "(report)",
            f"{baseline:.3f} ({op} {level}: {reached('baseline')})",
        ),
    ]
