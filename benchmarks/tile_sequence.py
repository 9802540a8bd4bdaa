"""A long EuRoC-layout sequence made of a rendered one repeated end to end, for memory and time figures.

    python benchmarks/tile_sequence.py SRC OUT --frames 3000

Every repetition shifts the timestamps of the images (symlinked, not copied), the IMU log and the
ground truth by the source's span plus one frame interval. The motion jumps at each seam (the VO
and IMU intervals across it disagree), so ATE on a tiled sequence means nothing; what it is for is
what does not depend on image content: the memory and time of the pipeline and of learning at a
length no render has reached yet (docs/learning.md says which figures come from one).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
from pathlib import Path

import numpy as np


def _rows(path: Path) -> tuple[str, list[list[str]]]:
    lines = path.read_text().splitlines()
    header = lines[0] if lines[0].startswith("#") else ""
    return header, [ln.split(",") for ln in lines[1 if header else 0 :] if ln.strip()]


def tile(src: Path, out: Path, frames: int) -> Path:
    if out.exists():
        raise SystemExit(f"{out} exists; choose another folder")
    _, cam_rows = _rows(src / "mav0/cam0/data.csv")
    t_cam = np.array([int(r[0]) for r in cam_rows], dtype=np.int64)
    period = int(t_cam[-1] - t_cam[0] + np.median(np.diff(t_cam)))
    reps = int(np.ceil(frames / len(t_cam)))
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    for name in ("config.yaml",):
        if (src / name).is_file():
            tmp.mkdir(parents=True, exist_ok=True)
            shutil.copy(src / name, tmp / name)
    meta = json.loads((src / "metadata.json").read_text())
    meta["tiled"] = {
        "source": str(src),
        "repetitions": reps,
        "frames": frames,
        "note": "images repeated end to end: memory / time only, the motion jumps at every seam",
    }
    t_last_frame = t_cam[0] + (frames - 1) // len(t_cam) * period + t_cam[(frames - 1) % len(t_cam)] - t_cam[0]
    for sensor in ("cam0", "cam1"):
        header, rows = _rows(src / f"mav0/{sensor}/data.csv")
        (tmp / f"mav0/{sensor}/data").mkdir(parents=True)
        shutil.copy(src / f"mav0/{sensor}/sensor.yaml", tmp / f"mav0/{sensor}/sensor.yaml")
        lines = [header]
        n = 0
        for r in range(reps):
            for row in rows:
                if n == frames:
                    break
                t = int(row[0]) + r * period
                name = f"{t}.png"
                os.symlink((src / f"mav0/{sensor}/data" / row[1]).resolve(), tmp / f"mav0/{sensor}/data" / name)
                lines.append(f"{t},{name}")
                n += 1
        (tmp / f"mav0/{sensor}/data.csv").write_text("\n".join(lines) + "\n")
    for sensor in ("imu0", "state_groundtruth_estimate0"):
        header, rows = _rows(src / f"mav0/{sensor}/data.csv")
        (tmp / f"mav0/{sensor}").mkdir(parents=True)
        shutil.copy(src / f"mav0/{sensor}/sensor.yaml", tmp / f"mav0/{sensor}/sensor.yaml")
        lines = [header]
        for r in range(reps):
            # each repetition's own span, so the log stays strictly increasing; 1 s beyond the last frame
            lo = t_cam[0] + r * period if r else -np.inf
            hi = t_cam[0] + (r + 1) * period if r < reps - 1 else t_last_frame + 10**9
            for row in rows:
                t = int(row[0]) + r * period
                if lo <= t < hi:
                    lines.append(",".join([str(t), *row[1:]]))
        (tmp / f"mav0/{sensor}/data.csv").write_text("\n".join(lines) + "\n")
    (tmp / "metadata.json").write_text(json.dumps(meta, indent=2))
    tmp.rename(out)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("src", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--frames", type=int, required=True)
    args = ap.parse_args()
    print(f"wrote {tile(args.src, args.out, args.frames)}")


if __name__ == "__main__":
    main()
