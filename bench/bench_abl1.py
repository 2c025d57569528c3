"""Figure abl1's target on the deterministic mission: the lockstep mission (every service core in
one process, stepped in simulation time) for 60 s of the outdoor scenario, then a fresh visual
network trained on the graph it left and scored on the held-out images at each learning step.

`make demo` measures the same on the real-time stack, whose first minute varies run to run.
"""

from __future__ import annotations

from evaluation.lockstep_mission import run_lockstep

SECONDS = 60.0
STEPS = 20


def run() -> list[tuple[str, str, str]]:
    _, ablation = run_lockstep(SECONDS, ablation_steps=STEPS)
    if ablation is None or ablation.steps[-1:] != [STEPS]:
        raise RuntimeError(f"the mission left no graph to score at step {STEPS}")
    s = ablation.summary()

    def reached(key: str) -> str:
        return f"step {s[key]}" if s[key] is not None else f"not by step {STEPS}"

    where = f"lockstep outdoor mission, {SECONDS:.0f} s, {ablation.images} held-out images"
    return [
        (
            f"abl1: GMM mask IoU at learning step {STEPS} ({where})",
            ">= 0.8",
            f"{ablation.iou_gmm[-1]:.3f} (>= 0.8 from {reached('first_step_gmm_iou_0.8')})",
        ),
        (
            f"abl1: WVN baseline mask IoU at learning step {STEPS}",
            "(report)",
            f"{ablation.iou_baseline[-1]:.3f} (>= 0.8: {reached('first_step_baseline_iou_0.8')})",
        ),
    ]
