"""`flightgnn demo`: fly the best policy available on a freshly generated hard scene and draw the flight.

The best policy is the first shipped checkpoint of SHIPPED (the distilled EC-InforMAPPO, then the
paper's EC-InforMAPPO-CL) that exists, else the greedy controller. With --bridge the flight goes through
MAVLink instead: the simulated endpoint (5 fake autopilots) and the bridge daemon running the ONNX export
of that policy.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from flightgnn.cli import check_paths
from flightgnn.config import SCENARIOS

POLICY_DIR = Path(__file__).resolve().parents[2] / "models" / "policies"
SHIPPED = ("ec_informappo_distilled", "ec_informappo_cl")  # best first


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="hard", help=f"one of {list(SCENARIOS)} or a scenario .toml")
    p.add_argument("--seed", type=int, help="scene seed (default: a fresh one from the clock)")
    p.add_argument("--checkpoint", type=Path,
                   help=f"policy to fly (default: the first shipped of {[s + '.pt' for s in SHIPPED]})")
    p.add_argument("--picture", type=Path, default=Path("demo_flight.png"), help="PNG of the flight")
    p.add_argument("--json", type=Path, help="write the flight's metrics as JSON")
    p.add_argument("--bridge", action="store_true", help="fly through the MAVLink endpoint + bridge daemon")


def best_shipped(suffix: str) -> Path | None:
    """The best shipped policy file with this suffix (.pt or .onnx), or None."""
    for name in SHIPPED:
        path = POLICY_DIR / f"{name}{suffix}"
        if path.exists():
            return path
    return None


def best_checkpoint(explicit: Path | None) -> Path | None:
    return explicit if explicit is not None else best_shipped(".pt")


def run(args: argparse.Namespace) -> int:
    check_paths(args, read=["checkpoint"], write=["picture", "json"])
    from flightgnn.metrics import format_table, write_json

    seed = args.seed if args.seed is not None else int(time.time()) % 1_000_000
    if args.bridge:
        from firmware_bridge.demo import run_bridge_demo

        onnx_path = args.checkpoint or best_shipped(".onnx")
        if args.checkpoint is not None and not args.checkpoint.is_file():
            raise FileNotFoundError(f"policy not found: {args.checkpoint}")
        if onnx_path is not None and onnx_path.suffix != ".onnx":
            raise ValueError(f"--bridge flies an ONNX policy; {onnx_path} is not one (make it with "
                             f"`flightgnn export-onnx --checkpoint {onnx_path} --out policy.onnx`)")
        metrics = run_bridge_demo(scenario=args.scenario, seed=seed, onnx_path=onnx_path, picture=args.picture)
        name = "bridge + endpoint"
    else:
        metrics, name = _fly(args, seed)
    print(format_table({f"{name} / {args.scenario} seed {seed}": metrics}))
    if args.json:
        write_json(args.json, metrics)
        print(f"wrote {args.json}")
    return 0


def _fly(args: argparse.Namespace, seed: int) -> tuple[dict, str]:
    from flightgnn.cli.fly_cmd import make_policy
    from flightgnn.evaluate import run_episodes
    from flightgnn.metrics import summarize, title_metrics
    from flightgnn.render import plot_flight_png
    from flightgnn.scene import generate_scene

    policy, name = make_policy("greedy", best_checkpoint(args.checkpoint))
    stats, tracks = run_episodes(policy, args.scenario, 1, seed=seed, num_envs=1, record_positions=True)
    metrics = summarize(stats)
    metrics.update(policy=name, scenario=args.scenario, seed=seed)
    scene = generate_scene(args.scenario, seed=seed)
    title = f"{name}: {args.scenario} seed {seed} — {title_metrics(metrics)}"
    plot_flight_png(scene, args.picture, {name: tracks[0]}, title=title)
    print(f"wrote {args.picture}")
    return metrics, name
