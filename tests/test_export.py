"""ONNX export (flightgnn.export, `flightgnn export-onnx`) and the bridge demo (firmware_bridge.demo).

Checkpoints are untrained actors made with the real checkpoint code; their action heads are re-drawn
with unit gain so the exported outputs span [-1, 1] (an untrained head is ~0 everywhere, which would
make the torch/onnxruntime comparison trivial).
"""

from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch

from firmware_bridge.policy_runtime import OnnxPolicy, PolicyModelError
from flightgnn.checkpoint import CheckpointError, load_actor as load_actor_raw, save_checkpoint
from flightgnn.cli import main
from flightgnn.config import load_world
from flightgnn.export import ExportError, export_onnx, random_observations
from flightgnn.nets import ModelConfig, build_actor
from flightgnn.observation import build_observation
from flightgnn.policy import load_policy
from flightgnn.policy_metadata import REQUIRED_KEYS
from flightgnn.scene import generate_scene


def make_checkpoint(path, algo: str, seed: int = 0, **model):
    torch.manual_seed(seed)
    cfg = ModelConfig(algo=algo, **model)
    actor = build_actor(cfg)
    head = actor.core.head if algo == "rmappo" else actor.head[2]
    torch.nn.init.normal_(head.weight, std=1.0)
    return save_checkpoint(path, {"algo": algo, "model": cfg.to_dict(), "actor": actor.state_dict(), "step": 1234})


RECURRENT_EC = {"entity_mlp": 32, "head_ego": True, "memory": 16}
PROGRESS_EC = {**RECURRENT_EC, "progress_steps": 10}  # the GRU state plus the last 10 target distances
VELOCITY_EC = {**RECURRENT_EC, "velocity_gain": 8 / 3}  # the head commands a velocity, the law tracks it
CLOCK_EC = {**VELOCITY_EC, "stall_clock": True}  # ... and the teacher's stall clock in the state (4 more)
ESCAPE_EC = {**CLOCK_EC, "escape_head": True}  # ... and the escape direction its escape head chose (3 more)
EXTENTS_EC = {**ESCAPE_EC, "escape_extents": True}  # that head reading the boxes' extents and the target distance
RECALL_EC = {**EXTENTS_EC, "escape_memory": True}  # ... and the GRU's output of the step before


@pytest.fixture(scope="module", params=[("ec-informappo", {}), ("informappo", {}), ("ec-informappo", {"node_embed": 32}),
                                        ("ec-informappo", {"entity_mlp": 32, "layers": 2, "head_ego": True}),
                                        ("ec-informappo", RECURRENT_EC), ("rmappo", {})],
                ids=["ec-informappo", "informappo", "ec-informappo-node-embed", "ec-informappo-entity-mlp",
                     "ec-informappo-gru", "rmappo"])
def exported(request, tmp_path_factory):
    """(checkpoint, onnx path, ExportReport) of one algorithm (and encoder options)."""
    algo, model = request.param
    tmp = tmp_path_factory.mktemp(algo)
    ckpt = make_checkpoint(tmp / "actor.pt", algo, **model)
    report = export_onnx(ckpt, tmp / "policy.onnx")
    return ckpt, tmp / "policy.onnx", report


def scene_observation(scenario="hard", seed=3):
    """The observation of a generated scene's five UAVs at their starts, moving at random velocities."""
    world = load_world()
    scene = generate_scene(scenario, seed=seed)
    center, half = scene.obstacles(world)
    is_wall = np.r_[np.zeros(scene.num_boxes, bool), np.ones(len(center) - scene.num_boxes, bool)]
    vel = np.random.default_rng(seed).uniform(-2, 2, scene.starts_m.shape)
    return build_observation(scene.starts_m, vel, scene.targets_m, center, half, is_wall, world.sensing)


# ----------------------------------------------------------------------------------------------- export


