"""The paper's Table 3: its cells, how each is trained and scored, and the table built from finished cells.

Rows (paper Table 3) and their cells, each trained by the project's own trainers and presets:

    RMADDPG, RMATD3            easy, medium, hard   flightgnn.offpolicy (presets/offpolicy.toml), on that scenario
    RMAPPO, InforMAPPO,        easy, medium, hard   flightgnn.train (presets/train.toml), on that scenario
    EC-InforMAPPO
    EC-InforMAPPO-CL           medium, hard         curriculum on the convergence criterion
                                                    (curriculum_plateau.toml): medium easy -> medium,
                                                    hard easy -> medium -> hard
    EC-InforMAPPO-CL-3M-2M     hard                 easy 3M, medium 2M, the rest on hard (curriculum_cl.toml)

18 cells, the paper's own. Reference rows, marked as not the paper's: the greedy, reactive and planner
controllers (flightgnn.controllers; they train nothing) and the distilled policy (a given checkpoint, DAgger
from the reactive controller), each flown on every scenario.

A `Cell` is one (row, scenario, training seed) — or a given checkpoint, or a controller — and
`run_cell(cell, settings, report)` does all of its work: train (resuming from the run's own last.pt, so a
retried cell continues exactly where its checkpoint left it; a run with final.pt is not trained again),
then evaluate over `episodes` seeded episodes (scene seeds EVAL_SEED_BASE + k, the same for every row).
`flightgnn.sweep.run_cells` runs the cells, on Ray or one after another. `reproduce` skips the cells
whose evaluation is cached, runs the rest, and writes the table from every cell that has finished,
naming the missing ones and why.

Budgets. Every trained run gets the paper's 10M environment steps times `budget` (stage budgets and
plateau caps scale alike), rounded up to whole episode rounds so that it ends on an episode end with
final.pt. Runs of different budgets live side by side: OUT/runs/<row>/<scenario>/<steps>/seed<k>/, a normal
`flightgnn train` folder (steps is the nominal budget, e.g. 1M, 10M). A cell whose run differs from the
same cell's finished run at a smaller budget only in its length (total_steps, checkpoint_every_steps: one
stage, the rows without a curriculum) goes on from that run's end instead of from step 0: its last.pt, replay,
progress.csv and train.log are copied in and the trainer resumes, exactly, so extending 1M to 10M trains the 9M
left and ends on the run a 10M cell trained from scratch would.

Files under OUT: eval/<cell id>__<episodes>.npz (per-UAV episode totals, the cache that marks a cell
finished), cells/<cell id>__<episodes>.json (how the cell ended: steps, times, attempts, or its error),
progress.log (every progress line), and the table, <name>.md and <name>.json.

Seeds. The table pools the episodes of all training seeds of a row (95 % Wilson / normal intervals over
episodes: evaluation noise) and shows, with more than one seed, the mean and standard deviation of the
per-seed values (training noise); the JSON holds every seed's numbers.
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import glob
import hashlib
import json
import math
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Mapping

import numpy as np

from flightgnn.config import SCENARIOS, ConfigError
from flightgnn.evaluate import EVAL_SEED_BASE
from flightgnn.metrics import EpisodeStats, concat_stats, summarize, write_json
from flightgnn.paths import shown, write_atomic
from flightgnn.sweep import Event, Outcome, progress_line, run_cells

PAPER_STEPS = 10_000_000  # environment steps per run in the paper
EPISODE_STEPS = 250
METRICS = ("success_rate", "collision_rate", "avg_reward", "avg_collision_count")


@dataclass(frozen=True)
class Row:
    """A row of the paper's Table 3: the trainer's algorithm, the scenarios the paper reports it on, and
    its curriculum (None: trained on the cell's own scenario)."""

    name: str
    algo: str
    scenarios: tuple[str, ...]
    curriculum: str | None = None  # "plateau" (presets/curriculum_plateau.toml) | "3M-2M"


PAPER_ROWS = {r.name: r for r in (
    Row("RMADDPG", "rmaddpg", SCENARIOS),
    Row("RMATD3", "rmatd3", SCENARIOS),
    Row("RMAPPO", "rmappo", SCENARIOS),
    Row("InforMAPPO", "informappo", SCENARIOS),
    Row("EC-InforMAPPO", "ec-informappo", SCENARIOS),
    Row("EC-InforMAPPO-CL", "ec-informappo", ("medium", "hard"), "plateau"),
    Row("EC-InforMAPPO-CL-3M-2M", "ec-informappo", ("hard",), "3M-2M"),
)}
REFERENCE_CONTROLLERS = ("greedy", "reactive", "planner")
# the module that defines each controller's behaviour: its content is in the cached evaluation's name, so
# a controller whose code changed is flown again instead of scored from the cache
CONTROLLER_SOURCES = {name: Path(__file__).with_name(f"{module}.py") for name, module in
                      (("greedy", "controllers"), ("reactive", "reactive"), ("planner", "planner"))}
DISTILLED_ROW = "EC-InforMAPPO distilled"
PURE_RL_ROW = "EC-InforMAPPO-CL from an RMATD3 encoder"
REFERENCE_NOTES = {
    "greedy": "controller, trains nothing: flies straight at the target (the floor)",
    "reactive": "controller, trains nothing: observation only, with per-UAV memory",
    "planner": "controller, trains nothing: privileged, reads the scene",
    DISTILLED_ROW: ("DAgger from the reactive controller, its last rounds' escape choices from the privileged "
                    "reactive-guided one (given checkpoint)"),
    PURE_RL_ROW: ("pure RL, no expert: an RMATD3 graph actor's encoder (4M on easy), then MAPPO easy -> medium "
                  "-> hard, crash-terminal returns in all three, the hard stage's rate annealed to 0 "
                  "(given checkpoint)"),
}


# ---------------------------------------------------------------------------------------------- cells
@dataclass(frozen=True)
class Cell:
    """One unit of the table: a training run (row, scenario, seed, nominal steps), a given checkpoint, or a
    controller, scored on `scenario`."""

    row: str
    scenario: str
    seed: int | None = None
    steps: str | None = None  # nominal budget of a trained cell, e.g. "1M" (its folder name)
    checkpoint: str | None = None
    controller: str | None = None

    @property
    def kind(self) -> str:
        return "controller" if self.controller else "checkpoint" if self.checkpoint else "train"

    @property
    def paper(self) -> bool:
        return self.row in PAPER_ROWS

    @property
    def entry(self) -> str:
        """The table entry the cell belongs to (all seeds of a row and scenario share one)."""
        return f"{self.row}/{self.scenario}"

    @property
    def name(self) -> str:
        """Unique among the cells of a sweep; names the cell in progress lines."""
        if self.kind == "train":
            return f"{self.row}/{self.scenario}/{self.steps}/seed{self.seed}"
        return f"{self.row}/{self.scenario}" + (f"/given-{Path(self.checkpoint).stem}" if self.checkpoint else "")

    @property
    def file_id(self) -> str:
        """Names the cell's files (trained cells as earlier versions of this tool named them, so that their
        cached evaluations still count)."""
        row = self.row.replace(" ", "-")
        if self.kind == "train":
            return f"{row}__{self.scenario}__{self.steps}__seed{self.seed}"
        if self.kind == "checkpoint":  # the file's content is in the name: a replaced file is scored anew
            return f"{row}__{self.scenario}__given-{Path(self.checkpoint).stem}-{file_digest(self.checkpoint)}"
        return f"controller-{self.controller}-{file_digest(CONTROLLER_SOURCES[self.controller])}__{self.scenario}"


def file_digest(path: str | Path) -> str:
    """The first 8 hex digits of the file's SHA-256 ("missing" if it does not exist)."""
    p = Path(path)
    if not p.is_file():
        return "missing"
    st = p.stat()
    return _digest(str(p.resolve()), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=64)
def _digest(path: str, mtime_ns: int, size: int) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:8]


