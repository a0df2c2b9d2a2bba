"""Table 3 (flightgnn.table3, tools/reproduce_table3.py) without Ray: cells and budgets, one cell after
another at a tiny budget, cached cells never run again, an unfinished run resumed, given checkpoints and
controllers, the paper column, seeds' mean and spread, missing cells with their reasons, a sweep stopped by
SIGTERM (also on Ray) as by Ctrl-C. The Ray sweep itself: tests/test_table3_ray.py."""

import dataclasses
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from flightgnn import table3
from flightgnn.checkpoint import save_checkpoint
from flightgnn.metrics import EpisodeStats, write_json
from flightgnn.sweep import INTERRUPTED, NOT_STARTED, Event, progress_line, run_cells, stopped_as_by_ctrl_c

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "results" / "table3" / "paper_table3.json"
PAPER_CELLS = {f"{name}/{s}" for name, row in table3.PAPER_ROWS.items() for s in row.scenarios}
TINY = ["--seeds", "0", "--num-envs", "1", "--scene-pool", "1", "--cpus-per-cell", "1", "--budget", "1e-5",
        "--episodes", "1", "--ray", "none", "--controllers", "--distilled", "none", "--pure-rl", "none"]


@pytest.fixture
def tool(load_tool):
    return load_tool("reproduce_table3")


def test_the_cells_are_the_papers_eighteen_plus_the_references():
    cells = table3.plan_cells(table3.PAPER_ROWS, ("easy", "medium", "hard"), [0], 0.1, distilled="d.pt",
                              pure_rl="p.pt")
    paper = [c.entry for c in cells if c.paper]
    assert len(paper) == 18 == len(set(paper))
    assert [c.scenario for c in cells if c.row == "EC-InforMAPPO-CL"] == ["medium", "hard"]
    assert [c.scenario for c in cells if c.row == "EC-InforMAPPO-CL-3M-2M"] == ["hard"]
    refs = [c.entry for c in cells if not c.paper]
    assert refs == [f"{r}/{s}" for r in ("greedy controller", "reactive controller", "planner controller",
                                         table3.DISTILLED_ROW, table3.PURE_RL_ROW) for s in ("easy", "medium", "hard")]
    data = json.loads(PAPER.read_text())
    assert {f"{r['algorithm']}/{r['scenario']}" for r in data["rows"]} == set(paper)
    shared = ROOT.parent / "shared" / "paper_table3.json"  # the shipped copy is the shared file, verbatim
    if shared.exists():
        assert json.loads(shared.read_text()) == data
    seeds = table3.plan_cells(["RMAPPO"], ["hard"], [0, 1, 2], 1.0, controllers=())
    assert [c.name for c in seeds] == [f"RMAPPO/hard/10M/seed{k}" for k in range(3)]


def test_budget_scales_steps_and_stage_budgets():
    cfg = table3.run_config("EC-InforMAPPO-CL-3M-2M", "hard", seed=1, budget=0.1)
    assert cfg.total_steps == 1_000_000 and cfg.seed == 1
    assert [(s.scenario, s.steps) for s in cfg.stages] == [("easy", 300_000), ("medium", 200_000), ("hard", None)]
    hard = table3.run_config("EC-InforMAPPO-CL", "hard", seed=0, budget=0.1)
    assert [s.scenario for s in hard.stages] == ["easy", "medium", "hard"]
    assert hard.stages[0].steps == 400_000 and hard.stages[0].min_steps == 60_000  # 50k rounded to 20k rounds
    medium = table3.run_config("EC-InforMAPPO-CL", "medium", seed=0, budget=0.1)
    assert [(s.scenario, s.steps) for s in medium.stages] == [("easy", 400_000), ("medium", None)]
    assert medium.stages[0].success_threshold == 0.9 and medium.stages[1].success_threshold is None
    op = table3.run_config("RMADDPG", "medium", seed=0, budget=0.01, checkpoint_every=8_000)
    assert op.total_steps == 104_000 and op.stages[0].scenario == "medium"  # whole rounds of 32 x 250 steps
    assert op.checkpoint_every_steps == 8_000
    with pytest.raises(ValueError, match="no easy cell"):
        table3.run_config("EC-InforMAPPO-CL", "easy", seed=0, budget=0.1)
    assert [table3.steps_label(b) for b in (0.1, 1, 0.25, 1e-5, 0.05)] == ["1M", "10M", "2.5M", "100", "500k"]


