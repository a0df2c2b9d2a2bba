"""The Table 3 sweep on a real Ray: started here on 127.0.0.1 with 2 CPUs, a 100 MB object store and no
dashboard, shut down at the end; every sweep is bounded by a time limit.

- a tiny-budget sweep of 2 rows x 2 scenarios runs each cell as a Ray task and writes the table; a second
  sweep runs nothing;
- a worker killed (SIGKILL, by its pid) mid-cell is retried, and its cell resumes from its own checkpoint
  to the same weights and the same evaluation as an undisturbed run of that cell;
- a cell that fails for good (a bad preset) is not retried, is reported in the table, and the other cells
  finish;
- cells that ask for every CPU run one at a time while they report progress.
"""

import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from flightgnn import table3
from flightgnn.checkpoint import load_checkpoint
from flightgnn.sweep import connect_ray, run_cells

ROOT = Path(__file__).resolve().parents[1]
PAPER = table3.load_paper(ROOT / "results" / "table3" / "paper_table3.json")
LIMIT_S = 100  # no sweep here may hang the suite


@pytest.fixture(scope="module")
def local_ray():
    assert connect_ray("local", local_cpus=2), "a Ray was already running in the test process"
    import ray

    try:
        assert ray.get_runtime_context().gcs_address.startswith("127.0.0.1:")
        assert ray.cluster_resources()["CPU"] == 2
        yield ray
    finally:
        ray.shutdown()


@pytest.fixture
def keep_torch_threads():
    """The in-process reference run sets torch's thread count; give the next tests theirs back."""
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def _settings(out: Path, **kw) -> table3.Settings:
    base = dict(budget=1e-5, episodes=1, cpus=1, num_envs=1, scene_pool=1)  # 250 steps, one episode per cell
    return table3.Settings(out=out, **{**base, **kw})


def _sweep(settings, cells, events, ray="local"):
    return table3.reproduce(settings, cells, paper=PAPER, ray=ray, time_limit_s=LIMIT_S, on_event=events.append)


def test_a_tiny_sweep_of_two_rows_by_two_scenarios_writes_the_table(local_ray, tmp_path):
    settings = _settings(tmp_path)
    cells = table3.plan_cells(["RMATD3", "EC-InforMAPPO"], ["easy", "medium"], [0], settings.budget, controllers=())
    events = []
    t0 = time.monotonic()
    table = _sweep(settings, cells, events)
    assert set(table["outcomes"].values()) == {"done"} and len(table["outcomes"]) == 4
    data = json.loads((tmp_path / "table3.json").read_text())
    assert set(data["cells"]) == {f"{r}/{s}" for r in ("RMATD3", "EC-InforMAPPO") for s in ("easy", "medium")}
    assert not data["missing"]
    for m in data["cells"].values():
        assert m["episodes"] == 1 and m["trained_steps"] == [250] and "paper_difference" in m
    md = (tmp_path / "table3.md").read_text()
    assert "## easy" in md and "## medium" in md and md.count("| RMATD3 |") == 2 and md.count("| EC-InforMAPPO |") == 2
    for cell in cells:  # one line per start, checkpoint and end; the work ran in Ray workers
        kinds = [e.kind for e in events if e.cell == cell.name]
        assert kinds == ["start", "checkpoint", "evaluate", "end"], (cell.name, kinds)
        assert all(e.pid != os.getpid() for e in events if e.cell == cell.name and e.pid)
    assert (tmp_path / "progress.log").read_text().count("\n") == len(events)
    print(f"2 x 2 sweep on Ray: {time.monotonic() - t0:.1f} s")

    events.clear()
    again = _sweep(settings, cells, events)  # finished cells are never run again
    assert again["outcomes"] == {} and [e.kind for e in events] == ["cached"] * 4
    assert again["cells"] == table["cells"]