@dataclass(frozen=True)
class Settings:
    """What every cell of a sweep shares. cpus: per cell — Ray's num_cpus, torch threads and evaluation
    physics threads. num_envs, scene_pool, checkpoint_every: override the presets' (None: keep);
    presets: (row name, TOML path) pairs that replace a row's trainer preset."""

    out: Path
    budget: float = 1.0
    episodes: int = 1000
    cpus: int = 2
    num_envs: int | None = None
    scene_pool: int | None = None
    checkpoint_every: int | None = None
    presets: tuple[tuple[str, str], ...] = ()

    def __post_init__(self) -> None:
        if not self.budget > 0:
            raise ValueError(f"budget must be > 0, got {self.budget}")
        if self.episodes < 1 or self.cpus < 1:
            raise ValueError(f"episodes and cpus must be >= 1, got {self.episodes} and {self.cpus}")
        unknown = [name for name, _ in self.presets if name not in PAPER_ROWS]
        if unknown:
            raise ValueError(f"preset for {unknown[0]!r}: not a Table 3 row; expected one of {list(PAPER_ROWS)}")

    def preset(self, row: str) -> str | None:
        return dict(self.presets).get(row)

    def run_dir(self, cell: Cell) -> Path:
        return self.out / "runs" / cell.row / cell.scenario / cell.steps / f"seed{cell.seed}"

    def eval_path(self, cell: Cell) -> Path:
        return self.out / "eval" / f"{cell.file_id}__{self.episodes}.npz"

    def record_path(self, cell: Cell) -> Path:
        return self.out / "cells" / f"{cell.file_id}__{self.episodes}.json"


def steps_label(budget: float) -> str:
    """The nominal steps of a budget as a folder name: 0.1 -> "1M", 1 -> "10M", 0.25 -> "2.5M", 1e-5 -> "100"."""
    steps = round(PAPER_STEPS * budget)
    for unit, suffix in ((1_000_000, "M"), (1_000, "k")):
        if steps >= unit:
            return f"{steps / unit:g}{suffix}"
    return str(max(steps, 1))


