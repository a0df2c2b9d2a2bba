"""Ship a policy trained as a chain of runs (`flightgnn train --encoder-from` / `--start-from`, or
tools/ladder.py's transplant and from-run variants): the run folders in training order, each with its
config.json and progress.csv, the last one with the checkpoint.

    python tools/assemble_policy.py results/experiments/rmatd3_easy_graph_4000k \\
        results/experiments/rmatd3_encoder_ppo/{easy__transplant-rmatd3__1000k,medium__from-run__1000k} \\
        --checkpoint results/experiments/rmatd3_encoder_ppo/medium__from-run__1000k/final.pt \\
        --out models/policies/ec_informappo_cl

writes OUT.pt (the last run's actor, policy-only, its step the chain's total), OUT_config.json (every run's
config, in order), OUT_progress.csv (every run's training episodes, steps counted across the chain: a run
whose own count starts at 0, as tools/ladder.py's do, goes on from the run before it, and a run started from
it counts on from there; `phase` names the run;
`wall_s` stays each run's own),
OUT_training.png (the curves, phase changes marked) and OUT.onnx (checked against torch).
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

from flightgnn.checkpoint import load_checkpoint, save_checkpoint, save_policy_only

COLUMNS = ("step", "phase", "scenario", "wall_s", "episodes", "ep_reward", "success_rate", "collision_rate",
           "avg_collision_count")


def chain_rows(runs: list[Path]) -> tuple[list[dict], int]:
    """The progress rows of `runs`, in order, with the steps counted across the chain, and the last run's offset.

    A run started by `flightgnn train --encoder-from / --start-from` (its config.json names the source) counts on
    from its source, the run before it, and is moved as that run was; any other run (tools/ladder.py's)
    counts its own steps from 0 and is moved on to the end of the run before it."""
    rows, end, offset = [], 0, 0
    for run in runs:
        with (run / "progress.csv").open() as f:
            own = list(csv.DictReader(f))
        if not own:
            raise SystemExit(f"{run}/progress.csv has no rows")
        config = json.loads((run / "config.json").read_text())
        continues = bool(config.get("encoder_from") or config.get("networks_from"))
        offset = offset if continues else end
        if int(own[0]["step"]) + offset <= end:
            raise SystemExit(f"{run}: its first row (step {own[0]['step']}) does not come after the run before it "
                             f"(step {end:,}): is it the next run of the chain?")
        rows += [{**{k: r[k] for k in COLUMNS if k in r}, "step": int(r["step"]) + offset, "phase": run.name}
                 for r in own]
        end = rows[-1]["step"]
    return rows, offset


def assemble(runs: list[Path], checkpoint: Path, out: Path) -> list[Path]:
    from flightgnn.cli.evaluate_cmd import plot_training_curves
    from flightgnn.export import export_onnx

    missing = [str(r / name) for r in runs for name in ("config.json", "progress.csv") if not (r / name).is_file()]
    if missing:
        raise SystemExit(f"missing: {', '.join(missing)}")
    if checkpoint.resolve().parent != runs[-1].resolve():
        raise SystemExit(f"--checkpoint {checkpoint} is not in the last run's folder {runs[-1]}")
    rows, offset = chain_rows(runs)
    csv_path = out.with_name(out.name + "_progress.csv")
    with csv_path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    config = out.with_name(out.name + "_config.json")
    config.write_text(json.dumps([{"run": r.name, **json.loads((r / "config.json").read_text())} for r in runs],
                                 indent=1) + "\n")
    pt = save_policy_only(checkpoint, out.with_suffix(".pt"))
    payload = load_checkpoint(pt)
    payload["step"] = int(payload["step"]) + offset  # the chain's environment steps, not the last run's own count
    save_checkpoint(pt, payload)
    png = plot_training_curves(csv_path, out.with_name(out.name + "_training.png"), title=out.name)
    onnx = out.with_suffix(".onnx")
    export_onnx(pt, onnx)
    return [pt, config, csv_path, png, onnx]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", type=Path, nargs="+", help="run folders, in training order")
    ap.add_argument("--checkpoint", type=Path, required=True, help="the policy to ship (the last run's final.pt)")
    ap.add_argument("--out", type=Path, required=True, help="path prefix of the shipped files (no suffix)")
    args = ap.parse_args()
    for path in assemble(args.runs, args.checkpoint, args.out):
        print(f"wrote {path} ({path.stat().st_size / 1e3:.0f} kB)")


if __name__ == "__main__":
    main()
