"""Copy a training checkpoint's deployable part (actor, model config, step, training config) to a small file
for shipping under results/ or models/policies/: `flightgnn evaluate`, `export-onnx` and
tools/reproduce_table3.py read it; `flightgnn train --resume` cannot (no critics, optimisers or replay).

    python tools/policy_only.py runs/offpolicy/rmaddpg_easy/final.pt results/offpolicy/rmaddpg_easy_2.5M.pt
"""

from __future__ import annotations

import argparse
import sys

from flightgnn.checkpoint import CheckpointError, save_policy_only


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("src", help="a flightgnn checkpoint (training or policy-only)")
    ap.add_argument("dst", help="where to write the policy-only checkpoint")
    args = ap.parse_args(argv)
    try:
        path = save_policy_only(args.src, args.dst)
    except CheckpointError as exc:
        ap.error(str(exc))
    print(f"wrote {path} ({path.stat().st_size / 1e3:.0f} kB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