def plan_cells(rows: Iterable[str], scenarios: Iterable[str], seeds: Iterable[int], budget: float, *,
               use: Mapping[str, str] | None = None, controllers: Iterable[str] = REFERENCE_CONTROLLERS,
               distilled: str | None = None, pure_rl: str | None = None) -> list[Cell]:
    """The cells of a sweep, in table order: each paper row's cells on the requested scenarios (one per
    training seed, or the given checkpoint of `use` {"ROW/SCENARIO": path}), then the controllers, then
    the distilled and the pure-RL checkpoints (None: no such row) on every requested scenario."""
    use, scenarios, seeds = dict(use or {}), list(scenarios), list(seeds)
    cells = []
    for name in rows:
        for scenario in (s for s in scenarios if s in PAPER_ROWS[name].scenarios):
            given = use.get(f"{name}/{scenario}")
            if given is not None:
                cells.append(Cell(name, scenario, checkpoint=str(given)))
            else:
                cells += [Cell(name, scenario, seed=seed, steps=steps_label(budget)) for seed in seeds]
    for controller in controllers:
        cells += [Cell(f"{controller} controller", s, controller=controller) for s in scenarios]
    if distilled is not None:
        cells += [Cell(DISTILLED_ROW, s, checkpoint=str(distilled)) for s in scenarios]
    if pure_rl is not None:
        cells += [Cell(PURE_RL_ROW, s, checkpoint=str(pure_rl)) for s in scenarios]
    return cells


def with_finished(cells: list[Cell], plan: Iterable[Cell], settings: Settings) -> list[Cell]:
    """The cells of a table: this sweep's, every paper cell of `plan` (finished or missing) and every other cell
    of `plan` whose evaluation is cached, in the plan's order; so a sweep of a few cells rewrites a table that
    keeps the cells finished before and names the paper cells still missing."""
    names = {cell.name for cell in cells}
    plan = list(plan)
    table = [cell for cell in plan if cell.name in names or cell.paper or settings.eval_path(cell).exists()]
    planned = {cell.name for cell in plan}
    return table + [cell for cell in cells if cell.name not in planned]


def parse_use(items: Iterable[str], seeds: list[int]) -> dict[str, str]:
    """--use ROW/SCENARIO=CHECKPOINT (ROW=CHECKPOINT for a row with one cell) -> {"ROW/SCENARIO": path}, each
    checked: a paper cell, an existing checkpoint of the row's trainer algorithm."""
    from flightgnn.checkpoint import load_checkpoint

    items = list(items)
    if items and len(seeds) != 1:
        raise ValueError("--use replaces a run, so it needs a single training seed (--seeds K)")
    use = {}
    for item in items:
        key, sep, path = item.partition("=")
        name, _, scenario = key.partition("/")
        row = PAPER_ROWS.get(name)
        if not sep or row is None:
            raise ValueError(f"--use {item!r}: expected ROW/SCENARIO=CHECKPOINT with ROW one of {list(PAPER_ROWS)}")
        if not scenario and len(row.scenarios) == 1:
            scenario = row.scenarios[0]
        if scenario not in row.scenarios:
            raise ValueError(f"--use {item!r}: {name} is a Table 3 row on {' and '.join(row.scenarios)} only "
                             f"(ROW/SCENARIO=CHECKPOINT)")
        ck = load_checkpoint(path)  # CheckpointError names a missing or broken file
        if ck.get("algo") != row.algo:
            raise ValueError(f"--use {item!r}: the checkpoint is {ck.get('algo')!r}, {name} is {row.algo!r}")
        use[f"{name}/{scenario}"] = path
    return use


# ---------------------------------------------------------------------------------------------- training
def _round_up(steps: float, quantum: int) -> int:
    return max(quantum, int(math.ceil(steps / quantum)) * quantum)


def _curriculum_stages(row: Row, scenario: str, budget: float, quantum: int):
    """The stages of a curriculum cell, ending on `scenario`; stage budgets scaled by `budget`."""
    from flightgnn.train import Stage, load_curriculum, parse_steps, stages_from_budgets

    if row.curriculum == "3M-2M":
        return stages_from_budgets([_round_up(parse_steps(b) * budget, quantum) for b in ("3M", "2M")])
    stages = load_curriculum(row.curriculum)
    before = stages[:[s.scenario for s in stages].index(scenario)]
    scale = lambda s: None if s is None else _round_up(s * budget, quantum)  # noqa: E731
    return tuple(dataclasses.replace(s, steps=scale(s.steps), min_steps=scale(s.min_steps) if s.min_steps else 0)
                 for s in before) + (Stage(scenario),)


