"""The simulator's renderer: old (numpy, one box at a time) vs new (compiled caster), and `synth --jobs`.

Parts:
- speed: seconds per stereo frame (left + right render and the conversion to 8-bit images, as
  `render_frame` does), old and new renderer on the same frames in one process, runs interleaved
  (old, new, old, new, ...): room profile at 640x448 (EuRoC camera) and street profile at 640x192
  (KITTI camera). CPU seconds of this process (what one idle core needs) and wall seconds, min
  and median over the repeats.
- equal: old vs new images along real trajectories, EuRoC MH_01 (room world, 640x448) and
  KITTI 00 (street world, 640x192): PSNR of the float images and of the 8-bit images, pixels whose
  8-bit value differs, depth difference where both hit, pixels hit by only one.
- jobs: `synthesize` of a short room sequence at 640x448 with jobs=1 and jobs=2 into fresh
  folders (the whole command's work: plan, worker start-up, render, PNG writes), interleaved
  repeats; wall seconds and whether the outputs are byte-identical.
- embree: intersection only with Embree 4 (the `embreex` bindings, if installed: 12 triangles a
  box, one rtcIntersect per ray) against the whole new render, same rays.

Usage:
    OMP_NUM_THREADS=1 python benchmarks/simulator.py [--part speed|equal|jobs|embree|all]
        [--frames 6] [--repeats 3]
The machine's load average is printed with each table: on a shared machine wall times include
waiting for other jobs; CPU times do not (but still feel cache and memory contention).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from islam_gtsam.config import SimConfig
from islam_gtsam.sim import synth
from islam_gtsam.sim.render import pixel_rays, render

DATA = Path(os.environ.get("ISLAM_DATA", ROOT.parent / "shared" / "data"))


def _load_reference():
    spec = importlib.util.spec_from_file_location(
        "render_numpy_reference", ROOT / "benchmarks" / "render_numpy_reference.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


OLD = _load_reference()


def _load() -> str:
    return "load average " + " ".join(f"{x:.1f}" for x in os.getloadavg())


def _renderers(plan: synth.SynthPlan):
    rays = pixel_rays(plan.render_cam)
    return {
        "old (numpy)": lambda T: OLD.render(plan.world, plan.textures, plan.render_cam, T, rays),
        "new (compiled)": lambda T: render(plan.world, plan.textures, plan.render_cam, T),
    }


def stereo_frame(plan: synth.SynthPlan, k: int, render_fn) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """render_frame's work for plan k with `render_fn` (no supersampling or motion blur): 8-bit left, right + depths."""
    T0 = plan.T_world_cam0(plan.frame_t_ns[k])[0]
    left, right = render_fn(T0), render_fn(T0 @ plan.T_cam0_cam1)
    return (
        synth._to_uint8(plan, left.intensity, k, 0),
        synth._to_uint8(plan, right.intensity, k, 1),
        left.depth_m,
        right.depth_m,
    )