def test_tiny_sweep_one_cell_after_another_then_cached_then_resumed(tmp_path, tool, monkeypatch, capsys):
    args = ["--out", str(tmp_path), "--algos", "RMATD3", "EC-InforMAPPO-CL-3M-2M", "--scenarios", "hard", *TINY]
    assert tool.main(args) == 0
    data = json.loads((tmp_path / "table3.json").read_text())
    assert set(data["cells"]) == {"RMATD3/hard", "EC-InforMAPPO-CL-3M-2M/hard"}
    assert set(data["missing"]) == PAPER_CELLS - set(data["cells"])  # the rest of the table, named
    assert data["missing"]["RMAPPO/easy"]["reason"] == "not trained yet (not in this sweep)"
    for m in data["cells"].values():
        for key in ("success_rate", "collision_rate", "avg_reward", "avg_collision_count", "episodes"):
            assert key in m
        assert m["episodes"] == 1 and m["trained_steps"] == [250] and m["paper_row"] and "paper_difference" in m
    assert data["cells"]["RMATD3/hard"]["paper"] == {"success_pct": 18.6, "collision_pct": 4.4, "avg_reward": 60.75}
    md = (tmp_path / "table3.md").read_text()
    assert "## hard" in md and "| RMATD3 |" in md and "| EC-InforMAPPO-CL-3M-2M |" in md and "2 of the paper's 18" in md
    run = tmp_path / "runs" / "RMATD3" / "hard" / "100" / "seed0"
    assert (run / "final.pt").exists() and (run / "train.log").exists()
    out = capsys.readouterr().out
    assert out.count(" start (attempt 1") == 2 and out.count(" checkpoint ") == 2 and out.count(" end: success") == 2
    log = (tmp_path / "progress.log").read_text().splitlines()
    assert len(log) == 8 and all(line in out for line in log)  # start, checkpoint, evaluate, end per cell

    # everything finished: a second pass runs no cell
    monkeypatch.setattr(table3, "run_cell", lambda *a: pytest.fail("a finished cell was run again"))
    assert tool.main(args) == 0
    assert capsys.readouterr().out.count(" cached: finished before") == 2
    again = json.loads((tmp_path / "table3.json").read_text())
    assert again["cells"] == data["cells"]
    # a run of other cells rewrites the table with them and keeps the cells finished before
    assert tool.main(["--out", str(tmp_path), "--algos", "InforMAPPO", "--scenarios", "easy", "--given-only",
                      *TINY]) == 0
    other = json.loads((tmp_path / "table3.json").read_text())
    assert other["cells"] == data["cells"] and set(other["missing"]) == set(data["missing"])
    assert "| RMATD3 |" in (tmp_path / "table3.md").read_text()
    monkeypatch.undo()

    # an interrupted run (last.pt, no final.pt, no evaluation) resumes, it does not restart
    (run / "final.pt").unlink()
    next((tmp_path / "eval").glob("RMATD3__hard__*")).unlink()
    resumed = []

    def fake_train(cfg, out, on_checkpoint):
        resumed.append(out)
        (out / "final.pt").write_bytes((out / "last.pt").read_bytes())

    monkeypatch.setattr(table3, "_train", fake_train)
    assert tool.main(args) == 0
    assert resumed == [run]
    assert "resuming from its checkpoint at step 250" in capsys.readouterr().out