def run_config(name: str, scenario: str, seed: int, budget: float, num_envs: int | None = None,
               scene_pool: int | None = None, threads: int | None = None, checkpoint_every: int | None = None,
               preset: str | None = None):
    """The training config of the Table 3 cell (row `name`, `scenario`); num_envs, scene_pool, threads and
    checkpoint_every (environment steps) override the preset's (`preset`: another TOML) when given."""
    from flightgnn import offpolicy
    from flightgnn.train import Stage, load_train_config

    row = PAPER_ROWS[name]
    if scenario not in row.scenarios:
        raise ConfigError(f"{name} has no {scenario} cell in Table 3 (only {', '.join(row.scenarios)})")
    common = dict(seed=seed, num_envs=num_envs, scene_pool=scene_pool, threads=threads)
    load = offpolicy.load_offpolicy_config if row.algo in offpolicy.OFFPOLICY_ALGOS else load_train_config
    probe = load(row.algo, (Stage(scenario),), preset, **common)
    quantum = probe.num_envs * EPISODE_STEPS  # whole episode rounds (rollouts tile the episodes)
    total = _round_up(PAPER_STEPS * budget, quantum)
    stages = (Stage(scenario),) if row.curriculum is None else _curriculum_stages(row, scenario, budget, quantum)
    every = min(total, checkpoint_every or probe.checkpoint_every_steps)
    return load(row.algo, stages, preset, total_steps=total, checkpoint_every_steps=every, **common)


def _train(cfg, run: Path, on_checkpoint: Callable[[int, float], None]) -> None:
    """Train (or resume from run/last.pt) to cfg.total_steps; on_checkpoint(step, wall_s) after each last.pt.
    The trainers' log goes to run/train.log."""
    from flightgnn import offpolicy
    from flightgnn.train import Trainer

    base = offpolicy.OffPolicyTrainer if cfg.algo in offpolicy.OFFPOLICY_ALGOS else Trainer

    class Reporting(base):  # the trainers call save("last.pt") for every checkpoint
        def save(self, name: str = "last.pt") -> Path:
            path = super().save(name)
            if name == "last.pt":
                on_checkpoint(self.step, self.wall_s)
            return path

    run.mkdir(parents=True, exist_ok=True)
    with (run / "train.log").open("a") as log_file:
        def log(line: str) -> None:
            log_file.write(f"{datetime.datetime.now():%Y-%m-%d %H:%M:%S} {line}\n")
            log_file.flush()

        trainer = Reporting(cfg, run, progress=False, tensorboard=False, log=log)
        try:
            trainer.run(resume=True)
        finally:
            trainer.close()


_LENGTH_ONLY = ("total_steps", "checkpoint_every_steps")  # set when a run stops and saves, not what it learns


def _same_but_length(a: dict, b: dict) -> bool:
    return all(a.get(k) == b.get(k) for k in {*a, *b} - set(_LENGTH_ONLY))


def shorter_run(cell: Cell, cfg, settings: Settings) -> Path | None:
    """The same cell's finished run at a smaller budget that the run of `cfg` can go on from: its config equal
    but for _LENGTH_ONLY, its last step below cfg.total_steps (the one with the most steps), or None."""
    from flightgnn.checkpoint import load_checkpoint

    want = json.loads(json.dumps(cfg.to_dict()))
    best, best_step = None, 0
    pattern = f"{glob.escape(str(settings.out / 'runs' / cell.row / cell.scenario))}/*/seed{cell.seed}"
    for run in sorted(Path(p) for p in glob.glob(pattern)):
        if run == settings.run_dir(cell) or not all((run / f).exists() for f in ("final.pt", "last.pt", "config.json")):
            continue
        if not _same_but_length(json.loads((run / "config.json").read_text()), want):
            continue
        step = int(load_checkpoint(run / "last.pt")["step"])
        if best_step < step < cfg.total_steps:
            best, best_step = run, step
    return best


def _continue_from(shorter: Path, run: Path) -> None:
    """Copy what a resume reads from the finished run `shorter` into `run`; last.pt last and by rename, so a
    copy cut short leaves no last.pt and the next attempt copies again."""
    run.mkdir(parents=True, exist_ok=True)
    for name in ("train.log", "progress.csv", "last.replay.pt", "last.pt"):
        if (shorter / name).exists():
            shutil.copy2(shorter / name, run / f"{name}.part")
            os.replace(run / f"{name}.part", run / name)


