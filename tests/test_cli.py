"""The CLI is a thin layer: each command called through flightgnn.cli.main, on real files."""

import argparse
import json
import subprocess
import sys
from pathlib import Path

import pytest

from firmware_bridge.config import load_bridge_config
from flightgnn.cli import COMMANDS, build_parser, main
from flightgnn.metrics import METRIC_KEYS
from flightgnn.scene import generate_scene, load_scene

REPO = Path(__file__).resolve().parents[1]


def test_help_lists_every_command(capsys):
    assert main([]) == 0
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert name in out


def test_scene_generate_check_and_preview(tmp_path, capsys):
    out = tmp_path / "scene.xml"
    png = tmp_path / "scene.png"
    assert main(["scene", "--scenario", "hard", "--seed", "7", "--out", str(out), "--preview", str(png)]) == 0
    scene = load_scene(out)
    assert (scene.scenario, scene.seed, scene.num_boxes, scene.num_uavs) == ("hard", 7, 45, 5)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["scene", "--check", str(out)]) == 0
    assert "ok" in capsys.readouterr().out


def test_scene_count_writes_a_batch(tmp_path):
    assert main(["scene", "--scenario", "easy", "--seed", "3", "--count", "3", "--out", str(tmp_path)]) == 0
    seeds = sorted(load_scene(p).seed for p in tmp_path.glob("*.xml"))
    assert seeds == [3, 4, 5]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["scene", "--scenario", "nope", "--out", "x.xml"], "unknown scenario 'nope'"),
        (["scene", "--num-obstacles", "-1", "--out", "x.xml"], "num_obstacles"),
        (["scene", "--count", "0", "--out", "x.xml"], "--count"),
        (["scene"], "nothing to do"),
    ],
)
def test_scene_bad_input_is_a_clear_error(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_scene_check_rejects_non_scene_mjcf(tmp_path, capsys):
    bad = tmp_path / "plain.xml"
    bad.write_text("<mujoco><worldbody/></mujoco>")
    assert main(["scene", "--check", str(bad)]) == 2
    assert "not a flightgnn scene" in capsys.readouterr().err
    broken = tmp_path / "broken.xml"
    broken.write_text("<mujoco><worldbody>")
    assert main(["scene", "--check", str(broken)]) == 2
    assert "malformed XML" in capsys.readouterr().err


def test_fly_prints_and_writes_metrics(tmp_path, capsys):
    path = tmp_path / "m.json"
    assert main(["fly", "--scenario", "easy", "--episodes", "4", "--num-envs", "2", "--json", str(path)]) == 0
    metrics = json.loads(path.read_text())
    for key in METRIC_KEYS:
        assert key in metrics
    assert metrics["episodes"] == 4
    assert 0.0 <= metrics["success_rate"] <= 1.0 and 0.0 <= metrics["collision_rate"] <= 1.0
    assert "greedy / easy" in capsys.readouterr().out


def test_demo_draws_the_flight(tmp_path):
    png = tmp_path / "flight.png"
    path = tmp_path / "demo.json"
    assert main(["demo", "--seed", "5", "--scenario", "easy", "--picture", str(png), "--json", str(path)]) == 0
    assert png.stat().st_size > 10_000
    assert json.loads(path.read_text())["episodes"] == 1


# ------------------------------------------------------------------------------------------- output paths
def _scene_file(tmp_path):
    return generate_scene("easy", seed=16).save(tmp_path / "scene.xml")


def _blocked_output_runs(tmp_path):
    """(argv, blocked path) per command and output option; each would run for minutes if it started."""
    scene = str(_scene_file(tmp_path))
    (tmp_path / "file").write_text("x")
    (tmp_path / "folder").mkdir()
    under_file, folder, missing = tmp_path / "file" / "out", tmp_path / "folder", tmp_path / "missing" / "out"
    config = tmp_path / "bridge.toml"
    config.write_text(f'[bridge]\nscene = "{scene}"\npolicy = "p.onnx"\nflight_log = "flight.jsonl"\n'
                      f'[[vehicle]]\nconnection = "udpout:127.0.0.1:9"\nsysid = 1\n')
    return [
        (["fly", "--episodes", "5000", "--json", str(under_file)], under_file),
        (["evaluate", "--controller", "greedy", "--episodes", "5000", "--csv", str(folder)], folder),
        (["evaluate", "--controller", "greedy", "--episodes", "5000", "--json", str(missing)], missing),
        (["evaluate", "--controller", "greedy", "--episodes", "5000", "--plot", str(tmp_path / "file")],
         tmp_path / "file"),
        (["demo", "--scenario", "easy", "--picture", str(missing)], missing),
        (["scene", "--out", str(under_file)], under_file),
        (["scene", "--out", str(tmp_path / "x.xml"), "--preview", str(folder)], folder),
        (["twin-check", "--episodes", "5000", "--plot", str(missing)], missing),
        (["export-onnx", "--checkpoint", str(REPO / "models/policies/ec_informappo_cl.pt"), "--out",
          str(under_file)], under_file),
        (["endpoint", "--scene", scene, "--json", str(folder)], folder),
        (["endpoint", "--scene", scene, "--write-bridge-config", str(missing)], missing),
        (["bridge", "--config", str(config), "--report", str(under_file)], under_file),
        (["train", "--out", str(tmp_path / "file")], tmp_path / "file"),
    ]


def test_a_blocked_output_path_is_one_line_and_exit_2_before_anything_runs(tmp_path, capsys, bounded_cpu):
    for argv, blocked in _blocked_output_runs(tmp_path):
        with bounded_cpu(5.0, argv):  # refused up front, not after the run
            assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and str(blocked) in err and "Traceback" not in err, (argv, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bridge.toml", "file", "folder", "scene.xml"]
    assert list((tmp_path / "folder").iterdir()) == []


def test_a_json_into_a_missing_folder_is_refused_not_created(tmp_path, capsys):
    path = tmp_path / "nonexistent_dir" / "m.json"
    assert main(["fly", "--scenario", "easy", "--episodes", "1", "--num-envs", "1", "--json", str(path)]) == 2
    assert f"--json {path}: folder {path.parent} does not exist" in capsys.readouterr().err
    assert not path.parent.exists()


def test_outputs_documented_to_create_their_folders_do(tmp_path):
    out = tmp_path / "new" / "deeper" / "scene.xml"
    assert main(["scene", "--scenario", "easy", "--out", str(out)]) == 0
    assert load_scene(out).scenario == "easy" and [p.name for p in out.parent.iterdir()] == ["scene.xml"]


# ------------------------------------------------------------------------------------------- bridge --json
def test_bridge_json_without_a_flight_log_refuses_before_connecting(tmp_path, capsys, bounded_cpu):
    """Nothing listens on the vehicle's port: had the bridge started it would wait for a heartbeat."""
    config = tmp_path / "bridge.toml"
    config.write_text(f'[bridge]\nscene = "{_scene_file(tmp_path)}"\npolicy = "missing.onnx"\n'
                      f'[[vehicle]]\nconnection = "udpout:127.0.0.1:9"\nsysid = 1\n')
    with bounded_cpu(5.0):
        assert main(["bridge", "--config", str(config), "--json", str(tmp_path / "m.json")]) == 2
    err = capsys.readouterr().err
    assert "--json needs bridge.flight_log" in err and "nothing was flown" in err
    assert not (tmp_path / "m.json").exists()


def test_endpoint_writes_a_bridge_config_with_a_flight_log(tmp_path):
    config = tmp_path / "bridge.toml"
    assert main(["endpoint", "--scene", str(_scene_file(tmp_path)), "--vehicles", "1", "--base-port", "0",
                 "--duration-s", "0", "--write-bridge-config", str(config)]) == 0
    assert load_bridge_config(config).flight_log == tmp_path / "flight.jsonl"


# ----------------------------------------------------------------------------------- inputs, help, messages
def test_missing_or_wrong_checkpoints_are_reported_without_importing_torch(tmp_path):
    """In a fresh interpreter: every command that takes --checkpoint refuses a missing or non-checkpoint file
    before torch is imported (torch alone takes seconds, minutes of them on a loaded machine). Each refusal
    is bounded in the CPU time of the call, which a busy machine does not stretch."""
    (tmp_path / "text.pt").write_text("not a checkpoint\n")
    code = f"""
import json, sys, time
from flightgnn.cli import main
out = []
for ck in ({str(tmp_path / "missing.pt")!r}, {str(tmp_path / "text.pt")!r}):
    for argv in (["fly"], ["evaluate"], ["twin-check"], ["demo"], ["export-onnx", "--out", "p.onnx"]):
        t0 = time.thread_time()
        rc = main(argv + ["--checkpoint", ck])
        out.append([argv[0], rc, time.thread_time() - t0])
print(json.dumps({{"runs": out, "torch": "torch" in sys.modules}}))
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    result = json.loads(proc.stdout.splitlines()[-1])
    assert not result["torch"], "torch was imported before the checkpoint was checked"
    assert [rc for _, rc, _ in result["runs"]] == [2] * 10
    assert max(s for _, _, s in result["runs"]) < 3.0, result["runs"]
    assert proc.stderr.count("missing.pt: not found") == 5 and proc.stderr.count("truncated or corrupt") == 5


def _options(command: str):
    parser = build_parser([command])
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[command]
    formatter = sub._get_formatter()
    return [(a, formatter._expand_help(a)) for a in sub._actions if not isinstance(a, argparse._HelpAction)]


@pytest.mark.parametrize("command", COMMANDS)
def test_every_option_has_help_and_shows_its_default(command):
    for action, text in _options(command):
        assert action.help, f"{command} {action.option_strings[0]} has no help"
        if action.default not in (None, False, []) and not action.required:
            assert "default" in text, f"{command} {action.option_strings[0]}: {text!r} shows no default"


def test_help_names_every_training_algorithm_and_the_evaluation_seed(capsys):
    from flightgnn.evaluate import EVAL_SEED_BASE

    assert main([]) == 0
    summary = capsys.readouterr().out.lower()
    algos = next(a for a, _ in _options("train") if a.dest == "algo").choices
    assert all(algo in summary for algo in algos), (algos, summary)
    seed_help = next(text for a, text in _options("evaluate") if a.dest == "seed")
    assert f"(default: {EVAL_SEED_BASE}" in seed_help


def test_scene_check_names_the_uav_and_the_box_that_block_it(tmp_path, capsys, make_scene):
    scene = make_scene([[-3.5, 0.0, 2.0], [-3.5, 2.0, 2.0]], [[3.5, 0.0, 2.0], [3.5, 2.0, 2.0]],
                       [[0.0, 0.0, 2.0], [-3.5, 2.0, 2.0]], [[0.1, 0.1, 0.1], [0.3, 0.3, 0.3]])
    path = scene.save(tmp_path / "blocked.xml")
    assert main(["scene", "--check", str(path)]) == 2
    err = capsys.readouterr().err
    assert "uav1: its start (-3.50, 2.00, 2.00) overlaps box1" in err and "uav0:" not in err


def test_evaluate_prints_its_result_row_once(capsys):
    assert main(["evaluate", "--controller", "greedy", "--scenario", "easy", "--episodes", "2", "--num-envs", "2",
                 "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert [line.split()[0] for line in out.splitlines() if line.startswith("greedy")] == ["greedy/easy"]
    assert out.count("/10 = ") == 2  # two episodes of five UAVs: counts beside both rates


def test_train_resume_with_more_distill_rounds_takes_them_before_the_configs_checks(tmp_path):
    """--resume --distill-rounds N on a run whose config.json now asks to average from a round past its old
    last one: the saved config is checked with the new rounds (not rejected), and the run goes on to N."""
    from flightgnn.checkpoint import load_checkpoint

    preset = (REPO / "flightgnn" / "presets" / "train_distill.toml").read_text()
    preset = preset.replace("rounds = 30", "rounds = 1").replace("buffer_size = 1_500_000", "buffer_size = 1_000")
    preset = preset.replace("hidden = 128", "hidden = 32").replace("entity_mlp = 128", "entity_mlp = 32")
    (tmp_path / "p.toml").write_text(preset)
    out = tmp_path / "run"
    args = ["train", "--config", str(tmp_path / "p.toml"), "--scenario", "easy", "--num-envs", "2", "--threads", "1",
            "--total-steps", "500", "--out", str(out), "--no-progress", "--no-tensorboard"]
    assert main(args) == 0
    saved = json.loads((out / "config.json").read_text())
    saved["distill"]["average_from"] = 1
    (out / "config.json").write_text(json.dumps(saved))
    assert main(["train", "--out", str(out), "--resume", "--distill-rounds", "2", "--total-steps", "1000",
                 "--no-progress", "--no-tensorboard"]) == 0
    ck = load_checkpoint(out / "last.pt")
    assert (ck["distill_round"], ck["step"], ck["distill_average"]["count"]) == (2, 1_000, 1)


def test_the_training_log_found_beside_a_checkpoint_is_one_with_steps(tmp_path):
    """`evaluate --plot` looks beside the checkpoint for its training log: an evaluation's CSV of the same name
    (no step column) is passed over for P_progress.csv."""
    from flightgnn.cli.evaluate_cmd import _find_training_csv

    ck = tmp_path / "p.pt"
    (tmp_path / "p.csv").write_text("name,success_rate\np/hard,0.5\n")
    assert _find_training_csv(ck) is None
    (tmp_path / "p_progress.csv").write_text("step,scenario,success_rate\n20000,hard,0.5\n")
    assert _find_training_csv(ck) == tmp_path / "p_progress.csv"