def part_speed(frames: int, repeats: int) -> None:
    print(f"\n## Seconds per stereo frame, old vs new renderer, same frames, interleaved ({_load()})\n")
    print(
        "| scene | renderer | CPU s/frame min | CPU median | wall s/frame min | wall median | CPU speed-up (median) |"
    )
    print("|---|---|---|---|---|---|---|")
    cases = [
        (
            "room profile, EuRoC camera, 640x448",
            SimConfig(profile="room", camera="euroc", width_px=640, height_px=448, duration_s=20.0),
        ),
        (
            "street profile, KITTI camera, 640x192",
            SimConfig(profile="street", camera="kitti", width_px=640, height_px=192, duration_s=20.0),
        ),
    ]
    for label, sim in cases:
        plan = synth.make_plan(sim, 0)
        n = len(plan.frame_t_ns)
        ks = list(range(0, n, max(1, n // frames)))[:frames]
        fns = _renderers(plan)
        for fn in fns.values():
            stereo_frame(plan, ks[0], fn)  # warm-up (the compiled kernels load from numba's cache)
        cpu = {name: [] for name in fns}
        wall = {name: [] for name in fns}
        for _ in range(repeats):
            for name, fn in fns.items():
                c0, w0 = time.process_time(), time.perf_counter()
                for k in ks:
                    stereo_frame(plan, k, fn)
                cpu[name].append((time.process_time() - c0) / len(ks))
                wall[name].append((time.perf_counter() - w0) / len(ks))
        old_med = np.median(cpu["old (numpy)"])
        for name in fns:
            ratio = old_med / np.median(cpu[name])
            print(
                f"| {label} ({len(plan.world.boxes)} boxes) | {name} | {min(cpu[name]):.3f} | {np.median(cpu[name]):.3f} "
                f"| {min(wall[name]):.3f} | {np.median(wall[name]):.3f} | {ratio:.1f}x |"
            )
    print(f"\n({len(ks)} frames spread over each 20 s sequence, {repeats} interleaved repeats; {_load()})")


def _psnr(a: np.ndarray, b: np.ndarray, peak: float) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(peak**2 / mse)


def part_equal(frames: int) -> None:
    print(f"\n## Old vs new images along real trajectories ({_load()})\n")
    print(
        "| trajectory | images | PSNR float min / median (dB) | PSNR 8-bit min (dB) | 8-bit pixels differing "
        "| depth rel. diff. max (both hit) | pixels hit by one only |"
    )
    print("|---|---|---|---|---|---|---|")
    cases = [
        (
            "EuRoC MH_01 (room world), 640x448",
            SimConfig(trajectory=str(DATA / "euroc" / "groundtruth" / "MH_01_easy.txt"), width_px=640, height_px=448),
        ),
        (
            "KITTI 00 (street world), 640x192",
            SimConfig(trajectory=str(DATA / "kitti" / "poses" / "00.txt"), camera="kitti", width_px=640, height_px=192),
        ),
    ]
    for label, sim in cases:
        if not Path(sim.trajectory).is_file():
            print(f"| {label} | skipped: {sim.trajectory} is missing (set ISLAM_DATA) | | | | | |")
            continue
        plan = synth.make_plan(sim, 0)
        n = len(plan.frame_t_ns)
        ks = list(range(0, n, max(1, n // frames)))[:frames]
        fns = _renderers(plan)
        psnr_f, psnr_8, differing, rel_max, one_only, total = [], [], 0, 0.0, 0, 0
        for k in ks:
            T0 = plan.T_world_cam0(plan.frame_t_ns[k])[0]
            for side, T in ((0, T0), (1, T0 @ plan.T_cam0_cam1)):
                old, new = fns["old (numpy)"](T), fns["new (compiled)"](T)
                psnr_f.append(_psnr(old.intensity, new.intensity, 1.0))
                a8, b8 = synth._to_uint8(plan, old.intensity, k, side), synth._to_uint8(plan, new.intensity, k, side)
                psnr_8.append(_psnr(a8, b8, 255.0))
                differing += int((a8 != b8).sum())
                total += a8.size
                both = (old.depth_m > 0) & (new.depth_m > 0)
                rel = np.abs(old.depth_m[both].astype(np.float64) - new.depth_m[both]) / old.depth_m[both]
                rel_max = max(rel_max, float(rel.max(initial=0.0)))
                one_only += int(((old.depth_m > 0) != (new.depth_m > 0)).sum())
        print(
            f"| {label}, {len(plan.world.boxes)} boxes | {2 * len(ks)} | {min(psnr_f):.1f} / {np.median(psnr_f):.1f} "
            f"| {min(psnr_8):.1f} | {differing} of {total} ({differing / total:.2e}) | {rel_max:.1e} | {one_only} |"
        )


def part_jobs(duration_s: float, repeats: int) -> None:
    sim = SimConfig(profile="room", camera="euroc", width_px=640, height_px=448, duration_s=duration_s)
    n = len(synth.make_plan(sim, 0).frame_t_ns)
    print(
        f"\n## synthesize with jobs = 1 and 2: room profile, 640x448, {n} stereo frames, "
        f"whole call, interleaved ({_load()}, {os.cpu_count()} CPUs)\n"
    )
    root = Path(tempfile.mkdtemp(prefix="islam_sim_jobs_"))
    wall = {1: [], 2: []}
    cpu = {1: [], 2: []}
    outputs = {}
    try:
        for r in range(repeats):
            for jobs in (1, 2):
                out = root / f"j{jobs}_{r}"
                c0, w0 = _cpu_with_children(), time.perf_counter()
                synth.synthesize(out, sim, seed=0, jobs=jobs)
                wall[jobs].append(time.perf_counter() - w0)
                cpu[jobs].append(_cpu_with_children() - c0)
                outputs.setdefault(jobs, out)
        same = _tree_bytes(outputs[1]) == _tree_bytes(outputs[2])
    finally:
        shutil.rmtree(root, ignore_errors=True)
    print(
        "| jobs | wall s min | wall s median | wall s per stereo frame (median) | speed-up vs 1 (median) "
        "| CPU s, all processes (median) |"
    )
    print("|---|---|---|---|---|---|")
    for jobs in (1, 2):
        med = np.median(wall[jobs])
        print(
            f"| {jobs} | {min(wall[jobs]):.1f} | {med:.1f} | {med / n:.3f} | {np.median(wall[1]) / med:.2f}x "
            f"| {np.median(cpu[jobs]):.1f} |"
        )
    print(f"\noutputs of jobs=1 and jobs=2 byte-identical (metadata.json aside): {same}; {_load()}")


def _cpu_with_children() -> float:
    """User + system seconds of this process and of its finished children (the pool's workers)."""
    import resource

    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _tree_bytes(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != "metadata.json"
    }


def part_embree(frames: int) -> None:
    try:
        import embreex.mesh_construction as mc
        import embreex.rtcore_scene as rs
    except ImportError:
        print("\n(embree part skipped: `pip install embreex` to run it)")
        return
    print(f"\n## Embree 4 (embreex) intersection only vs the whole new render, one core ({_load()})\n")
    print(
        "| scene | Embree intersect, ms/image (median) | new renderer, whole image, ms (median) | depth rel. diff. (median) |"
    )
    print("|---|---|---|---|")
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    for label, sim in (
        ("room 640x448", SimConfig(profile="room", width_px=640, height_px=448, duration_s=20.0)),
        ("street 640x192", SimConfig(profile="street", camera="kitti", width_px=640, height_px=192, duration_s=20.0)),
    ):
        plan = synth.make_plan(sim, 0)
        tris = []
        for b in plan.world.boxes:
            c = b.centre_world + (signs * b.half_extent_m) @ b.R_world_box.T
            for q in quads:
                tris += [[c[q[0]], c[q[1]], c[q[2]]], [c[q[0]], c[q[2]], c[q[3]]]]
        scene = rs.EmbreeScene()
        mc.TriangleMesh(scene, np.array(tris, np.float32))
        cam = plan.render_cam
        rays = pixel_rays(cam)
        n = len(plan.frame_t_ns)
        te, tn, rel = [], [], []
        render(plan.world, plan.textures, cam, plan.T_world_cam0(plan.frame_t_ns[0])[0])
        for k in range(0, n, max(1, n // frames))[:frames]:
            T = plan.T_world_cam0(plan.frame_t_ns[k])[0]
            o = np.repeat(T[None, :3, 3], len(rays), 0).astype(np.float32)
            d = (rays @ T[:3, :3].T).astype(np.float32)  # z = 1 in the camera: Embree's t is the z-depth
            c0 = time.process_time()
            hit = scene.run(o, d, output=1)
            te.append(time.process_time() - c0)
            c0 = time.process_time()
            out = render(plan.world, plan.textures, cam, T)
            tn.append(time.process_time() - c0)
            t_e = np.where(hit["geomID"] >= 0, hit["tfar"], 0.0).reshape(out.depth_m.shape)
            both = (t_e > 0) & (out.depth_m > 0)
            rel.append(np.median(np.abs(t_e[both] - out.depth_m[both]) / out.depth_m[both]))
        print(f"| {label} | {np.median(te) * 1e3:.1f} | {np.median(tn) * 1e3:.1f} | {np.median(rel):.1e} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", default="all", choices=["speed", "equal", "jobs", "embree", "all"])
    parser.add_argument("--frames", type=int, default=6, help="Frames per scene (speed, equal, embree).")
    parser.add_argument("--repeats", type=int, default=3, help="Interleaved repeats (speed, jobs).")
    parser.add_argument("--jobs-duration-s", type=float, default=3.0, help="Length of the jobs part's sequence.")
    args = parser.parse_args()
    if args.part in ("speed", "all"):
        part_speed(args.frames, args.repeats)
    if args.part in ("equal", "all"):
        part_equal(args.frames)
    if args.part in ("jobs", "all"):
        part_jobs(args.jobs_duration_s, args.repeats)
    if args.part in ("embree", "all"):
        part_embree(args.frames)


if __name__ == "__main__":
    main()