def _train_cell(cell: Cell, settings: Settings, report) -> tuple[Path, dict]:
    from flightgnn.checkpoint import load_checkpoint

    run = settings.run_dir(cell)
    final = run / "final.pt"
    if final.exists():
        report("start", f"trained already ({final}): evaluating only")
    else:
        cfg = run_config(cell.row, cell.scenario, cell.seed, settings.budget, settings.num_envs,
                         settings.scene_pool, settings.cpus, settings.checkpoint_every, settings.preset(cell.row))
        last = run / "last.pt"
        shorter = None if last.exists() else shorter_run(cell, cfg, settings)
        if shorter is not None:
            _continue_from(shorter, run)
        resume_step = int(load_checkpoint(last)["step"]) if last.exists() else 0
        stages = " -> ".join(s.scenario for s in cfg.stages)
        resuming = (f", going on from the end of the finished run {shorter} at step {resume_step:,}" if shorter
                    else f", resuming from its checkpoint at step {resume_step:,}" if resume_step else "")
        report("start", f"training {cfg.algo} ({stages}) to {cfg.total_steps:,} steps in {run}{resuming}",
               resume_step=resume_step, total_steps=cfg.total_steps)
        reported = {"step": resume_step}

        def on_checkpoint(step: int, wall_s: float) -> None:
            if step != reported["step"]:  # a run's end saves last.pt twice at the same step
                reported["step"] = step
                report("checkpoint", f"step {step:,} of {cfg.total_steps:,} ({100 * step / cfg.total_steps:.0f} %), "
                                     f"{_duration(wall_s)} of training", step=step, total_steps=cfg.total_steps)

        _train(cfg, run, on_checkpoint)
    ck = load_checkpoint(final)
    return final, {"trained_steps": int(ck["step"]), "train_wall_s": ck.get("wall_s")}


def run_cell(cell: Cell, settings: Settings, report) -> dict:
    """All the work of one cell (see the module docstring): {"stats": the evaluation's per-UAV arrays,
    "trained_steps", "train_wall_s", "eval_wall_s", "summary"}. Safe to run again after any interruption."""
    import torch

    from flightgnn.controllers import get_controller
    from flightgnn.evaluate import run_episodes
    from flightgnn.policy import load_policy

    torch.set_num_threads(settings.cpus)
    facts: dict = {"trained_steps": 0, "train_wall_s": None}
    if cell.kind == "train":
        policy_path, facts = _train_cell(cell, settings, report)
    elif cell.kind == "checkpoint":
        report("start", f"scoring the given checkpoint {cell.checkpoint}")
        policy_path, facts = Path(cell.checkpoint), checkpoint_facts(cell.checkpoint)
    else:
        report("start", f"flying the {cell.controller} controller")
    report("evaluate", f"{settings.episodes} episodes on {cell.scenario}")
    t0 = time.perf_counter()
    policy = get_controller(cell.controller) if cell.controller else load_policy(policy_path)
    stats, _ = run_episodes(policy, cell.scenario, settings.episodes, seed=EVAL_SEED_BASE,
                            num_envs=min(100, settings.episodes), nthread=settings.cpus)
    m = summarize(stats)
    return {**facts, "eval_wall_s": time.perf_counter() - t0,
            "stats": {f.name: getattr(stats, f.name) for f in dataclasses.fields(EpisodeStats)},
            "summary": f"success {100 * m['success_rate']:.1f} %, collision rate {100 * m['collision_rate']:.1f} % "
                       f"over {m['episodes']} episodes"}


def checkpoint_facts(path: str | Path) -> dict:
    """Trained steps and training time (None when the file does not keep it) of a checkpoint."""
    from flightgnn.checkpoint import load_checkpoint

    ck = load_checkpoint(path)
    return {"trained_steps": int(ck["step"]), "train_wall_s": ck.get("wall_s")}


# ---------------------------------------------------------------------------------------------- the sweep
def reproduce(settings: Settings, cells: list[Cell], *, paper: dict | None = None, given_only: bool = False,
              ray: str | None = None, retries: int = 3, local_cpus: int | None = None,
              time_limit_s: float | None = None, on_event: Callable[[Event], None] | None = None,
              table_name: str = "table3", command: str = "", table_plan: Iterable[Cell] = ()) -> dict:
    """Run every cell that has not finished (on Ray, or here one after another), then write
    OUT/<table_name>.md and .json from all finished cells; returns the table (the JSON's content) with
    "outcomes": {cell name: status} of the cells run now. given_only: train nothing (given checkpoints,
    finished runs and controllers are still scored). on_event: called with every progress event, after its
    line is printed and appended to OUT/progress.log. table_plan: the whole table's cells, of which the
    finished ones join this sweep's in the table."""
    settings.out.mkdir(parents=True, exist_ok=True)
    log_path = settings.out / "progress.log"

    def handle(event: Event) -> None:
        line = progress_line(event)
        print(line, flush=True)
        with log_path.open("a") as f:
            f.write(line + "\n")
        if on_event is not None:
            on_event(event)

    todo, not_run = {}, {}
    for cell in cells:
        if settings.eval_path(cell).exists():
            handle(Event(cell.name, "cached", f"finished before: {settings.eval_path(cell)}", time.time()))
        elif given_only and cell.kind == "train" and not (settings.run_dir(cell) / "final.pt").exists():
            not_run[cell.name] = _not_run_reason(cell, settings)
        else:
            todo[cell.name] = cell
    # what a worker reads, as absolute paths: its working folder need not be this process's
    work = _Work(dataclasses.replace(settings, out=settings.out.resolve(),
                                     presets=tuple((row, str(Path(path).resolve())) for row, path in settings.presets)))
    payload = {name: dataclasses.replace(c, checkpoint=str(Path(c.checkpoint).resolve())) if c.checkpoint else c
               for name, c in todo.items()}
    outcomes = run_cells(payload, work, ray=ray, cpus_per_cell=settings.cpus, retries=retries,
                         local_cpus=local_cpus, time_limit_s=time_limit_s, on_event=handle,
                         on_outcome=lambda name, outcome: _record(settings, todo[name], outcome))
    table_cells, swept = with_finished(cells, table_plan, settings), {cell.name for cell in cells}
    for cell in table_cells:
        if cell.name not in swept and not settings.eval_path(cell).exists():
            not_run[cell.name] = _not_run_reason(cell, settings, "not in this sweep")
    table = assemble(table_cells, settings, paper, not_run, command=command)
    write_json(settings.out / f"{table_name}.json", table)
    write_atomic(settings.out / f"{table_name}.md", markdown(table))
    return {**table, "outcomes": {name: o.status for name, o in outcomes.items()}}