def test_use_scores_a_given_checkpoint_and_given_only_lists_the_rest(tmp_path, tool, capsys):
    from flightgnn.checkpoint import save_checkpoint
    from flightgnn.nets import ModelConfig, build_actor

    cfg = ModelConfig(algo="informappo")
    ckpt = save_checkpoint(tmp_path / "given.pt", {"algo": "informappo", "model": cfg.to_dict(),
                                                   "actor": build_actor(cfg).state_dict(), "step": 123_000})
    out = tmp_path / "t3"
    # a stopped sweep's records: a cell it never started, and one it stopped while it trained (no checkpoint yet)
    (out / "cells").mkdir(parents=True)
    for cell, attempts in (("RMATD3__easy__10M__seed0", 0), ("RMADDPG__easy__10M__seed0", 1)):
        (out / "cells" / f"{cell}__2.json").write_text(json.dumps(
            {"status": "interrupted", "attempts": attempts, "reason": "stopped (Ctrl-C or SIGTERM) before it finished"}))
    args = ["--out", str(out), "--scenarios", "easy", "--episodes", "2", "--ray", "none", "--controllers",
            "--distilled", "none", "--pure-rl", "none", "--given-only", "--use", f"InforMAPPO/easy={ckpt}"]
    assert tool.main(args) == 0
    data = json.loads((out / "table3.json").read_text())
    m = data["cells"]["InforMAPPO/easy"]
    assert m["trained_steps"] == [123_000] and m["checkpoint"] == str(ckpt) and m["episodes"] == 2
    assert set(data["cells"]) == {"InforMAPPO/easy"}
    assert set(data["missing"]) == PAPER_CELLS - {"InforMAPPO/easy"}
    assert data["missing"]["RMAPPO/easy"]["reason"] == "not trained yet (--given-only, no checkpoint given)"
    assert data["missing"]["RMAPPO/hard"]["reason"] == "not trained yet (not in this sweep)"
    assert data["missing"]["RMATD3/easy"]["reason"] == "not trained yet (an earlier sweep was stopped before this cell started)"
    assert data["missing"]["RMADDPG/easy"]["reason"].startswith("interrupted in an earlier sweep: stopped (Ctrl-C")
    assert not (out / "runs").exists()  # nothing was trained
    md = (out / "table3.md").read_text()
    assert f"InforMAPPO/easy: `{ckpt}`" in md and "| RMAPPO | **missing** | 87.5 |" in md
    assert "- RMAPPO/easy: not trained yet" in md
    for bad, message in [(f"RMAPPO/easy={ckpt}", "the checkpoint is 'informappo'"),
                         (f"EC-InforMAPPO-CL/easy={ckpt}", "on medium and hard only"),
                         (f"InforMAPPO={ckpt}", "on easy and medium and hard only"),
                         (f"InforMAPPO/easy={tmp_path / 'missing.pt'}", "not found")]:
        with pytest.raises(SystemExit) as exc:
            tool.main(args[:-1] + [bad])
        assert exc.value.code == 2 and message in capsys.readouterr().err
    with pytest.raises(ValueError, match="is 'informappo', EC-InforMAPPO-CL-3M-2M is 'ec-informappo'"):
        table3.parse_use([f"EC-InforMAPPO-CL-3M-2M={ckpt}"], [0])  # a one-cell row takes ROW=CHECKPOINT


def test_controllers_and_the_distilled_and_pure_rl_policies_are_rows_not_the_papers(tmp_path, tool, monkeypatch):
    distilled = ROOT / "models" / "policies" / "ec_informappo_distilled.pt"
    pure_rl = ROOT / "models" / "policies" / "ec_informappo_cl.pt"
    args = ["--out", str(tmp_path), "--algos", "RMAPPO", "--scenarios", "easy", "--given-only", "--episodes", "2",
            "--ray", "none", "--controllers", "greedy", "reactive", "--distilled", str(distilled), "--pure-rl",
            str(pure_rl)]
    assert tool.main(args) == 0
    data = json.loads((tmp_path / "table3.json").read_text())
    assert set(data["cells"]) == {"greedy controller/easy", "reactive controller/easy", f"{table3.DISTILLED_ROW}/easy",
                                  f"{table3.PURE_RL_ROW}/easy"}
    reactive = data["cells"]["reactive controller/easy"]
    assert reactive["controller"] == "reactive" and reactive["collision_rate"] == 0.0 and not reactive["paper_row"]
    assert "paper" not in reactive and data["cells"][f"{table3.DISTILLED_ROW}/easy"]["trained_steps"][0] > 0
    md = (tmp_path / "table3.md").read_text()
    assert md.count("| *not the paper's*") == 4 and "| reactive controller |" in md and "RMAPPO/easy" in md
    real_run_cell = table3.run_cell
    monkeypatch.setattr(table3, "run_cell", lambda *a: pytest.fail("a cached evaluation was run again"))
    assert tool.main(args) == 0
    # a controller whose module changed is flown again; the others stay cached
    source = tmp_path / "reactive.py"
    source.write_text(table3.CONTROLLER_SOURCES["reactive"].read_text() + "\n# changed\n")
    monkeypatch.setitem(table3.CONTROLLER_SOURCES, "reactive", source)
    flown = []
    monkeypatch.setattr(table3, "run_cell", lambda cell, *a: flown.append(cell.name) or real_run_cell(cell, *a))
    assert tool.main(args) == 0 and flown == ["reactive controller/easy"]


