"""Benchmark: how much a Rerun recording slows a run, and how big the recording is.

    .venv/bin/python scripts/bench_recording.py [--duration 400] [--filters ekf] [--repeat 1]
                                                [--camera-images]

Times, on the paper scenario (200 landmarks):

* ``simulate`` + the filters, with nothing recorded (the baseline);
* the same plus ``record(...)`` of the Run and Estimates to an ``.rrd`` file (offline);
* ``simulate`` with a :class:`LiveLogger` on its tick hook (live streaming into a file);

and prints the ratios and the size of the ``.rrd``. Reports, never asserts.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

from bench_common import Parser, positive_int, run_main

from rover_testbed.config import load_scenario
from rover_testbed.sim.simulate import simulate
from rover_testbed.slam import run_filter
from rover_testbed.viz import recording as vr
from rover_testbed.viz.camera_images import check_egl
from rover_testbed.viz.live import simulate_live


def best(fn, repeat):
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def main(argv=None) -> None:
    from rover_testbed.cli.options import parse_filters, validated

    ap = Parser(doc=__doc__)
    ap.add_argument("--duration", type=float, default=400.0, help="simulated seconds (default 400, the paper's run)")
    ap.add_argument("--filters", default="ekf", help="comma-separated filters to run, as the command line takes them "
                                                     "(default: ekf)")
    ap.add_argument("--repeat", type=positive_int, default=1, help="best of N timings")
    ap.add_argument("--camera-images", action="store_true", help="also render the mast camera (needs EGL)")
    args = ap.parse_args(argv)
    args.filters = parse_filters(args.filters)  # one line on a bad name, before any work

    s = load_scenario("paper")
    s.duration_s = args.duration
    s = validated(s, args)  # before any work; a bad option named as typed
    if args.camera_images:
        check_egl()  # no EGL: said before any work
    tmp = Path(tempfile.mkdtemp(prefix="bench_recording."))
    try:
        _bench(args, s, tmp)
    except BaseException:  # the files of a benchmark that did not finish are not kept
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _bench(args, s, tmp: Path) -> None:

    def baseline():
        run = simulate(s)
        return run, [run_filter(run, f) for f in args.filters]

    t_base, (run, ests) = best(baseline, args.repeat)
    rrd = tmp / "run.rrd"

    def with_recording():
        r, e = baseline()
        vr.record(r, e, rrd, camera_images=args.camera_images)

    t_rec, _ = best(with_recording, args.repeat)
    t_log, _ = best(lambda: vr.record(run, ests, rrd, camera_images=args.camera_images), args.repeat)
    size = rrd.stat().st_size

    t_sim, _ = best(lambda: simulate(s), args.repeat)
    live_rrd = tmp / "live.rrd"

    def live():
        rec = vr.new_recording()
        rec.save(str(live_rrd))
        simulate_live(rec, s)
        rec.flush()
        rec.disconnect()

    t_live, _ = best(live, args.repeat)

    n_ell = sum(len(e.landmark_ids) for e in ests)
    print(f"paper scenario, {args.duration:.0f} s, {len(run.landmarks)} landmarks, filters: {', '.join(args.filters)}"
          f"{', camera images' if args.camera_images else ''}")
    print(f"  simulate + filters                 {t_base:8.2f} s")
    print(f"  simulate + filters + record(.rrd)  {t_rec:8.2f} s   ratio {t_rec / t_base:6.3f}")
    print(f"  record(.rrd) alone                 {t_log:8.2f} s   ({100 * t_log / t_base:.1f} % of the run)")
    print(f"  simulate                           {t_sim:8.2f} s")
    print(f"  simulate + LiveLogger (5 Hz)       {t_live:8.2f} s   ratio {t_live / t_sim:6.3f}")
    print(f"  recording size                     {size / 1e6:8.2f} MB  ({len(run.cam_t)} camera frames, "
          f"{n_ell} final landmark ellipsoids, {len(run.truth_t)} truth ticks)")
    print(f"  files in {tmp}")


if __name__ == "__main__":
    run_main(main)
