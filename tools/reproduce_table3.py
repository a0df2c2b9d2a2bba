"""Reproduce the paper's Table 3: train every row x scenario (x seed) as its own cell, on Ray, and write the table.

    python tools/reproduce_table3.py --budget 0.1                          # every cell, 1M steps, a local Ray
    python tools/reproduce_table3.py --ray auto --seeds 0 1 2 --cpus-per-cell 2    # on an existing cluster
    python tools/reproduce_table3.py --given-only --use RMAPPO/hard=run.pt # score finished checkpoints only

The work is `flightgnn.table3` (the cells, their training and scoring, the table) run by `flightgnn.sweep`
(Ray or one cell after another); this script only reads the options. Each cell is a Ray task asking for
`--cpus-per-cell` CPUs (torch and physics threads to match). A cell whose worker dies is retried
(`--retries`) and resumes from its own last checkpoint; a cell that raises fails for good and is reported
in the table while the others go on; a cell whose evaluation is cached under OUT/eval is never run again.
One progress line per cell start, checkpoint and end (also appended to OUT/progress.log); the table goes
to OUT/<--table-name>.md and .json, with this run's cells, every other cell of the full table (every
row, scenario and reference at this budget and these seeds) that finished before, and the paper cells still
missing, each with its reason.

On a cluster: install this project (`pip install -e ".[ray]"`, the same Ray release everywhere) on every
node and give `--out` on a filesystem that every node mounts, so that a retried cell finds its
checkpoint wherever Ray reschedules it.

Exit status: 0 when every cell run now finished, 1 when some failed (the table is still written), 130 when
interrupted (the table holds what finished; run again to resume), 2 for bad options.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import shlex
import sys
from pathlib import Path

# spinning OpenMP threads starve each other when the cores are shared (as flightgnn's CLI sets); before torch
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from flightgnn.config import SCENARIOS  # noqa: E402
from flightgnn.paths import PathError, check_input_path, check_output_path, shown  # noqa: E402
from flightgnn.table3 import (PAPER_ROWS, REFERENCE_CONTROLLERS, Settings, load_paper, parse_use,  # noqa: E402
                              plan_cells, reproduce)
from flightgnn.train import parse_steps  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PAPER_FILE = ROOT / "results" / "table3" / "paper_table3.json"  # a copy of the shared paper_table3.json
DISTILLED = ROOT / "models" / "policies" / "ec_informappo_distilled.pt"
PURE_RL = ROOT / "models" / "policies" / "ec_informappo_cl.pt"


def _ray_default() -> str:
    return "local" if importlib.util.find_spec("ray") is not None else "none"


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("results/table3"), help="sweep folder (runs, eval cache, table)")
    p.add_argument("--table-name", default="table3", help="the table's files: OUT/NAME.md and OUT/NAME.json")
    p.add_argument("--budget", type=float, default=1.0, help="fraction of the paper's 10M steps per trained cell")
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="training seeds (one cell each)")
    p.add_argument("--episodes", type=int, default=1000, help="evaluation episodes per cell")
    p.add_argument("--algos", nargs="+", default=list(PAPER_ROWS), choices=list(PAPER_ROWS), metavar="ROW",
                   help=f"paper rows: {' '.join(PAPER_ROWS)}")
    p.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), choices=list(SCENARIOS))
    p.add_argument("--controllers", nargs="*", default=list(REFERENCE_CONTROLLERS), choices=REFERENCE_CONTROLLERS,
                   help="scripted controllers flown as reference rows (none: give the option without names)")
    p.add_argument("--distilled", default=shown(DISTILLED) if DISTILLED.exists() else "none",
                   help="the distilled policy's checkpoint, a reference row ('none': no such row)")
    p.add_argument("--pure-rl", default=shown(PURE_RL) if PURE_RL.exists() else "none",
                   help="the shipped pure-RL policy's checkpoint (RMATD3's encoder, then MAPPO), a reference row "
                        "('none': no such row)")
    p.add_argument("--paper", default=shown(PAPER_FILE),
                   help="the paper's Table 3 as JSON ('none': no paper column)")
    p.add_argument("--use", action="append", default=[], metavar="ROW[/SCENARIO]=CHECKPOINT",
                   help="score this finished checkpoint instead of training the cell (repeatable)")
    p.add_argument("--given-only", action="store_true",
                   help="train nothing: score the --use checkpoints, finished runs and references; list the "
                        "rest as missing")
    p.add_argument("--ray", default=_ray_default(),
                   help="'local' (a Ray on this machine), 'none' (this process, one cell after another) or the "
                        "address of a running cluster ('auto', HOST:PORT)")
    p.add_argument("--cpus-per-cell", type=int, default=2,
                   help="CPUs per cell: Ray's num_cpus, torch and physics threads")
    p.add_argument("--local-cpus", type=int, default=None, help="CPUs of the local Ray (default: the cores Ray finds it may use)")
    p.add_argument("--retries", type=int, default=3, help="retries of a cell whose worker died")
    p.add_argument("--time-limit", default=None, help="cancel the cells still running after this many seconds (Ray)")
    p.add_argument("--preset", action="append", default=[], metavar="ROW=TOML",
                   help="another trainer preset for a row (as `flightgnn train --config`; repeatable)")
    p.add_argument("--num-envs", type=int, default=None, help="scenes per run (default: each preset's)")
    p.add_argument("--scene-pool", type=int, default=None, help="pre-generated scenes per run (default: the preset's)")
    p.add_argument("--checkpoint-every", default=None,
                   help="environment steps between checkpoints (default: the preset's 100k)")
    return p


def settings_from(args: argparse.Namespace) -> Settings:
    presets = []
    for item in args.preset:
        row, sep, path = item.partition("=")
        if not sep:
            raise ValueError(f"--preset {item!r}: expected ROW=TOML")
        presets.append((row, str(check_input_path(path, what=f"--preset {row}").resolve())))
    return Settings(out=args.out.resolve(), budget=args.budget, episodes=args.episodes, cpus=args.cpus_per_cell,
                    num_envs=args.num_envs, scene_pool=args.scene_pool,
                    checkpoint_every=parse_steps(args.checkpoint_every) if args.checkpoint_every else None,
                    presets=tuple(presets))


def main(argv: list[str] | None = None, on_event=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    p = parser()
    args = p.parse_args(argv)
    try:
        check_output_path(args.out, what="--out", make_parents=True, directory=True)
        settings = settings_from(args)
        use = parse_use(args.use, args.seeds)
        paper = None if args.paper == "none" else load_paper(check_input_path(args.paper, what="--paper"))
        distilled = None if args.distilled == "none" else str(check_input_path(args.distilled, what="--distilled"))
        pure_rl = None if args.pure_rl == "none" else str(check_input_path(args.pure_rl, what="--pure-rl"))
        time_limit = float(args.time_limit) if args.time_limit else None
    except (ValueError, PathError) as exc:  # CheckpointError, ConfigError and PathError are ValueErrors
        p.error(str(exc))
    cells = plan_cells(args.algos, args.scenarios, args.seeds, args.budget, use=use, controllers=args.controllers,
                       distilled=distilled, pure_rl=pure_rl)
    # the table keeps every cell finished before, whatever this run's --algos, --scenarios and --controllers
    whole = plan_cells(PAPER_ROWS, SCENARIOS, args.seeds, args.budget, use=use, distilled=distilled, pure_rl=pure_rl)
    command = shlex.join(["tools/reproduce_table3.py", *argv])
    try:
        table = reproduce(settings, cells, paper=paper, given_only=args.given_only,
                          ray=None if args.ray == "none" else args.ray, retries=args.retries,
                          local_cpus=args.local_cpus, time_limit_s=time_limit, on_event=on_event,
                          table_name=args.table_name, command=command, table_plan=whole)
    except ValueError as exc:  # e.g. more CPUs per cell than the cluster has (a cell's own errors fail the cell)
        p.error(str(exc))
    md, js = args.out / f"{args.table_name}.md", args.out / f"{args.table_name}.json"
    print(md.read_text())
    print(f"wrote {md} and {js}")
    statuses = set(table["outcomes"].values())
    return 130 if "interrupted" in statuses else 1 if "failed" in statuses else 0


if __name__ == "__main__":
    sys.exit(main())