@dataclass(frozen=True)
class _Work:
    """run_cell bound to the sweep's settings (a picklable callable for Ray)."""

    settings: Settings

    def __call__(self, cell: Cell, report) -> dict:
        return run_cell(cell, self.settings, report)


def _record(settings: Settings, cell: Cell, outcome: Outcome) -> None:
    """Keep what a cell's run ended with: the evaluation (npz, the finished mark) and its record (json)."""
    record = {"cell": cell.name, "status": outcome.status, "attempts": outcome.attempts,
              "ended_utc": f"{datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M:%S}"}
    if outcome.status == "done":
        res = outcome.result
        path = settings.eval_path(cell)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.stem}.tmp.npz")
        np.savez(tmp, **res["stats"])
        tmp.replace(path)
        record.update({k: res[k] for k in ("trained_steps", "train_wall_s", "eval_wall_s")})
    else:
        record.update(reason=outcome.reason, detail=outcome.detail)
    write_json(settings.record_path(cell), record)


def _checkpoint_note(cell: Cell, settings: Settings) -> str:
    """Where an unfinished cell's run stands ("" when it has no checkpoint): what a rerun resumes from."""
    from flightgnn.checkpoint import CheckpointError, load_checkpoint

    last = settings.run_dir(cell) / "last.pt"
    if not last.exists():
        return ""
    try:
        return f"its last checkpoint is at step {int(load_checkpoint(last)['step']):,} ({shown(last)})"
    except CheckpointError as exc:
        return f"its last checkpoint is unreadable ({exc})"


def _not_run_reason(cell: Cell, settings: Settings, why: str = "--given-only, no checkpoint given") -> str:
    record = _read_record(settings, cell)
    checkpoint = _checkpoint_note(cell, settings)
    if record.get("status") == "interrupted" and record.get("attempts") == 0 and not checkpoint:
        return "not trained yet (an earlier sweep was stopped before this cell started)"
    if record.get("status") in ("failed", "interrupted"):
        return f"{record['status']} in an earlier sweep: {record.get('reason', '?')}" + (f"; {checkpoint}" if checkpoint else "")
    if checkpoint:
        return f"unfinished: {checkpoint}; a sweep of this cell without --given-only resumes it"
    return f"not trained yet ({why})"


def _missing_reason(cell: Cell, settings: Settings) -> str:
    record = _read_record(settings, cell)
    if record.get("status") in ("failed", "interrupted"):
        checkpoint = _checkpoint_note(cell, settings)
        return f"{record['status']}: {record.get('reason', '?')}" + (f"; {checkpoint}" if checkpoint else "")
    return "not run"


def _read_record(settings: Settings, cell: Cell) -> dict:
    path = settings.record_path(cell)
    return json.loads(path.read_text()) if path.exists() else {}


def _load_stats(path: Path) -> EpisodeStats:
    with np.load(path) as d:
        return EpisodeStats(d["returns"], d["collisions"], d["arrived"], d["scene_seeds"])


# ---------------------------------------------------------------------------------------------- the table
def load_paper(path: str | Path) -> dict:
    """The paper's Table 3 ({"source": ..., "rows": [{"algorithm", "scenario", "avg_reward", "success_pct",
    "collision_pct"}]}) as {"source": str, "cells": {"ROW/SCENARIO": {...}}}; every row a paper cell."""
    data = json.loads(Path(path).read_text())
    cells = {}
    for r in data.get("rows", []):
        row = PAPER_ROWS.get(r.get("algorithm"))
        if row is None or r.get("scenario") not in row.scenarios:
            raise ValueError(f"{path}: {r.get('algorithm')}/{r.get('scenario')} is not a Table 3 cell of this tool")
        cells[f"{row.name}/{r['scenario']}"] = {k: float(r[k]) for k in ("success_pct", "collision_pct", "avg_reward")}
    return {"source": data.get("source", str(path)), "file": str(path), "cells": cells}


