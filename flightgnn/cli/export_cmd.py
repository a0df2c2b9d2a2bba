"""`flightgnn export-onnx --checkpoint P --out policy.onnx`: the deterministic actor as a verified ONNX model.

Writes the model only after onnxruntime reproduced torch to 1e-5 on random and real observations
(`flightgnn.export`); prints what was written and the differences. Recurrent actors (RMAPPO, the EC actor
with memory) export with their GRU state as an extra input and output.
Exit codes: 0 written, 2 bad checkpoint / refused / verification failed (nothing written).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from flightgnn.cli import check_paths


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", type=Path, required=True, help="a flightgnn checkpoint (.pt)")
    p.add_argument("--out", type=Path, required=True,
                   help="where to write the .onnx model (missing folders are created)")
    p.add_argument("--world", type=Path, help="world TOML the policy was trained in (default: the preset)")
    p.add_argument("--seed", type=int, default=0, help="seed of the verification observations")
    p.add_argument("--tolerance", type=float,
                   help="max |onnxruntime - torch| allowed (default: flightgnn.export.TOLERANCE, 2e-5)")


def run(args: argparse.Namespace) -> int:
    check_paths(args, read=["checkpoint", "world"], write_parents=["out"])
    from flightgnn.config import load_world
    from flightgnn.export import TOLERANCE, export_onnx

    report = export_onnx(args.checkpoint, args.out, load_world(args.world), seed=args.seed,
                         tolerance=TOLERANCE if args.tolerance is None else args.tolerance)
    print(f"wrote {report.path}: {report.algorithm} actor, step {report.step:,}")
    print(f"verified with onnxruntime: max |onnx - torch| = {report.max_abs_diff_random:.2e} on "
          f"{report.random_samples} random UAV observations, {report.max_abs_diff_real:.2e} on "
          f"{report.real_samples} from flown scenes (tolerance {report.tolerance:g})")
    return 0