def _fake_cell(settings, cell, success_uavs: int, record: dict | None = None):
    """An evaluation of 2 episodes x 5 UAVs in which `success_uavs` of the 10 UAVs arrived without collision."""
    arrived = np.zeros((2, 5), bool)
    arrived.flat[:success_uavs] = True
    stats = EpisodeStats(np.full((2, 5), 10.0 * success_uavs), np.zeros((2, 5), np.int64), arrived, np.arange(2))
    path = settings.eval_path(cell)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, returns=stats.returns, collisions=stats.collisions, arrived=stats.arrived,
             scene_seeds=stats.scene_seeds)
    write_json(settings.record_path(cell), record or {"status": "done", "trained_steps": 1_000_000,
                                                              "train_wall_s": 3600.0, "eval_wall_s": 30.0})


def test_seeds_give_mean_and_spread_and_a_failed_seed_is_named(tmp_path, monkeypatch):
    settings = table3.Settings(out=tmp_path, budget=0.1, episodes=2)
    cells = table3.plan_cells(["RMAPPO"], ["hard"], [0, 1, 2], 0.1, controllers=())
    for cell, k in zip(cells, (2, 4, 6)):
        _fake_cell(settings, cell, k)
    paper = table3.load_paper(PAPER)
    table = table3.assemble(cells, settings, paper, command="reproduce")
    m = table["cells"]["RMAPPO/hard"]
    assert m["seeds"] == [0, 1, 2] and m["per_seed"]["success_rate"] == [0.2, 0.4, 0.6]
    assert m["seed_mean"]["success_rate"] == pytest.approx(0.4) and m["seed_std"]["success_rate"] == pytest.approx(0.2)
    assert m["success_rate"] == pytest.approx(0.4)  # the pooled rate (equal episodes per seed)
    assert m["paper_difference"]["success_pct"] == pytest.approx(40.0 - 77.8)
    md = table3.markdown(table)
    assert "| RMAPPO | 40.0 ± 20.0 | 77.8 | -37.8 |" in md and "3 seeds;" in md
    assert "| 1,000,000 | 60 min, 60 min, 60 min |" in md

    # one seed failed: the row keeps the other two and names the missing one with its reason
    settings.eval_path(cells[2]).unlink()
    write_json(settings.record_path(cells[2]), {"status": "failed", "reason": "ConfigError: bad"})
    table = table3.assemble(cells, settings, paper)
    m = table["cells"]["RMAPPO/hard"]
    assert m["seeds"] == [0, 1] and m["missing_cells"] == {"RMAPPO/hard/1M/seed2": "failed: ConfigError: bad"}
    assert "RMAPPO/hard/1M/seed2 failed: ConfigError: bad" in table3.markdown(table)

    # a seed stopped part way (a time limit) says where its rerun resumes from
    save_checkpoint(settings.run_dir(cells[2]) / "last.pt", {"algo": "rmappo", "model": {}, "actor": {},
                                                             "step": 208_000})
    write_json(settings.record_path(cells[2]), {"status": "failed", "reason": "time limit of 960 s reached"})
    reason = table3.assemble(cells, settings, paper)["cells"]["RMAPPO/hard"]["missing_cells"]["RMAPPO/hard/1M/seed2"]
    assert reason.startswith("failed: time limit of 960 s reached; its last checkpoint is at step 208,000")
    assert f"({settings.run_dir(cells[2]) / 'last.pt'})" in reason  # outside the working directory: absolute
    monkeypatch.chdir(tmp_path)  # inside it: relative, as the repository's layout reads on any machine
    reason = table3.assemble(cells, settings, paper)["cells"]["RMAPPO/hard"]["missing_cells"]["RMAPPO/hard/1M/seed2"]
    assert reason.endswith("(runs/RMAPPO/hard/1M/seed2/last.pt)")
    write_json(settings.record_path(cells[2]), {"status": "failed", "reason": "ConfigError: bad"})
    (settings.run_dir(cells[2]) / "last.pt").unlink()

    # no seed finished: a missing row, with the paper's numbers beside it
    for cell in cells[:2]:
        settings.eval_path(cell).unlink()
    table = table3.assemble(cells, settings, paper)
    assert not table["cells"] and "failed: ConfigError: bad" in table["missing"]["RMAPPO/hard"]["reason"]
    assert "| RMAPPO | **missing** | 77.8 |" in table3.markdown(table)


