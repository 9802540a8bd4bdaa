"""Per-frame cost of the simulator: CPU and wall seconds per stereo frame, and per flow field.

    python benchmarks/sim_profiles.py [--width 640 --height 448 --frames 10]

Prints one row per profile. CPU time (process_time) is the better figure on a shared machine.
"""

from __future__ import annotations

import argparse
import time

from islam_gtsam.config import SimConfig
from islam_gtsam.sim.synth import frame_flow, make_plan, render_frame


def time_profile(sim: SimConfig, frames: int, seed: int = 0) -> dict[str, float]:
    """Average CPU / wall seconds of render_frame and frame_flow over `frames` frames spread over the sequence."""
    plan = make_plan(sim, seed)
    n = len(plan.frame_t_ns) - 1
    ks = list(range(0, n, max(1, n // frames)))[:frames]
    c0, w0 = time.process_time(), time.perf_counter()
    depths = [render_frame(plan, k).depth0 for k in ks]
    c1, w1 = time.process_time(), time.perf_counter()
    for k, depth in zip(ks, depths):
        frame_flow(plan, k, depth)
    c2 = time.process_time()
    return {
        "frames": len(ks),
        "cpu_s": (c1 - c0) / len(ks),
        "wall_s": (w1 - w0) / len(ks),
        "flow_cpu_s": (c2 - c1) / len(ks),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=448)
    parser.add_argument("--frames", type=int, default=10)
    args = parser.parse_args()
    print(f"{'profile':28s} {'CPU s/frame':>12s} {'wall s/frame':>13s} {'flow CPU s':>11s}")
    for name, sim in (
        ("room, euroc camera", SimConfig(profile="room", camera="euroc")),
        ("street, kitti camera", SimConfig(profile="street", camera="kitti")),
    ):
        sim = SimConfig(**{**sim.__dict__, "width_px": args.width, "height_px": args.height, "duration_s": 20.0})
        r = time_profile(sim, args.frames)
        print(f"{name:28s} {r['cpu_s']:12.3f} {r['wall_s']:13.3f} {r['flow_cpu_s']:11.3f}")


if __name__ == "__main__":
    main()
