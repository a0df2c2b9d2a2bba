"""tools/reproduce_table3.py at a tiny budget: Markdown + JSON written, finished runs and evaluations skipped,
an unfinished run resumed."""

import json

import pytest


@pytest.fixture
def table3(load_tool):
    return load_tool("reproduce_table3")


def test_tiny_budget_writes_the_table_and_resumption_skips_finished_runs(tmp_path, table3, monkeypatch, capsys):
    args = ["--out", str(tmp_path), "--algos", "RMATD3", "EC-InforMAPPO-CL-3M-2M", "--scenarios", "easy",
            "--seeds", "0", "--num-envs", "1", "--scene-pool", "1", "--threads", "1", "--budget", "1e-5",
            "--episodes", "1"]
    assert table3.main(args) == 0
    data = json.loads((tmp_path / "table3.json").read_text())
    assert set(data) == {"RMATD3/easy", "EC-InforMAPPO-CL-3M-2M/easy"}
    for m in data.values():
        for key in ("success_rate", "collision_rate", "avg_reward", "avg_collision_count", "episodes"):
            assert key in m
        assert m["episodes"] == 1 and 0 <= m["success_rate"] <= 1 and m["trained_steps"] == 250
    md = (tmp_path / "table3.md").read_text()
    assert "## easy" in md and "| RMATD3 |" in md and "| EC-InforMAPPO-CL-3M-2M |" in md and "no paper column" in md
    assert (tmp_path / "runs" / "EC-InforMAPPO-CL-3M-2M" / "curriculum" / "seed0" / "final.pt").exists()
    assert not (tmp_path / "runs" / "EC-InforMAPPO-CL-3M-2M" / "easy").exists()  # a curriculum is one run
    capsys.readouterr()

    # everything finished: a second pass neither trains nor evaluates
    monkeypatch.setattr(table3, "_train", lambda *a: pytest.fail("a finished run was trained again"))
    monkeypatch.setattr(table3, "run_episodes", lambda *a, **k: pytest.fail("a cached evaluation was rerun"))
    assert table3.main(args) == 0
    assert capsys.readouterr().out.count("finished, skipped") == 2
    assert json.loads((tmp_path / "table3.json").read_text()) == data

    # an interrupted run (last.pt, no final.pt) is resumed, not restarted
    run = tmp_path / "runs" / "RMATD3" / "easy" / "seed0"
    (run / "final.pt").unlink()
    resumed = []
    monkeypatch.setattr(table3, "_train", lambda cfg, out: resumed.append(out) or (out / "final.pt").write_bytes(
        (out / "last.pt").read_bytes()))
    assert table3.main(args) == 0
    assert resumed == [run]


def test_budget_scales_steps_and_stage_budgets(table3):
    cfg = table3.run_config("EC-InforMAPPO-CL-3M-2M", "hard", seed=1, budget=0.1)
    assert cfg.total_steps == 1_000_000 and cfg.seed == 1
    assert [(s.scenario, s.steps) for s in cfg.stages] == [("easy", 300_000), ("medium", 200_000), ("hard", None)]
    plateau = table3.run_config("EC-InforMAPPO-CL", "hard", seed=0, budget=0.1)
    assert plateau.stages[0].steps == 400_000 and plateau.stages[0].min_steps == 60_000  # 50k rounded to 20k rounds
    op = table3.run_config("RMADDPG", "medium", seed=0, budget=0.01)
    assert op.total_steps == 104_000 and op.stages[0].scenario == "medium"  # whole rounds of 32 x 250 steps


def test_use_scores_a_given_checkpoint_instead_of_training(tmp_path, table3, capsys):
    from flightgnn.checkpoint import save_checkpoint
    from flightgnn.nets import ModelConfig, build_actor

    cfg = ModelConfig(algo="informappo")
    ckpt = save_checkpoint(tmp_path / "given.pt", {"algo": "informappo", "model": cfg.to_dict(),
                                                   "actor": build_actor(cfg).state_dict(), "step": 123_000})
    out = tmp_path / "t3"
    args = ["--out", str(out), "--algos", "InforMAPPO", "--scenarios", "easy", "--episodes", "2"]
    assert table3.main(args + ["--use", f"InforMAPPO/easy={ckpt}"]) == 0
    m = json.loads((out / "table3.json").read_text())["InforMAPPO/easy"]
    assert m["trained_steps"] == 123_000 and m["checkpoint"] == str(ckpt) and m["episodes"] == 2
    assert not (out / "runs").exists()  # nothing was trained
    assert f"InforMAPPO/easy: `{ckpt}`" in (out / "table3.md").read_text()

    # --given-only: the cell without a checkpoint is listed as not run, and nothing is trained
    assert table3.main(args[:3] + ["InforMAPPO", "RMAPPO"] + args[4:] + ["--use", f"InforMAPPO/easy={ckpt}",
                                                                         "--given-only"]) == 0
    assert set(json.loads((out / "table3.json").read_text())) == {"InforMAPPO/easy"}
    md = (out / "table3.md").read_text()
    assert "Not run (`--given-only`, no checkpoint given): RMAPPO/easy." in md and "Given checkpoints only" in md
    assert not (out / "runs").exists()
    for bad, message in [(f"RMAPPO/easy={ckpt}", "the checkpoint is 'informappo'"),
                         (f"EC-InforMAPPO-CL/easy={ckpt}", "takes NAME=CHECKPOINT"),
                         (f"InforMAPPO={ckpt}", "takes NAME/SCENARIO"),
                         (f"InforMAPPO/easy={tmp_path / 'missing.pt'}", "not found")]:
        with pytest.raises(SystemExit) as exc:
            table3.main(args + ["--use", bad])
        assert exc.value.code == 2 and message in capsys.readouterr().err


def test_controllers_are_rows_of_their_own_that_train_nothing(tmp_path, table3, monkeypatch):
    args = ["--out", str(tmp_path), "--algos", "RMAPPO", "--scenarios", "easy", "--given-only", "--episodes", "2",
            "--controllers", "greedy", "reactive"]
    assert table3.main(args) == 0
    data = json.loads((tmp_path / "table3.json").read_text())
    assert set(data) == {"controller:greedy/easy", "controller:reactive/easy"}
    assert data["controller:reactive/easy"]["controller"] == "reactive"
    assert data["controller:reactive/easy"]["collision_rate"] == 0.0
    md = (tmp_path / "table3.md").read_text()
    assert "| reactive controller |" in md and "train nothing" in md and "RMAPPO/easy" in md  # RMAPPO: not run
    monkeypatch.setattr(table3, "run_episodes", lambda *a, **k: pytest.fail("a cached evaluation was rerun"))
    assert table3.main(args) == 0