def test_load_paper_refuses_a_row_that_is_not_a_table3_cell(tmp_path):
    bad = tmp_path / "paper.json"
    bad.write_text(json.dumps({"rows": [{"algorithm": "EC-InforMAPPO-CL", "scenario": "easy", "avg_reward": 1,
                                         "success_pct": 1, "collision_pct": 1}]}))
    with pytest.raises(ValueError, match="EC-InforMAPPO-CL/easy is not a Table 3 cell"):
        table3.load_paper(bad)


def test_run_cells_in_process_reports_every_cell_and_a_failure_stops_no_other():
    events = []

    def work(cell, report):
        report("start", f"cell {cell}")
        if cell == "b":
            raise ValueError("bad preset\nsecond line")
        report("checkpoint", "half way", step=1)
        return {"summary": f"did {cell}"}

    kept = []
    outcomes = run_cells({"a": "a", "b": "b", "c": "c"}, work, on_event=events.append,
                         on_outcome=lambda key, o: kept.append((key, o.status, len(events))))
    assert {k: o.status for k, o in outcomes.items()} == {"a": "done", "b": "failed", "c": "done"}
    assert kept == [("a", "done", 2), ("b", "failed", 4), ("c", "done", 7)]  # each kept before its end line
    assert outcomes["b"].reason == "ValueError: bad preset" and "Traceback" in outcomes["b"].detail
    assert [(e.cell, e.kind) for e in events] == [("a", "start"), ("a", "checkpoint"), ("a", "end"), ("b", "start"),
                                                 ("b", "failed"), ("c", "start"), ("c", "checkpoint"), ("c", "end")]
    assert events[2].message == "did a" and events[1].data == {"step": 1}
    line = progress_line(Event("RMAPPO/hard/1M/seed0", "start", "training", 0.0 + 1e9, pid=7, host="n1", attempt=2))
    assert line.endswith("RMAPPO/hard/1M/seed0 start (attempt 2, pid 7 on n1): training")
    with pytest.raises(ValueError, match="cpus_per_cell"):
        run_cells({"a": 1}, work, cpus_per_cell=0)


def test_a_stopped_sweep_tells_the_cell_it_stopped_from_those_that_never_started():
    def work(cell, report):
        report("start", f"cell {cell}")
        if cell == "b":
            raise KeyboardInterrupt
        return {"summary": f"did {cell}"}

    outcomes = run_cells({"a": "a", "b": "b", "c": "c"}, work, on_event=lambda e: None)
    assert {k: o.status for k, o in outcomes.items()} == {"a": "done", "b": "interrupted", "c": "interrupted"}
    assert outcomes["b"].reason == INTERRUPTED and outcomes["b"].attempts == 1
    assert outcomes["c"].reason == NOT_STARTED and outcomes["c"].attempts == 0


@pytest.mark.parametrize("sig, ray", [(signal.SIGTERM, "none"), (signal.SIGINT, "none"),
                                      (signal.SIGTERM, "local")],  # on Ray: its driver's own SIGTERM handler exits
                         ids=["SIGTERM", "SIGINT", "SIGTERM-on-Ray"])
def test_a_sweep_stopped_by_a_signal_marks_the_running_cell_interrupted_and_writes_the_table(tmp_path, sig, ray):
    """`kill PID` (SIGTERM) or Ctrl-C (SIGINT) while a cell trains: the tool stops as on Ctrl-C, exit code 130,
    the cell interrupted, its run folder kept."""
    args = [sys.executable, str(ROOT / "tools" / "reproduce_table3.py"), "--out", str(tmp_path / "out"),
            "--algos", "RMAPPO", "--scenarios", "hard", *TINY, "--local-cpus", "1"]
    args[args.index("1e-5")] = "0.01"  # 100k steps: still training when the signal comes
    args[args.index("--ray") + 1] = ray
    run = tmp_path / "out" / "runs" / "RMAPPO" / "hard" / "100k" / "seed0"
    with open(tmp_path / "stderr.txt", "wb") as err:
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=err)
        try:
            deadline = time.monotonic() + 180
            while not (run / "config.json").exists():  # the trainer has begun
                assert proc.poll() is None and time.monotonic() < deadline, (tmp_path / "stderr.txt").read_text()
                time.sleep(0.2)
            proc.send_signal(sig)
            assert proc.wait(timeout=120) == 130, (tmp_path / "stderr.txt").read_text()[-3000:]
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    data = json.loads((tmp_path / "out" / "table3.json").read_text())
    assert data["missing"]["RMAPPO/hard"]["cells"]["RMAPPO/hard/100k/seed0"].startswith("interrupted: stopped (Ctrl-C")
    assert "interrupted" in (tmp_path / "out" / "progress.log").read_text().splitlines()[-1]