def test_round_trip_matches_torch_and_carries_metadata(exported):
    ckpt, path, report = exported
    assert report.max_abs_diff_random <= 1e-5 and report.max_abs_diff_real <= 1e-5
    assert report.random_samples > 300 and report.real_samples > 100
    model = onnx.load(str(path))
    meta = {p.key: p.value for p in model.metadata_props}
    assert set(REQUIRED_KEYS) <= set(meta)
    assert meta["flightgnn.algorithm"] == report.algorithm and meta["flightgnn.step"] == "1234"
    assert (meta["flightgnn.k_u"], meta["flightgnn.k_o"], meta["flightgnn.a_max_m_s2"]) == ("4", "8", "3.0")
    assert min(op.version for op in model.opset_import if op.domain in ("", "ai.onnx")) >= 17
    dims = [[d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim] for i in model.graph.input]
    state = int(meta["flightgnn.state_dim"])
    actor, _ = load_actor_raw(ckpt)
    assert state == (actor.hidden if actor.recurrent else 0)
    want = [["batch", "uavs", 6], ["batch", "uavs", 13, 14], ["batch", "uavs", 13, 7], ["batch", "uavs", 13]]
    assert dims == want + ([["batch", "uavs", state]] if state else [])
    outputs = [o.name for o in model.graph.output]
    assert outputs == ["accel_ratio"] + (["state_out"] if state else [])


def test_onnx_policy_flies_what_torch_flies(exported):
    """The bridge's runtime accepts the export and acts like the checkpoint's numpy policy, for one
    observation (N, ...) and for batches of other sizes (dynamic batch and UAV axes)."""
    ckpt, path, report = exported
    onnx_policy, torch_policy = OnnxPolicy(path), load_policy(ckpt)
    assert onnx_policy.algorithm == report.algorithm
    obs = scene_observation()
    got, want = onnx_policy(obs), torch_policy({k: v[None] for k, v in obs.items()})[0]
    assert got.shape == (5, 3) and np.abs(got - want).max() <= 1e-5
    assert np.abs(got).max() > 0.3  # the comparison is not between two near-zero outputs
    for batch in random_observations(load_world(), seed=5):
        np.testing.assert_allclose(onnx_policy(batch), torch_policy(batch), atol=1e-5, rtol=0)


def test_a_feed_forward_velocity_actor_exports_its_tracking_law(tmp_path):
    """[model] velocity_gain on the feed-forward EC actor: the ONNX graph flies the law of the commanded
    velocity (as the torch policy does), not the command itself; verified within the law's tolerance."""
    ckpt = make_checkpoint(tmp_path / "actor.pt", "ec-informappo", entity_mlp=32, head_ego=True, velocity_gain=8 / 3)
    actor, _ = load_actor_raw(ckpt)
    report = export_onnx(ckpt, tmp_path / "policy.onnx")
    assert report.tolerance == pytest.approx(2e-5 * (1 + 8 / 3 * 2.0))
    obs = scene_observation()
    got = OnnxPolicy(tmp_path / "policy.onnx")(obs)
    t = [torch.as_tensor(obs[k]).float() for k in ("ego", "nodes", "edges")] + [torch.as_tensor(obs["mask"])]
    with torch.no_grad():
        command = actor.mean(*t)
        law = actor.action_of(command, t[0]).numpy()
    np.testing.assert_allclose(got, law, atol=report.tolerance, rtol=0)
    assert np.abs(got - command.clamp(-1, 1).numpy()).max() > 0.1  # the law, not the command


def test_a_target_frame_actor_exports_its_turns(tmp_path):
    """[model] target_frame: the ONNX graph turns the observation into the target frame and the action back."""
    ckpt = make_checkpoint(tmp_path / "actor.pt", "ec-informappo", entity_mlp=32, head_ego=True, target_frame=True)
    actor, _ = load_actor_raw(ckpt)
    export_onnx(ckpt, tmp_path / "policy.onnx")
    obs = scene_observation()
    got = OnnxPolicy(tmp_path / "policy.onnx")(obs)
    t = [torch.as_tensor(obs[k]).float() for k in ("ego", "nodes", "edges")] + [torch.as_tensor(obs["mask"])]
    with torch.no_grad():
        want = actor(*t).numpy()
    np.testing.assert_allclose(got, want, atol=1e-5, rtol=0)
    assert np.abs(got).max() > 0.05