def _entry_metrics(done: list[tuple[Cell, EpisodeStats, dict]], settings: Settings) -> dict:
    """Pooled metrics over the finished seeds of one entry, with every seed's values and their spread."""
    m = summarize(concat_stats([s for _, s, _ in done]))
    per_seed = [summarize(s) for _, s, _ in done]
    m["per_seed"] = {k: [p[k] for p in per_seed] for k in METRICS}
    if len(done) > 1:
        m["seed_mean"] = {k: float(np.mean(v)) for k, v in m["per_seed"].items()}
        m["seed_std"] = {k: float(np.std(v, ddof=1)) for k, v in m["per_seed"].items()}
    cell = done[0][0]
    m.update(seeds=[c.seed for c, _, _ in done] if cell.kind == "train" else None,
             trained_steps=[f["trained_steps"] for _, _, f in done],
             train_wall_s=[f.get("train_wall_s") for _, _, f in done],
             eval_wall_s=[f.get("eval_wall_s") for _, _, f in done],
             episodes_per_seed=settings.episodes, first_eval_seed=EVAL_SEED_BASE)
    if cell.kind == "train":
        m["budget"] = settings.budget
    elif cell.kind == "checkpoint":
        m["checkpoint"] = cell.checkpoint
    else:
        m["controller"] = cell.controller
    return m


def _facts(cell: Cell, settings: Settings) -> dict:
    """Trained steps and times of a finished cell: its record, else (an evaluation cached by an older
    version of this tool) what its checkpoint says."""
    record = _read_record(settings, cell)
    if record.get("status") == "done":
        return record
    if cell.kind == "controller":
        return {"trained_steps": 0}
    path = cell.checkpoint or settings.run_dir(cell) / "final.pt"
    return checkpoint_facts(path)


def assemble(cells: list[Cell], settings: Settings, paper: dict | None = None,
             not_run: Mapping[str, str] | None = None, command: str = "") -> dict:
    """The table from every finished cell (its evaluation cached under OUT/eval): {"meta", "cells":
    {"ROW/SCENARIO": metrics}, "missing": {"ROW/SCENARIO": {"reason", ...}}}. A paper cell carries the
    paper's numbers and our difference to them."""
    not_run = dict(not_run or {})
    groups: dict[str, list[Cell]] = {}
    for cell in cells:
        groups.setdefault(cell.entry, []).append(cell)
    entries, missing = {}, {}
    for entry, group in groups.items():
        first = group[0]
        base = {"algorithm": first.row, "scenario": first.scenario, "paper_row": first.paper,
                "kind": first.kind, "note": REFERENCE_NOTES.get(first.controller or first.row, "")}
        if first.paper and paper is not None and entry in paper["cells"]:
            base["paper"] = paper["cells"][entry]
        done, why = [], {}
        for cell in group:
            path = settings.eval_path(cell)
            if path.exists():
                done.append((cell, _load_stats(path), _facts(cell, settings)))
            else:
                why[cell.name] = not_run.get(cell.name) or _missing_reason(cell, settings)
        if not done:
            missing[entry] = {**base, "reason": "; ".join(dict.fromkeys(why.values())), "cells": why}
            continue
        m = {**base, **_entry_metrics(done, settings)}
        if why:
            m["missing_cells"] = why
        if "paper" in base:
            p = base["paper"]
            m["paper_difference"] = {"success_pct": 100 * m["success_rate"] - p["success_pct"],
                                     "collision_pct": 100 * m["collision_rate"] - p["collision_pct"],
                                     "avg_reward": m["avg_reward"] - p["avg_reward"]}
        entries[entry] = m
    paper_cells = [f"{r.name}/{s}" for r in PAPER_ROWS.values() for s in r.scenarios]
    meta = {"order": list(groups), "budget": settings.budget, "nominal_steps": steps_label(settings.budget),
            "trained_cells_finished": sum(len(m["trained_steps"]) for m in entries.values() if m["kind"] == "train"),
            "seeds": sorted({c.seed for c in cells if c.kind == "train"}), "episodes": settings.episodes,
            "first_eval_seed": EVAL_SEED_BASE, "scenarios": [s for s in SCENARIOS if any(c.scenario == s for c in cells)],
            "paper_source": paper["source"] if paper else None, "paper_file": paper["file"] if paper else None,
            "paper_cells_finished": sorted(e for e in entries if e in paper_cells),
            "paper_cells_total": len(paper_cells), "command": command,
            "written_utc": f"{datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M}"}
    return {"meta": meta, "cells": entries, "missing": missing}


def _duration(seconds: float | None) -> str:
    if seconds is None or not math.isfinite(seconds):
        return "–"
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def _value(m: dict, key: str, scale: float, digits: int) -> str:
    """Pooled value with its 95 % interval; with several seeds, mean ± standard deviation over seeds."""
    if "seed_std" in m:
        return f"{scale * m['seed_mean'][key]:.{digits}f} ± {scale * m['seed_std'][key]:.{digits}f}"
    lo, hi = m[f"{key}_ci95"]
    return f"{scale * m[key]:.{digits}f} [{scale * lo:.{digits}f}, {scale * hi:.{digits}f}]"