def test_a_worker_killed_mid_cell_is_retried_and_resumes_to_the_undisturbed_result(local_ray, tmp_path,
                                                                                  keep_torch_threads):
    # 6 episodes of 250 steps, a checkpoint after each; the worker is killed right after the first
    settings = _settings(tmp_path / "killed", budget=1.5e-4, checkpoint_every=250)
    cells = table3.plan_cells(["EC-InforMAPPO"], ["easy"], [0], settings.budget, controllers=())
    killed = []

    def kill_after_first_checkpoint(event):
        if event.kind == "checkpoint" and event.attempt == 1 and not killed:
            os.kill(event.pid, signal.SIGKILL)
            killed.append(event.data["step"])

    events = []
    table = table3.reproduce(settings, cells, paper=PAPER, ray="local", time_limit_s=LIMIT_S,
                             on_event=lambda e: (events.append(e), kill_after_first_checkpoint(e)))
    assert killed == [250]
    starts = [e for e in events if e.kind == "start"]
    assert [e.attempt for e in starts] == [1, 2] and starts[0].pid != starts[1].pid
    assert starts[0].data["resume_step"] == 0
    assert 250 <= starts[1].data["resume_step"] < 1500 and "resuming from its checkpoint" in starts[1].message
    assert table["outcomes"] == {cells[0].name: "done"}
    record = json.loads(settings.record_path(cells[0]).read_text())
    assert record["attempts"] == 2 and record["trained_steps"] == 1500

    undisturbed = _settings(tmp_path / "undisturbed", budget=1.5e-4, checkpoint_every=250)
    reference = table3.reproduce(undisturbed, cells, paper=PAPER, ray=None)  # here, one cell, never stopped
    final = [load_checkpoint(s.run_dir(cells[0]) / "final.pt") for s in (settings, undisturbed)]
    assert final[0]["step"] == final[1]["step"] == 1500
    for part in ("actor", "critic"):
        for name, tensor in final[1][part].items():
            assert torch.equal(final[0][part][name], tensor), f"{part}.{name} differs after the resume"
    with np.load(settings.eval_path(cells[0])) as a, np.load(undisturbed.eval_path(cells[0])) as b:
        for key in b.files:
            np.testing.assert_array_equal(a[key], b[key])
    ours, theirs = table["cells"]["EC-InforMAPPO/easy"], reference["cells"]["EC-InforMAPPO/easy"]
    assert all(ours[k] == theirs[k] for k in table3.METRICS)


def test_a_cell_that_fails_for_good_is_reported_and_the_others_finish(local_ray, tmp_path, load_tool):
    bad = tmp_path / "bad.toml"  # rollouts of 7 steps cannot tile the 250-step episodes: the trainer refuses
    bad.write_text((ROOT / "flightgnn" / "presets" / "train.toml").read_text().replace("rollout_steps = 50",
                                                                                        "rollout_steps = 7"))
    out = tmp_path / "t3"
    events = []
    args = ["--out", str(out), "--algos", "RMAPPO", "RMATD3", "--scenarios", "easy", "--seeds", "0",
            "--budget", "1e-5", "--episodes", "1", "--num-envs", "1", "--scene-pool", "1", "--cpus-per-cell", "1",
            "--controllers", "greedy", "--distilled", "none", "--pure-rl", "none", "--ray", "local", "--time-limit", str(LIMIT_S),
            "--preset", f"RMAPPO={bad}"]
    assert load_tool("reproduce_table3").main(args, on_event=events.append) == 1  # some cell failed
    data = json.loads((out / "table3.json").read_text())
    assert set(data["cells"]) == {"RMATD3/easy", "greedy controller/easy"}
    reason = data["missing"]["RMAPPO/easy"]["reason"]
    assert reason.startswith("failed: ConfigError: rollout_steps (7) must divide episode_steps"), reason
    assert data["missing"]["RMAPPO/easy"]["paper"]["success_pct"] == 87.5
    assert [e.kind for e in events if e.cell.startswith("RMAPPO/")] == ["start", "failed"]  # not retried
    md = (out / "table3.md").read_text()
    assert "| RMAPPO | **missing** |" in md and "- RMAPPO/easy: failed: ConfigError: rollout_steps (7)" in md
    record = json.loads((out / "cells" / "RMAPPO__easy__100__seed0__1.json").read_text())
    assert record["status"] == "failed" and 'flightgnn/train.py", line' in record["detail"]  # the worker's traceback


def test_cells_that_ask_for_more_cpus_than_the_cluster_has_are_refused(local_ray):
    with pytest.raises(ValueError, match="cpus_per_cell=4, but the Ray cluster has 2 CPUs"):
        run_cells({"a": 1}, lambda cell, report: pytest.fail("ran"), ray="local", cpus_per_cell=4)


def test_cells_that_ask_for_every_cpu_run_one_at_a_time_while_they_report(local_ray):
    """A task blocked in ray.get gives its CPUs back to Ray; reports must not block, or a cell's progress
    line would let the next cell start on the CPUs it is still using."""

    def work(cell, report):
        import time as clock

        start = clock.time()
        for i in range(30):
            report("checkpoint", f"step {i}")
            clock.sleep(0.05)
        return {"start": start, "end": clock.time()}

    events = []
    outcomes = run_cells({"a": 0, "b": 1}, work, ray="local", cpus_per_cell=2, time_limit_s=LIMIT_S,
                         on_event=events.append)
    spans = sorted((o.result["start"], o.result["end"]) for o in outcomes.values())
    assert all(o.status == "done" for o in outcomes.values())
    assert spans[0][1] <= spans[1][0], f"the cells overlapped: {spans}"
    for key in ("a", "b"):  # every report arrives, in order, before the cell's end
        kinds = [e.kind for e in events if e.cell == key]
        assert kinds == ["checkpoint"] * 30 + ["end"], kinds
        assert [e.message for e in events if e.cell == key][:30] == [f"step {i}" for i in range(30)]