def test_a_tampered_or_foreign_model_is_refused(exported, tmp_path):
    _, path, _ = exported
    model = onnx.load(str(path))
    for p in model.metadata_props:
        if p.key == "flightgnn.k_o":
            p.value = "6"
    onnx.save(model, str(tmp_path / "k_o.onnx"))
    with pytest.raises(PolicyModelError, match=r"flightgnn\.k_o = 6, but this observation builder/world has 8"):
        OnnxPolicy(tmp_path / "k_o.onnx")

    del model.metadata_props[:]
    onnx.save(model, str(tmp_path / "bare.onnx"))
    with pytest.raises(PolicyModelError, match="not a flightgnn policy"):
        OnnxPolicy(tmp_path / "bare.onnx")

    x = onnx.helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1, 4])
    y = onnx.helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [1, 4])
    graph = onnx.helper.make_graph([onnx.helper.make_node("Relu", ["x"], ["y"])], "g", [x], [y])
    # an opset onnxruntime has released: onnx's default can run ahead of it (onnx 1.24 stamps 29, ORT 1.32 loads <= 28)
    relu = onnx.helper.make_model(graph, opset_imports=[onnx.helper.make_opsetid("", 17)])
    onnx.save(relu, str(tmp_path / "relu.onnx"))
    with pytest.raises(PolicyModelError, match="not a flightgnn policy"):
        OnnxPolicy(tmp_path / "relu.onnx")

    (tmp_path / "junk.onnx").write_bytes(b"\x08\x01garbage" * 20)
    with pytest.raises(PolicyModelError, match="onnxruntime cannot load it"):
        OnnxPolicy(tmp_path / "junk.onnx")


@pytest.mark.parametrize("algo, model", [("ec-informappo", RECURRENT_EC), ("ec-informappo", PROGRESS_EC),
                                         ("ec-informappo", VELOCITY_EC), ("ec-informappo", CLOCK_EC),
                                         ("ec-informappo", ESCAPE_EC), ("ec-informappo", RECALL_EC), ("rmappo", {})],
                         ids=["ec-gru", "ec-gru-progress", "ec-gru-velocity", "ec-gru-clock", "ec-gru-clock-escape",
                              "ec-gru-clock-escape-extents-memory", "rmappo"])
def test_a_recurrent_policy_carries_its_state_per_vehicle_like_torch(tmp_path, algo, model):
    """Over a 40-step flight the ONNX policy (state carried inside OnnxPolicy) acts like the torch policy;
    the state matters (a stateless replay differs); reset([i]) restarts vehicle i's memory only."""
    ckpt = make_checkpoint(tmp_path / "actor.pt", algo, **model)
    if algo != "rmappo":  # make the GRU's contribution large enough to see
        actor, _ = load_actor_raw(ckpt)
        torch.nn.init.normal_(actor.gru.weight_ih_l0, std=1.0)
        ckpt = save_checkpoint(ckpt, {"algo": algo, "model": ModelConfig(algo=algo, **model).to_dict(),
                                      "actor": actor.state_dict(), "step": 1234})
    export_onnx(ckpt, tmp_path / "policy.onnx")
    onnx_policy, torch_policy, fresh = OnnxPolicy(tmp_path / "policy.onnx"), load_policy(ckpt), OnnxPolicy(tmp_path / "policy.onnx")
    assert onnx_policy.recurrent and onnx_policy.state_dim == (64 if algo == "rmappo" else
                                                             16 + model.get("progress_steps", 0) + 4 * model.get("stall_clock", 0)
                                                             + 3 * bool(model.get("escape_head")))
    from flightgnn.env import BatchedEnv

    with BatchedEnv("hard", num_envs=1) as env:
        obs = env.reset(seed=3)
        stateless_gap = 0.0
        for _ in range(40):
            one = {k: v[0] for k, v in obs.items()}
            got, want = onnx_policy(one), torch_policy(obs)[0]
            np.testing.assert_allclose(got, want, atol=1e-5 * (1 + 2.0 * model.get("velocity_gain", 0.0)), rtol=0)
            fresh.reset()
            stateless_gap = max(stateless_gap, float(np.abs(fresh(one) - got).max()))
            obs = env.step(np.clip(want + 0.3, -1, 1)[None])[0]
        assert stateless_gap > 1e-2  # the carried state changes the actions
        if model.get("escape_head"):  # an escape started on the way, and the state holds the direction chosen
            assert np.any(np.linalg.norm(onnx_policy.state[..., -3:], axis=-1) > 0.99)
        one = {k: v[0] for k, v in obs.items()}
        carried = onnx_policy.state.copy()
        onnx_policy.reset_vehicles([2])
        assert np.all(onnx_policy.state[:, 2] == 0) and np.array_equal(np.delete(onnx_policy.state, 2, 1),
                                                                        np.delete(carried, 2, 1))
        after = onnx_policy(one)
        fresh.reset()
        restarted = fresh(one)
        np.testing.assert_allclose(after[2], restarted[2], atol=1e-6, rtol=0)  # vehicle 2 starts a new flight
        assert np.abs(np.delete(after, 2, 0) - np.delete(restarted, 2, 0)).max() > 1e-3  # the others remember


