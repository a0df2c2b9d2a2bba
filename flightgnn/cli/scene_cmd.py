"""`flightgnn scene`: generate scenes as MJCF files, preview them as PNG, or check a file."""

from __future__ import annotations

import argparse
from pathlib import Path

from flightgnn.cli import check_paths
from flightgnn.config import SCENARIOS


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="hard", help=f"one of {list(SCENARIOS)} or a scenario .toml")
    p.add_argument("--seed", type=int, default=0, help="seed of the (first) scene")
    p.add_argument("--count", type=int, default=1, help="number of scenes (seeds seed, seed+1, ...)")
    p.add_argument("--out", type=Path,
                   help="output .xml file (with --count > 1: a folder); missing folders are created")
    p.add_argument("--preview", type=Path, help="write a PNG picture of the (first) scene (its folder must exist)")
    p.add_argument("--check", type=Path, metavar="SCENE_XML", help="validate a scene file and exit")
    p.add_argument("--num-obstacles", type=int, help="override the scenario's obstacle count")
    p.add_argument("--num-uavs", type=int, help="override the scenario's UAV count")


def run(args: argparse.Namespace) -> int:
    batch = args.count > 1  # --out is then a folder
    check_paths(args, read=["check"], write=["preview"], write_parents=[] if batch else ["out"],
                write_dirs=["out"] if batch else [])
    from flightgnn.render import render_scene_png
    from flightgnn.scene import check_scene_file, generate_scene

    if args.check:
        scene = check_scene_file(args.check)
        print(f"{args.check}: ok — scenario {scene.scenario}, seed {scene.seed}, "
              f"{scene.num_uavs} UAVs, {scene.num_boxes} boxes, solvable")
        return 0
    if args.count < 1:
        raise ValueError(f"--count must be >= 1, got {args.count}")
    overrides = {k: v for k, v in (("num_obstacles", args.num_obstacles), ("num_uavs", args.num_uavs)) if v is not None}
    if args.out is None and args.preview is None:
        raise ValueError("nothing to do: give --out and/or --preview (or --check FILE)")
    for k in range(args.count):
        scene = generate_scene(args.scenario, seed=args.seed + k, **overrides)
        if args.out is not None:
            path = args.out / f"{scene.scenario}_seed{scene.seed}.xml" if args.count > 1 else args.out
            scene.save(path)
            print(f"wrote {path} ({scene.num_uavs} UAVs, {scene.num_boxes} boxes)")
        if k == 0 and args.preview is not None:
            path, how = render_scene_png(scene, args.preview)
            print(f"wrote {path} (rendered with {how})")
    return 0