def _steps(values: list) -> str:
    unique = list(dict.fromkeys(values))
    return ", ".join(f"{v:,}" for v in unique) if any(unique) else "–"


def markdown(table: dict) -> str:
    """Table 3 as Markdown: one table per scenario; paper rows in the paper's order (missing cells with
    their reason), then the reference rows."""
    meta = table["meta"]
    with_paper = meta["paper_source"] is not None
    trained = (f"Cells trained by this tool: {meta['nominal_steps']} environment steps each (budget {meta['budget']:g} "
               f"× the paper's 10M), training seeds {meta['seeds']}; given checkpoints state their own steps."
               if meta["trained_cells_finished"] else
               "No cell trained by this tool has finished: every row states the steps of its own checkpoint.")
    lines = ["# Table 3 (reproduction)", "",
             f"{len(meta['paper_cells_finished'])} of the paper's {meta['paper_cells_total']} cells finished. "
             f"{trained} {meta['episodes']} "
             f"evaluation episodes per seed on scene seeds {meta['first_eval_seed']:,} + k, the same for every row; "
             f"deterministic policies. Rates in %, reward per UAV per episode; brackets are 95 % intervals over the "
             f"episodes (Wilson for rates), and with several seeds a value is the mean ± standard deviation over "
             f"seeds. Δ = ours − paper.", ""]
    if with_paper:
        lines += [f"Paper: {meta['paper_source']} (`{meta['paper_file']}`).", ""]
    else:
        lines += ["No paper column: no paper file was given (`--paper`).", ""]
    lines += [f"Written {meta['written_utc']} UTC by `{meta['command']}`." if meta["command"] else
              f"Written {meta['written_utc']} UTC.", ""]
    paper_head = ("| algorithm | success % | paper | Δ | collision rate % | paper | Δ | avg reward | paper | Δ "
                  "| avg collision count | trained steps | train time | notes |")
    for scenario in meta["scenarios"]:
        lines += [f"## {scenario}", "", paper_head, "|" + "---|" * (paper_head.count("|") - 1)]
        for key in meta["order"]:
            m = table["cells"].get(key) or table["missing"][key]
            if m["scenario"] == scenario:
                lines.append(_md_row(m, key in table["missing"], with_paper))
        lines.append("")
    if table["missing"]:
        lines += ["Missing cells:", ""]
        lines += [f"- {key}: {m['reason']}" for key, m in table["missing"].items()] + [""]
    partial = {k: m["missing_cells"] for k, m in table["cells"].items() if "missing_cells" in m}
    if partial:
        lines += ["Rows with some seeds missing (the row shows the finished seeds):", ""]
        lines += [f"- {k}: " + "; ".join(f"{c} {r}" for c, r in why.items()) for k, why in partial.items()] + [""]
    given = {k: m["checkpoint"] for k, m in table["cells"].items() if m["kind"] == "checkpoint"}
    if given:
        lines += ["Scored from given checkpoints (trained with `flightgnn train` and the same presets, or "
                  "distilled; not by this run of the tool):", ""]
        lines += [f"- {k}: `{path}`" for k, path in given.items()] + [""]
    lines += ["Rows marked *not the paper's* are references: the controllers train nothing "
              "(flightgnn/controllers.py), the distilled policy learned from the reactive controller, the pure-RL "
              "policy's encoder was trained by RMATD3 before MAPPO (README, \"The pure-RL policy\").", ""]
    return "\n".join(lines)


_COMPARED = (("success_rate", "success_pct", 100, 1), ("collision_rate", "collision_pct", 100, 1),
             ("avg_reward", "avg_reward", 1, 1))  # (our key, the paper's key, scale, digits)


def _md_row(m: dict, missing: bool, with_paper: bool) -> str:
    p = m.get("paper") if with_paper else None
    if not m["paper_row"]:
        note = f"*not the paper's*: {m['note']}"
    else:
        note = "given checkpoint" if m["kind"] == "checkpoint" else ""
    cells = []
    for key, pkey, scale, digits in _COMPARED:
        if missing:
            ours = "**missing**" if key == "success_rate" else "–"
        else:
            ours = _value(m, key, scale, digits)
        theirs = f"{p[pkey]:.{digits if scale == 100 else 2}f}" if p else "–"
        delta = "–" if missing or not p else f"{m['paper_difference'][pkey]:+.1f}"
        cells += [ours, theirs, delta]
    if missing:
        cells += ["–", "–", "–", m["reason"]]
    else:
        seeds = f"{len(m['seeds'])} seeds; " if m["seeds"] and len(m["seeds"]) > 1 else ""
        controller = m["kind"] == "controller"
        cells += [_value(m, "avg_collision_count", 1, 2), "controller" if controller else _steps(m["trained_steps"]),
                  "–" if controller else ", ".join(_duration(t) for t in m["train_wall_s"]), f"{seeds}{note}"]
    return "| " + " | ".join([m["algorithm"], *cells]) + " |"