def test_failed_verification_writes_nothing_and_keeps_the_old_file(tmp_path):
    ckpt = make_checkpoint(tmp_path / "actor.pt", "ec-informappo")
    out = tmp_path / "policy.onnx"
    out.write_bytes(b"the previous model")
    with pytest.raises(ExportError, match=r"max \|onnxruntime - torch\| = .* > 1e-12.*nothing was written"):
        export_onnx(ckpt, out, tolerance=1e-12)
    assert out.read_bytes() == b"the previous model"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["actor.pt", "policy.onnx"]  # no temp file left


def test_a_checkpoint_for_another_world_is_refused(tmp_path):
    cfg = ModelConfig(num_slots=9)
    ckpt = save_checkpoint(tmp_path / "k9.pt", {"algo": cfg.algo, "model": cfg.to_dict(),
                                                "actor": build_actor(cfg).state_dict(), "step": 0})
    with pytest.raises(ExportError, match=r"model\.num_slots = 9, the world has 13"):
        export_onnx(ckpt, tmp_path / "k9.onnx")


def test_cli_exports_real_files(tmp_path, capsys):
    ckpt = make_checkpoint(tmp_path / "actor.pt", "ec-informappo", seed=1)
    out = tmp_path / "models" / "policy.onnx"
    assert main(["export-onnx", "--checkpoint", str(ckpt), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"wrote {out}" in printed and "verified with onnxruntime" in printed
    assert OnnxPolicy(out).metadata["flightgnn.checkpoint"] == "actor.pt"


def test_cli_bad_input_exits_2_with_a_message(tmp_path, capsys):
    assert main(["export-onnx", "--checkpoint", str(tmp_path / "missing.pt"), "--out", str(tmp_path / "p.onnx")]) == 2
    assert "missing.pt: not found" in capsys.readouterr().err
    (tmp_path / "text.pt").write_text("not a checkpoint\n")
    assert main(["export-onnx", "--checkpoint", str(tmp_path / "text.pt"), "--out", str(tmp_path / "p.onnx")]) == 2
    assert "truncated or corrupt" in capsys.readouterr().err
    assert not (tmp_path / "p.onnx").exists()
    with pytest.raises(CheckpointError):  # the library error the CLI turned into exit code 2
        export_onnx(tmp_path / "missing.pt", tmp_path / "p.onnx")


# ----------------------------------------------------------------------------------------------- bridge demo


def test_bridge_demo_flies_an_easy_scene_and_scores_it(tmp_path):
    """No ONNX at the given path: the demo says so, flies the scripted greedy ONNX through the endpoint and
    the bridge (4x real time on their shared PacedClock: slower, not worse, on a busy machine), and returns
    the endpoint's metrics of the full episode."""
    from fb_helpers import EASY_SEED, TIME_SCALE
    from firmware_bridge.demo import run_bridge_demo
    from flightgnn.metrics import METRIC_KEYS

    said = []
    result = run_bridge_demo("easy", EASY_SEED, tmp_path / "absent.onnx", time_scale=TIME_SCALE,
                             picture=tmp_path / "flight.png", timeout_s=300.0, log=said.append)  # a fail-safe
    assert any("no ONNX policy at" in line and "scripted greedy" in line for line in said)
    assert result["policy"] == "scripted greedy (ONNX)" and "absent.onnx" in result["policy_note"]
    assert set(METRIC_KEYS) <= set(result) and result["episodes"] == 1 and result["uavs_per_episode"] == 5
    assert result["exit_reason"] == "max_steps (250) reached" and result["control_steps"] == 250
    assert min(result["path_length_m"]) > 1.0  # every vehicle flew
    assert result["arrival_rate"] == 1.0  # greedy reaches every target of this scene
    assert result["latency_ms"]["count"] >= 5 * 240  # (deadlines: tools/bench_bridge.py, not a loaded CI box)
    assert (tmp_path / "flight.png").stat().st_size > 10_000


def test_bridge_demo_path_never_imports_torch():
    import subprocess
    import sys
    from pathlib import Path

    code = ("import sys\nimport firmware_bridge.demo, flightgnn.cli.demo_cmd\n"
            "assert 'torch' not in sys.modules, 'torch was imported'\nprint('ok')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


def test_a_recurrent_onnx_policy_starts_every_batch_of_evaluation_episodes_afresh(tmp_path):
    """flightgnn.evaluate calls reset(num_envs) before each batch: the ONNX policy clears its state there, so
    the second batch of an evaluation scores exactly what a fresh policy scores on those seeds."""
    from flightgnn.evaluate import EVAL_SEED_BASE, run_episodes

    ckpt = make_checkpoint(tmp_path / "actor.pt", "ec-informappo", **RECURRENT_EC)
    export_onnx(ckpt, tmp_path / "policy.onnx")
    both, _ = run_episodes(OnnxPolicy(tmp_path / "policy.onnx"), "easy", 4, num_envs=2)
    second, _ = run_episodes(OnnxPolicy(tmp_path / "policy.onnx"), "easy", 2, num_envs=2, seed=EVAL_SEED_BASE + 2)
    np.testing.assert_array_equal(both.returns[2:], second.returns)
    assert not np.array_equal(both.returns[:2], second.returns)


def test_policy_only_of_several_checkpoints_writes_the_mean_of_their_weights(tmp_path):
    """tools/policy_only.py A B C OUT: OUT's actor is the mean of the three actors' weights; checkpoints of
    different models are refused with the reason."""
    import subprocess
    import sys
    from pathlib import Path

    paths = [make_checkpoint(tmp_path / f"{i}.pt", "ec-informappo", seed=i, **VELOCITY_EC) for i in range(3)]
    tool = Path(__file__).resolve().parents[1] / "tools" / "policy_only.py"
    subprocess.run([sys.executable, str(tool), *map(str, paths), str(tmp_path / "mean.pt")], check=True)
    mean, _ = load_actor_raw(tmp_path / "mean.pt")
    actors = [load_actor_raw(p)[0].state_dict() for p in paths]
    for k, v in mean.state_dict().items():
        torch.testing.assert_close(v, (actors[0][k] + actors[1][k] + actors[2][k]) / 3)
    assert not torch.equal(actors[0]["head.2.weight"], actors[1]["head.2.weight"])
    other = make_checkpoint(tmp_path / "other.pt", "ec-informappo", **RECURRENT_EC)
    bad = subprocess.run([sys.executable, str(tool), str(paths[0]), str(other), str(tmp_path / "x.pt")],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "cannot be averaged" in bad.stderr and not (tmp_path / "x.pt").exists()
