"""Copy a training checkpoint's deployable part (actor, model config, step, training config) to a small file
for shipping under results/ or models/policies/: `flightgnn evaluate`, `export-onnx` and
tools/reproduce_table3.py read it; `flightgnn train --resume` cannot (no critics, optimisers or replay).
Given several checkpoints of one model, it writes the equal-weight mean of their actors instead.

    python tools/policy_only.py runs/offpolicy/rmaddpg_easy/final.pt results/offpolicy/rmaddpg_easy_2.5M.pt
    python tools/policy_only.py a.pt b.pt c.pt mean.pt     # the mean of three snapshots' weights
"""

from __future__ import annotations

import argparse
import sys

from flightgnn.checkpoint import CheckpointError, save_policy_only, save_weight_mean


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("src", nargs="+", help="flightgnn checkpoint(s) (training or policy-only); several: their mean")
    ap.add_argument("dst", help="where to write the policy-only checkpoint")
    args = ap.parse_args(argv)
    try:
        path = save_policy_only(args.src[0], args.dst) if len(args.src) == 1 else save_weight_mean(args.src, args.dst)
    except CheckpointError as exc:
        ap.error(str(exc))
    print(f"wrote {path} ({path.stat().st_size / 1e3:.0f} kB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
