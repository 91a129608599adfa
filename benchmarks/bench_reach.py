"""Batched inverse kinematics of 10,000 candidate base poses (after compilation), printed as a table.

Run: .venv/bin/python benchmarks/bench_reach.py [--robot configs/robots/anymal_like.toml] [--poses 10000]
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import jax
import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default=str(ROOT / "configs/robots/anymal_like.toml"))
    ap.add_argument("--poses", type=int, default=10000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    from peeropt import Robot, load_robot

    CHUNK, IK_STEPS = Robot.ik_chunk, Robot.ik_steps

    t = time.perf_counter()
    robot = load_robot(args.robot)
    t_load = time.perf_counter() - t  # model, MJX transfer, IK compilation, nominal stance

    rc = robot.config.reach
    rng = np.random.default_rng(rc.seed)
    half = np.concatenate([rc.offset_range, np.radians(rc.rpy_range_deg)])
    T_world_base = robot.base_poses(rng.uniform(-half, half, size=(args.poses, 6)))
    times = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        res = robot.solve_ik(T_world_base)
        jax.block_until_ready(res.feasible)
        times.append(time.perf_counter() - t)
    best = min(times)
    feasible = float(np.mean(np.asarray(res.feasible)))
    rows = [
        ("robot", robot.config.name),
        ("machine", f"{platform.machine()}, {os.cpu_count()} CPU cores, jax {jax.__version__}"),
        ("poses", f"{args.poses} (chunks of {CHUNK}, {IK_STEPS} LM steps)"),
        ("load + compile", f"{t_load:.1f} s"),
        (f"IK, best of {args.repeats}", f"{best:.2f} s ({1e6 * best / args.poses:.0f} us/pose)"),
        ("IK, all runs", ", ".join(f"{x:.2f}" for x in times) + " s"),
        ("feasible", f"{100 * feasible:.1f} %"),
    ]
    w = max(len(k) for k, _ in rows)
    print(f"| {'quantity':<{w}} | value |")
    print(f"|{'-' * (w + 2)}|-------|")
    for k, v in rows:
        print(f"| {k:<{w}} | {v} |")


if __name__ == "__main__":
    main()
