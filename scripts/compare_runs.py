"""How far two Runs of the same scenario and seeds drive apart: made, say, on two MuJoCo
releases or two machines (the same seeds give the same Run only on the same release).

    .venv/bin/python scripts/compare_runs.py A.npz B.npz

Prints the MuJoCo release of each, the largest distance between their true positions (m)
and when, the final one, the largest roll / pitch / yaw differences (deg), and their
camera readings and landmarks seen.
"""

from __future__ import annotations

import numpy as np

from bench_common import Parser, run_main

from rover_testbed.errors import InputError
from rover_testbed.geometry import wrap_angle
from rover_testbed.run import load_run


def compare(a, b) -> dict:
    """The differences between Runs ``a`` and ``b`` (see the module doc); InputError if
    they are not of the same scenario, seeds and ticks."""
    if a.fingerprint != b.fingerprint:
        raise InputError("the two Runs are of different scenarios or seeds; compare Runs made with the same options")
    if a.truth_t.shape != b.truth_t.shape or not np.array_equal(a.truth_t, b.truth_t):
        raise InputError("the two Runs have different time steps; compare Runs of the same scenario")
    dist = np.linalg.norm(a.truth_pos - b.truth_pos, axis=1)
    i = int(np.argmax(dist))
    att = np.degrees(np.abs(wrap_angle(a.truth_euler - b.truth_euler))).max(axis=0)
    return {"mujoco": [r.extra.get("mujoco_version", "not recorded") for r in (a, b)],
            "position_diff_max_m": float(dist[i]), "at_s": float(a.truth_t[i]), "position_diff_final_m": float(dist[-1]),
            "attitude_diff_max_deg": att.tolist(), "readings": [len(a.cam_z), len(b.cam_z)],
            "landmarks_seen": [len(np.unique(r.cam_landmark)) for r in (a, b)]}


def main(argv=None):
    ap = Parser(doc=__doc__)
    ap.add_argument("a", help="a Run (.npz)")
    ap.add_argument("b", help="another Run of the same scenario and seeds")
    args = ap.parse_args(argv)
    d = compare(load_run(args.a), load_run(args.b))
    print(f"MuJoCo {d['mujoco'][0]} against {d['mujoco'][1]}")
    print(f"true position: up to {d['position_diff_max_m']:.4g} m apart (at t = {d['at_s']:.2f} s), "
          f"{d['position_diff_final_m']:.4g} m at the end")
    print("roll / pitch / yaw: up to " + " / ".join(f"{v:.3g}" for v in d["attitude_diff_max_deg"]) + " deg apart")
    print(f"camera readings {d['readings'][0]} and {d['readings'][1]}, "
          f"landmarks seen {d['landmarks_seen'][0]} and {d['landmarks_seen'][1]}")


if __name__ == "__main__":
    run_main(main)
