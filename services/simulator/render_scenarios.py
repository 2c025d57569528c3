"""Write PNGs of what the robot sees and an overview of each scenario.

    python -m services.simulator.render_scenarios --out runs/scenarios

Per scenario: `<name>_onboard.png` (the onboard frame), `<name>_overview.png` (the terrain from
above with the robot), `<name>_robot.png` (a close-up of the robot) and
`<name>_truth.png` (onboard frame, material ids, friction, stiffness, depth side by side).
"""

from __future__ import annotations

import argparse
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.image
import matplotlib.pyplot as plt
import numpy as np

from services.simulator import onboard_camera
from services.simulator.materials import MATERIALS
from services.simulator.scenarios import SCENARIOS
from services.simulator.simulation import CONTROL_DT, Simulation


def render(scenario: str, seed: int, walk_s: float, out: str, size: int) -> list[str]:
    sim = Simulation(scenario, seed, visual=True)
    for _ in range(int(walk_s / CONTROL_DT)):
        sim.step()
    cap = sim.capture(size, size)
    sim.robot.set_visible(True)  # the views from outside show the robot
    x0, y0, x1, y1 = sim.scenario.layout.bounds
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
    extent = max(x1 - x0, y1 - y0)
    eye = centre + np.array([0.0, -0.75 * extent, 0.85 * extent])
    overview = onboard_camera.capture(
        sim.client, onboard_camera.Intrinsics.from_fov(800, 600, 55.0), onboard_camera.look_at(eye, centre)
    )
    close_eye = sim.state.position + np.array([-1.2, -1.2, 0.9])
    closeup = onboard_camera.capture(
        sim.client,
        onboard_camera.Intrinsics.from_fov(400, 300, 60.0),
        onboard_camera.look_at(close_eye, sim.state.position),
    )
    friction, stiffness, material = sim.terrain.labels_of_bodies(cap.body_ids)
    sim.close()

    paths = [os.path.join(out, f"{scenario}_{kind}.png") for kind in ("onboard", "overview", "robot", "truth")]
    matplotlib.image.imsave(paths[0], cap.rgb)
    matplotlib.image.imsave(paths[1], overview.rgb)
    matplotlib.image.imsave(paths[2], closeup.rgb)
    fig, ax = plt.subplots(1, 5, figsize=(17, 3.6))
    panels = [
        (cap.rgb, "onboard RGB", {}),
        (
            np.ma.masked_less(material, 0),
            "material id (blank = scenery/sky)",
            {"cmap": "tab20", "vmin": 0, "vmax": len(MATERIALS) - 1},
        ),
        (friction, "friction", {"cmap": "viridis", "vmin": 0, "vmax": 1}),
        (stiffness, "stiffness", {"cmap": "magma", "vmin": 1, "vmax": 10}),
        (np.minimum(cap.depth, 15), "depth m", {"cmap": "gray"}),
    ]
    for a, (img, title, kw) in zip(ax, panels, strict=True):
        im = a.imshow(img, **kw)
        a.set_title(title)
        a.axis("off")
        if kw:
            fig.colorbar(im, ax=a, fraction=0.046)
    present = sorted({int(m) for m in np.unique(material) if m >= 0})
    fig.suptitle(
        f"{scenario} (seed {seed}) at t = {walk_s:.0f} s; materials in view: "
        + ", ".join(MATERIALS[m].name for m in present)
    )
    fig.tight_layout()
    fig.savefig(paths[3], dpi=80)
    plt.close(fig)
    return paths


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="runs/scenarios")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--walk-seconds", type=float, default=6.0, help="simulated walk before the pictures")
    p.add_argument("--size", type=int, default=224, help="onboard image side, px")
    p.add_argument("--scenarios", nargs="*", default=list(SCENARIOS), choices=list(SCENARIOS))
    args = p.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    for name in args.scenarios:
        for path in render(name, args.seed, args.walk_seconds, args.out, args.size):
            print(path)


if __name__ == "__main__":
    main()
