"""Generalisation benchmark: warpgs and the 1 cm TSDF baseline on a range of random rooms, as one JSON record.

    python tools/bench_family.py --seeds 10-19 --device cpu --stride 2 --holdout 8 --out out/family/check
    python tools/bench_family.py --seeds 0-1 --device cpu --width 64 --frames 6 --iterations 5 --out /tmp/f

Every seed's room (warpgs.scenes.random_room; `source: {type: synthetic, scene: random, seed: N}`) gets a
scene file of its own under OUT/seed_N/, and tools/bench.py and tools/baseline_tsdf.py run on it with the
same frame options (--frames, --stride, --width, --holdout, --noise, culling), so both methods map the same
frames and are scored against the same culled ground truth (OUT/seed_N/warpgs/bench.json and .../tsdf/bench.json
keep everything they record). The TSDF integrates depth out to the source's max_depth, as warpgs maps it.
family.json holds, for each seed and as median and worst over the seeds: accuracy, completion within 1 and 5 cm,
the measured ratio (the share of the seen ground truth within 5 cm of a depth sample: what any method can reach)
and completion over it, held-out PSNR / SSIM / LPIPS and triangles, for both methods; and the acceptance
figures of the family (completion over the measured ratio, accuracy and completion against the TSDF's).
`python tools/results.py OUT/family.json` prints it as Markdown tables. --resume adds seeds to a family: seeds whose
records OUT holds already are taken as they are.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import baseline_tsdf  # noqa: E402
import bench  # noqa: E402
from tool_runs import command_line, git_commit, run_tool, write_result  # noqa: E402

from warpgs.errors import ConfigError  # noqa: E402

# per-method figures of a seed: (record key, whether larger is better)
FIGURES = {"accuracy_cm": False, "completion_ratio_1cm": True, "completion_ratio": True, "measured_ratio": True,
           "completion_of_measured": True, "heldout_psnr": True, "heldout_ssim": True, "heldout_lpips": False,
           "triangles": None}
METHODS = ("warpgs", "tsdf")
# options handed on to both tools as they are (flag -> argparse destination)
SHARED = {"--frames": "frames", "--stride": "stride", "--width": "width", "--holdout": "holdout",
          "--culling": "culling", "--max-incidence": "max_incidence", "--tolerance": "tolerance"}


def parse_seeds(text: str) -> list[int]:
    """'0-19', '3', '1,4,7-9' -> the seeds, in order, each once."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            lo, _, hi = part.strip().partition("-")
            seeds += range(int(lo), int(hi or lo) + 1)
    except ValueError:
        seeds = []
    if not seeds or min(seeds) < 0:
        raise ConfigError("command line", "--seeds", f"got {text!r}, expected seeds >= 0 such as 0-19 or 1,4,7-9")
    return list(dict.fromkeys(seeds))


def seed_figures(record: dict) -> dict:
    """The FIGURES of one bench.json record (None where it has none)."""
    out = {k: record.get(k) for k in FIGURES}
    if record.get("completion_ratio") is not None and record.get("measured_ratio"):
        out["completion_of_measured"] = record["completion_ratio"] / record["measured_ratio"]
    return out


def summarise(rows: list[dict]) -> dict:
    """Median and worst of each figure over the seeds, for each method; and the acceptance figures."""
    summary: dict = {"median": {}, "worst": {}}
    for method in METHODS:
        for stat in ("median", "worst"):
            summary[stat][method] = {}
        for key, larger_better in FIGURES.items():
            values = [r[method][key] for r in rows if r[method].get(key) is not None]
            if not values:
                continue
            summary["median"][method][key] = float(np.median(values))
            if larger_better is not None:
                summary["worst"][method][key] = float(min(values) if larger_better else max(values))

    def both(key):
        return [(r["warpgs"].get(key), r["tsdf"].get(key)) for r in rows
                if r["warpgs"].get(key) is not None and r["tsdf"].get(key) is not None]

    summary["seeds_accuracy_better_than_tsdf"] = sum(w < t for w, t in both("accuracy_cm"))
    summary["seeds_completion_at_least_tsdf"] = sum(w >= t for w, t in both("completion_ratio"))
    summary["seeds_compared"] = len(both("completion_ratio"))
    return summary


def _tool_arguments(args: argparse.Namespace) -> list[str]:
    argv = []
    for flag, dest in SHARED.items():
        value = getattr(args, dest)
        if value is not None:
            argv += [flag, str(value)]
    if args.noise:
        argv.append("--noise")
    if args.front_facing:
        argv.append("--front-facing")
    return argv


