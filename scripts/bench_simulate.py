"""Benchmark: real-time factor of `simulate` on the paper scenario, against the physics
alone, and the cost of terrain occlusion (numpy segment sampling vs mujoco.mj_ray).

    .venv/bin/python scripts/bench_simulate.py [--repeat 3] [--scenario paper]

Reports ratios and per-call costs, never asserts on wall time.
"""

from __future__ import annotations

import time

import rover_testbed  # noqa: F401  first: single-threaded BLAS, as the CLI runs
import numpy as np

from bench_common import Parser, positive_int, run_main  # first: a MuJoCo that does not import is one line
import mujoco

from rover_testbed.config import load_scenario
from rover_testbed.sim.model import ModelIds, build_model
from rover_testbed.sim.simulate import build_world, place_rover, simulate


def physics_only(s, seconds):
    world = build_world(s)
    m = build_model(world.terrain, s.gravity_m_s2)
    d = mujoco.MjData(m)
    ids = ModelIds.of(m)
    place_rover(m, d, ids, world.terrain, world.path.points[0], 0.0)
    d.ctrl[ids.wheel_act] = [1.5, 1.5, 1.6, 1.6]
    n = int(seconds / m.opt.timestep)
    t0 = time.perf_counter()
    for _ in range(n):
        mujoco.mj_step(m, d)
    return seconds / (time.perf_counter() - t0)


def occlusion_costs(s, frames=50):
    """Per ``frames`` eye points on the path: numpy's cost per frame (s), mj_ray's per ray
    (s), their agreement (fraction) and the landmarks in range per frame; None for mj_ray's
    cost and the agreement when no landmark is in range (nothing to compare)."""
    world = build_world(s)
    m = build_model(world.terrain, s.gravity_m_s2)
    d = mujoco.MjData(m)
    ids = ModelIds.of(m)
    d.qpos[0:3] = [0, 0, 500]
    mujoco.mj_forward(m, d)
    m.geom_group[ids.terrain_geom] = 5
    group = np.array([0, 0, 0, 0, 0, 1], np.uint8)
    gid = np.zeros(1, np.int32)
    rng = np.random.default_rng(0)
    t_np = t_ray = 0.0
    agree = total = 0
    for _ in range(frames):
        xy = world.path.points[rng.integers(len(world.path.points))]
        eye = np.array([xy[0], xy[1], world.terrain.height_at(*xy) + 1.6])
        L = world.landmarks[np.linalg.norm(world.landmarks - eye, axis=1) <= s.camera.range_max_m]
        t0 = time.perf_counter()
        ours = world.terrain.line_of_sight(eye, L)
        t_np += time.perf_counter() - t0
        t0 = time.perf_counter()
        theirs = []
        for p in L:
            v = p - eye
            dist = mujoco.mj_ray(m, d, eye, v / np.linalg.norm(v), group, 1, -1, gid)
            theirs.append(dist < 0 or dist > np.linalg.norm(v) - 0.3)
        t_ray += time.perf_counter() - t0
        agree += int(np.sum(ours == np.array(theirs)))
        total += len(L)
    if not total:
        return t_np / frames, None, None, 0.0
    return t_np / frames, t_ray / total, agree / total, total / frames


def main(argv=None):
    ap = Parser(doc=__doc__)
    ap.add_argument("--repeat", type=positive_int, default=3, help="timings of each, the fastest kept (default: 3)")
    ap.add_argument("--scenario", default="paper", help="preset name or scenario .toml (default: paper)")
    args = ap.parse_args(argv)
    s = load_scenario(args.scenario)
    rtf = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        run = simulate(s)
        rtf.append(s.duration_s / (time.perf_counter() - t0))
    phys = physics_only(s, 100.0)
    per_frame, per_ray, agree, n_mean = occlusion_costs(s)
    print(f"scenario {s.name}: {s.duration_s:.0f} s, {len(run.landmarks)} landmarks, {len(run.cam_t)} camera frames")
    print(f"simulate (physics + sensors + occlusion): {np.median(rtf):.0f}x real time (median of {args.repeat}; "
          f"min {min(rtf):.0f}x, max {max(rtf):.0f}x)")
    print(f"physics alone:                            {phys:.0f}x real time")
    print(f"occlusion, numpy segment sampling:        {per_frame * 1e3:.2f} ms per frame (landmarks within range, {n_mean:.0f} on average)")
    if per_ray is None:
        print("occlusion, mujoco.mj_ray:                 not timed: no landmark within the camera's range")
        return
    print(f"occlusion, mujoco.mj_ray:                 {per_ray * 1e3:.3f} ms per ray "
          f"({per_ray * n_mean * 1e3:.1f} ms per frame, {per_ray * n_mean / per_frame:.2f} of numpy's cost); "
          f"agreement {100 * agree:.2f}%")


if __name__ == "__main__":
    run_main(main)
