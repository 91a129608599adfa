"""Figure 7: the robot's reachable camera region, the reference motions inside it and an optimised plan."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.common import FIGURES, REPO, load_config, save_json  # noqa: E402


def run(config: dict, out_dir: Path = FIGURES) -> dict:
    from peeropt import describe_reach, load_robot, load_scene, plan, reach_figure

    robot = load_robot(REPO / config["robot"])
    desc = describe_reach(robot, samples=int(config["reach_samples"]), seed=int(config["seed"]), progress=True)
    p = plan(load_scene(REPO / config["scene"]), robot, samples=int(config["samples"]),
             objective=config["objective"], grid=tuple(config["grid"]), width=int(config["plan_width"]),
             progress=True)
    offsets = np.asarray(p.motion.T_start_camera.translation)
    out_dir = Path(out_dir)
    reach_figure(robot, desc, out_dir / config["output"], force=True, plan_offsets=offsets,
                 plan_label=f"{config['objective']} plan")
    mp = desc["motion_plane"]
    refs = desc["reference_motions"]
    numbers = {
        "motion-plane extent x (cm)": 100 * mp["extent_x"],
        "motion-plane extent y (cm)": 100 * mp["extent_y"],
        **{f"largest {k} aperture (cm)": 100 * v["max_aperture"] for k, v in refs.items()},
        "plan poses reachable": int(np.sum(p.feasible)),
        "plan duration (s)": float(p.duration),
    }
    save_json({"reach": desc, "plan_offsets_m": offsets.tolist(), "key_numbers": numbers},
              out_dir / (Path(config["output"]).stem + ".json"))
    return {"figure": config["output"], "key_numbers": numbers}


if __name__ == "__main__":
    print(run(load_config(sys.argv[1] if len(sys.argv) > 1 else "reach")))