def run_seed(seed: int, args: argparse.Namespace, out: Path) -> dict:
    """Both methods on room `seed` (with --resume, a method whose bench.json is there already is not run again);
    each method's figures and the room's layout."""
    import yaml

    from warpgs.scenes import get_scene

    folder = out / f"seed_{seed}"
    folder.mkdir(parents=True, exist_ok=True)
    scene_path = folder / f"random_{seed}.yaml"
    scene_path.write_text(yaml.safe_dump({"source": {"type": "synthetic", "scene": "random", "seed": seed}}))
    shared = ["--scene", str(scene_path), *_tool_arguments(args)]
    warpgs_argv = [*shared, "--device", args.device, "--out", str(folder / "warpgs")]
    if args.iterations is not None:
        warpgs_argv += ["--iterations", str(args.iterations)]
    tsdf_argv = [*shared, "--voxel", str(args.voxel), "--depth-max", str(args.depth_max), "--out", str(folder / "tsdf")]
    for method, tool, argv in (("warpgs", bench, warpgs_argv), ("tsdf", baseline_tsdf, tsdf_argv)):
        if not (args.resume and (folder / method / "bench.json").is_file()):
            tool.main(argv)
    records = {m: json.loads((folder / m / "bench.json").read_text()) for m in METHODS}
    scene = get_scene("random", seed)
    size = np.ptp(scene.vertices, axis=0)
    return {"seed": seed, "room_m": [round(float(s), 2) for s in size], "view": scene.view,
            "objects": list(scene.objects), "frames": records["warpgs"]["settings"]["frames"],
            **{m: seed_figures(records[m]) for m in METHODS}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="0-19", help="rooms to run: 0-19 (the default), 10-19, 1,4,7-9, ...")
    p.add_argument("--frames", type=int, help="use at most this many frames of each room (after --stride)")
    p.add_argument("--stride", type=int, help="use every n-th frame")
    p.add_argument("--width", type=int, help="image width in pixels (default: the scene's, 160)")
    p.add_argument("--holdout", type=int, default=8,
                   help="hold back every N-th frame from mapping to score renderings (default 8; 0: none)")
    p.add_argument("--noise", action="store_true", help="Kinect-like depth noise")
    p.add_argument("--culling", choices=("depth", "line_of_sight"), help="as in tools/bench.py")
    p.add_argument("--max-incidence", type=float, help="as in tools/bench.py")
    p.add_argument("--front-facing", action="store_true", help="as in tools/bench.py")
    p.add_argument("--tolerance", type=float, help="as in tools/bench.py")
    p.add_argument("--device", default="auto", help="warpgs' device: auto, cpu, cuda or cuda:N (TSDF: the CPU)")
    p.add_argument("--iterations", type=int, help="warpgs' mapping iterations per frame (default: the scene's)")
    p.add_argument("--voxel", type=float, default=0.01, help="the TSDF's voxel in metres (default 0.01)")
    p.add_argument("--depth-max", type=float, default=20.0,
                   help="the TSDF ignores depth beyond this (metres; default 20, the synthetic source's max_depth)")
    p.add_argument("--out", required=True, help="output folder (family.json, seed_N/warpgs, seed_N/tsdf)")
    p.add_argument("--resume", action="store_true",
                   help="take the records of seeds already run in OUT (same options: not checked) instead of running "
                        "them again, e.g. to add seeds to a family")
    args = p.parse_args(argv)
    seeds = parse_seeds(args.seeds)

    commit = git_commit()
    out = Path(args.out)
    rows = []
    for seed in seeds:
        rows.append(run_seed(seed, args, out))
        # written after every seed, so a long run that stops keeps the seeds it finished
        record = _record(rows, args, commit, out)
        write_result(out / "family.json", record)
    print(out / "family.json")
    return 0


def _record(rows: list[dict], args: argparse.Namespace, commit: str, out: Path) -> dict:
    first = json.loads((out / f"seed_{rows[0]['seed']}" / "warpgs" / "bench.json").read_text())
    tsdf = json.loads((out / f"seed_{rows[0]['seed']}" / "tsdf" / "bench.json").read_text())
    return {"family": "random", "commit": commit, "command": command_line(), "device": first["device"],
            "tsdf_device": tsdf["device"], "tsdf_method": tsdf["method"],
            "settings": {**{k: first["settings"].get(k) for k in ("width", "height", "stride", "iterations",
                                                                   "window", "depth_noise")},
                         "frames_cap": args.frames, "holdout": args.holdout, "voxel_m": args.voxel,
                         "tsdf_depth_max_m": args.depth_max},
            "seeds": [r["seed"] for r in rows], **summarise(rows), "per_seed": rows}


if __name__ == "__main__":
    run_tool(main)