def test_the_stop_signals_are_handled_once_and_an_ignored_sigint_stays_ignored():
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # as a script's shell leaves a background job
    try:
        with stopped_as_by_ctrl_c() as stop:
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            with pytest.raises(KeyboardInterrupt):
                signal.raise_signal(signal.SIGTERM)
            assert stop.signalled and signal.getsignal(signal.SIGTERM) is signal.SIG_IGN  # a second one: ignored
            signal.raise_signal(signal.SIGTERM)
        assert signal.getsignal(signal.SIGTERM) is before[1] and signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, before[0])
        signal.signal(signal.SIGTERM, before[1])


def test_a_longer_budget_goes_on_from_the_finished_shorter_run_to_the_run_from_scratch(tmp_path):
    import torch

    from flightgnn.checkpoint import load_checkpoint

    early = tmp_path / "offpolicy.toml"  # updates from step 250 on, so the continued off-policy run learns
    early.write_text((ROOT / "flightgnn" / "presets" / "offpolicy.toml").read_text()
                     .replace('warmup_steps = "10k"', 'warmup_steps = 250'))
    kw = dict(episodes=1, cpus=1, num_envs=1, scene_pool=1, presets=(("RMATD3", str(early)),))
    rows = ["EC-InforMAPPO", "RMATD3"]
    short = table3.Settings(out=tmp_path / "sweep", budget=1e-5, **kw)  # 250 steps
    table3.reproduce(short, table3.plan_cells(rows, ["easy"], [0], short.budget, controllers=()), ray=None)
    events = []
    longer = dataclasses.replace(short, budget=7.5e-5)  # 750 steps, in the same folder
    cells = table3.plan_cells(rows, ["easy"], [0], longer.budget, controllers=())
    table3.reproduce(longer, cells, ray=None, on_event=events.append)
    starts = {e.cell: e for e in events if e.kind == "start"}
    for cell in cells:
        assert starts[cell.name].data["resume_step"] == 250
        assert f"going on from the end of the finished run {short.run_dir(dataclasses.replace(cell, steps='100'))}" \
            in starts[cell.name].message
    assert (longer.run_dir(cells[1]) / "last.replay.pt").exists()
    scratch = dataclasses.replace(longer, out=tmp_path / "scratch")
    table3.reproduce(scratch, cells, ray=None)
    for cell in cells:
        ours, theirs = (load_checkpoint(s.run_dir(cell) / "final.pt") for s in (longer, scratch))
        assert ours["step"] == theirs["step"] == 750
        for name, tensor in theirs["actor"].items():
            assert torch.equal(ours["actor"][name], tensor), f"{cell.name}: actor.{name} differs"
        with np.load(longer.eval_path(cell)) as a, np.load(scratch.eval_path(cell)) as b:
            for key in b.files:
                np.testing.assert_array_equal(a[key], b[key])
        log = (longer.run_dir(cell) / "progress.csv").read_text().splitlines()
        assert len(log) == len((scratch.run_dir(cell) / "progress.csv").read_text().splitlines())


def test_a_curriculum_cell_does_not_go_on_from_a_shorter_budget(tmp_path):
    settings = table3.Settings(out=tmp_path, budget=0.1)
    for row in ("EC-InforMAPPO-CL", "EC-InforMAPPO"):
        short = table3.Cell(row, "medium", seed=0, steps="100k")
        run = settings.run_dir(short)
        run.mkdir(parents=True)
        cfg = table3.run_config(row, "medium", seed=0, budget=0.01)
        (run / "config.json").write_text(json.dumps(cfg.to_dict()))
        (run / "final.pt").write_bytes(b"")
        (run / "last.pt").write_bytes(b"")
    # its stage budgets scale with the budget; a one-stage run's config differs only in its length
    longer = table3.run_config("EC-InforMAPPO-CL", "medium", seed=0, budget=0.1)
    assert table3.shorter_run(table3.Cell("EC-InforMAPPO-CL", "medium", seed=0, steps="1M"), longer, settings) is None
    other = dataclasses.replace(table3.run_config("EC-InforMAPPO", "medium", seed=0, budget=0.1), seed=1)
    assert table3.shorter_run(table3.Cell("EC-InforMAPPO", "medium", seed=0, steps="1M"), other, settings) is None
