"""flightgnn.shac: the differentiable model observes, flies and pays as BatchedEnv does where nothing is
touched, its contacts slide and count one event, its gradient reaches the window's first action (checked
against finite differences), and a short run writes a checkpoint the evaluator flies."""

from __future__ import annotations

import copy
import csv
import dataclasses
import json

import numpy as np
import pytest
import torch

from flightgnn import shac
from flightgnn.controllers import get_controller
from flightgnn.cost_to_go import CostToGoCache
from flightgnn.env import BatchedEnv
from flightgnn.nets import ModelConfig, build_actor, build_critic
from flightgnn.policy import load_policy

ENCODER = {"hidden": 32, "heads": 2, "log_std_init": -0.5, "entity_mlp": 32, "head_ego": True}


def test_the_model_observes_as_the_environment_after_flights_with_contacts():
    with BatchedEnv("easy", num_envs=4) as env:
        env.reset(seed=3)
        rng = np.random.default_rng(0)
        for _ in range(30):
            env.step(rng.uniform(-1, 1, (4, 5, 3)))
        o = shac.ModelState.of(env).observe(env.world.sensing)
        ref = env.observe()
        for key in ref:
            np.testing.assert_allclose(o[key].numpy().astype(float), ref[key].astype(float), atol=1e-6, err_msg=key)


def test_a_flight_that_touches_nothing_equals_the_environment_step_for_step():
    with BatchedEnv("easy", num_envs=3, num_uavs=1, num_obstacles=0) as env:
        env.reset(seed=5)
        obs, state, greedy = env.observe(), shac.ModelState.of(env), get_controller("greedy")
        for _ in range(150):
            u = greedy(obs)
            state, r, terms = shac.step(state, torch.as_tensor(u), env.world)
            obs, r_env, _, info = env.step(u)
            assert not info.collision_events.any() and not state.touching.any()
            np.testing.assert_allclose(state.pos.numpy(), env.pos, atol=1e-9)
            np.testing.assert_allclose(state.vel.numpy(), env.vel, atol=1e-9)
            np.testing.assert_allclose(r.numpy(), r_env, atol=1e-7)
            for name, value in info.reward_terms.items():
                np.testing.assert_allclose(terms[name].numpy(), value, atol=1e-7, err_msg=name)
        assert state.arrived.any()  # the flights reached their targets: arrival and wait were compared too


def test_with_five_uavs_and_boxes_every_term_matches_the_environment_on_steps_without_contact():
    """Box and UAV-UAV clearances in the safety term, collision onsets, arrival and wait: the model is
    started from the environment's state each step (the environment's contacts bounce) and compared on the
    UAVs that touched nothing in either."""
    compared = 0
    with BatchedEnv("easy", num_envs=8) as env:
        obs = env.reset(seed=4)
        reactive = get_controller("reactive")
        rng = np.random.default_rng(1)
        for _ in range(120):
            u = np.clip(reactive(obs) + rng.normal(0, 0.5, (8, 5, 3)), -1, 1)
            state = shac.ModelState.of(env)
            nxt, r, terms = shac.step(state, torch.as_tensor(u), env.world)
            obs, r_env, _, info = env.step(u)
            free = ~(nxt.touching.numpy() | state.touching.numpy() | env.touching)
            for name, value in info.reward_terms.items():
                np.testing.assert_allclose(terms[name].numpy()[free], value[free], atol=1e-9, err_msg=name)
            np.testing.assert_allclose(r.numpy()[free], r_env[free], atol=1e-9)
            compared += int(free.sum())
        assert compared > 4000 and env.arrived.any()


def test_one_step_down_the_loss_raises_the_windows_return_with_the_same_noise():
    cfg = shac.ShacConfig(model=ENCODER, horizon=10, threads=1)
    world_args = dict(num_envs=4, num_uavs=1, num_obstacles=1, boxes_on_path=1)
    with BatchedEnv("easy", **world_args) as env:
        env.reset(seed=7)
        model = shac.ModelConfig(algo="ec-informappo", **ENCODER)
        torch.manual_seed(0)
        actor, critic = shac.build_actor(model), shac.build_critic(model)
        start = shac.ModelState.of(env)
        before = shac.fly_window(actor, critic, start, env.world, cfg, torch.Generator().manual_seed(3))
        opt = torch.optim.SGD(actor.parameters(), lr=0.05)
        before.loss.backward()
        opt.step()
        after = shac.fly_window(actor, critic, start, env.world, cfg, torch.Generator().manual_seed(3))
        assert float(after.loss.detach()) < float(before.loss.detach())
        discount = cfg.gamma ** torch.arange(10, dtype=torch.float64)[:, None, None]
        assert float((after.rewards * discount).sum()) > float((before.rewards * discount).sum())
        assert before.obs["ego"].shape == (11, 4, 1, 6) and before.rewards.shape == (10, 4, 1)


def test_td_lambda_is_the_one_step_target_at_0_and_the_bootstrapped_return_at_1():
    g = torch.Generator().manual_seed(0)
    rewards, values, gamma = torch.randn(5, 2, 3, generator=g), torch.randn(6, 2, 3, generator=g), 0.9
    np.testing.assert_allclose(shac._td_lambda(rewards, values, gamma, 0.0), rewards + gamma * values[1:], rtol=1e-6)
    ret = [None] * 5
    for t in reversed(range(5)):
        ret[t] = rewards[t] + gamma * (values[5] if t == 4 else ret[t + 1])
    np.testing.assert_allclose(shac._td_lambda(rewards, values, gamma, 1.0), torch.stack(ret), rtol=1e-6)


def test_a_uav_driven_into_a_wall_slides_along_it_and_pays_one_event():
    with BatchedEnv("easy", num_envs=1, num_uavs=1, num_obstacles=0) as env:
        env.reset(seed=1)
        state = shac.ModelState.of(env)
        state.pos = torch.tensor([[[3.5, 0.0, 2.0]]], dtype=torch.float64)
        events = 0.0
        for _ in range(40):  # full thrust east, into the x = 4 wall, and north along it
            state, r, terms = shac.step(state, torch.tensor([[[1.0, 1.0, 0.0]]]), env.world)
            events += float(-terms["collision"].sum() / env.world.reward.collision_penalty)
            assert float(shac.clearance(state.pos, state, env.world.uav.radius_m).min()) > -1e-9
        assert events == 1.0
        assert abs(float(state.vel[0, 0, 0])) < 1e-9 and float(state.vel[0, 0, 1]) > 1.5  # sliding north


def test_with_restitution_a_uav_bounces_back_off_the_wall():
    with BatchedEnv("easy", num_envs=1, num_uavs=1, num_obstacles=0) as env:
        env.reset(seed=1)
        start = shac.ModelState.of(env)
        world = env.world
    start.pos = torch.tensor([[[3.88, 0.0, 2.0]]], dtype=torch.float64)
    start.vel = torch.tensor([[[1.5, 0.0, 0.0]]], dtype=torch.float64)
    slid, _, _ = shac.step(start, torch.zeros(1, 1, 3), world)
    bounced, _, terms = shac.step(start, torch.zeros(1, 1, 3), world, restitution=0.5)
    assert abs(float(slid.vel[0, 0, 0])) < 1e-9
    assert float(bounced.vel[0, 0, 0]) < -0.3 and float(bounced.pos[0, 0, 0]) < float(slid.pos[0, 0, 0])
    assert float(terms["collision"]) == -world.reward.collision_penalty


def test_the_collision_surrogate_keeps_the_events_value_and_pays_the_impacts_speed_in_the_gradient(tmp_path):
    with BatchedEnv("easy", num_envs=1, num_uavs=1, num_obstacles=0) as env:
        env.reset(seed=1)
        start = shac.ModelState.of(env)
        world = env.world
    start.pos = torch.tensor([[[3.85, 0.0, 2.0]]], dtype=torch.float64)
    start.vel = torch.tensor([[[1.5, 0.0, 0.0]]], dtype=torch.float64)  # into the x = 4 wall within the step
    u = torch.tensor([[[0.5, 0.0, 0.0]]], dtype=torch.float64, requires_grad=True)
    grads = {}
    for delta in (0.0, 0.01):
        _, r, terms = shac.step(start, u, world, collision_surrogate_m=delta)
        assert float(terms["collision"].detach()) == -world.reward.collision_penalty  # the event's value, exact
        (grads[delta],) = torch.autograd.grad(r.sum(), u)
    extra = grads[0.01] - grads[0.0]
    assert float(extra[0, 0, 0]) < -1.0 and abs(float(extra[0, 0, 1])) < 1e-12  # pushing into the wall costs more
    touching, _, _ = shac.step(start, u.detach(), world)
    _, r_on, terms_on = shac.step(touching, u, world, collision_surrogate_m=0.01)  # still in contact: no event
    assert float(terms_on["collision"].detach()) == 0.0
    (on_surrogate,) = torch.autograd.grad(r_on.sum(), u)
    (on_plain,) = torch.autograd.grad(shac.step(touching, u, world)[1].sum(), u)
    torch.testing.assert_close(on_surrogate, on_plain)
    with pytest.raises(ValueError, match="needs contacts"):
        shac.step(start, u, world, contacts=False, collision_surrogate_m=0.01)
    with pytest.raises(ValueError, match="needs contacts"):
        shac.train(shac.ShacConfig(scenario_overrides={"num_uavs": 1}, model=ENCODER, total_steps=10, contacts=False,
                                   collision_surrogate_m=0.01), tmp_path, log=lambda s: None)


def test_the_windows_return_has_the_gradient_of_its_first_action():
    """d(sum of rewards over 8 steps)/d(u_0), by autograd and by central differences, near a box."""
    with BatchedEnv("easy", num_envs=2, num_uavs=1, num_obstacles=1, boxes_on_path=1) as env:
        env.reset(seed=2)
        start = shac.ModelState.of(env)
        world = env.world

        def window(u0: torch.Tensor) -> torch.Tensor:
            state, total = start, 0.0
            for t in range(8):
                u = u0 if t == 0 else torch.full_like(u0, 0.2)
                state, r, _ = shac.step(state, u, world)
                total = total + r
            return total.sum()

        u0 = torch.tensor([[[0.5, -0.3, 0.1]], [[0.2, 0.4, -0.2]]], dtype=torch.float64, requires_grad=True)
        (grad,) = torch.autograd.grad(window(u0), u0)
        eps = 1e-6
        for idx in [(0, 0, 0), (0, 0, 1), (1, 0, 2)]:
            up, down = u0.detach().clone(), u0.detach().clone()
            up[idx] += eps
            down[idx] -= eps
            numeric = (window(up) - window(down)) / (2 * eps)
            assert float(grad[idx]) == pytest.approx(float(numeric), rel=1e-4, abs=1e-6)
        assert grad.abs().sum() > 0


def test_a_short_run_writes_a_checkpoint_the_evaluator_flies(tmp_path):
    cfg = shac.ShacConfig(scenario="easy", scenario_overrides={"num_uavs": 2}, model=ENCODER, total_steps=500,
                          num_envs=2, horizon=25, critic_iters=2, threads=1)
    row = shac.train(cfg, tmp_path, log=lambda s: None)
    assert row["step"] == 500 and np.isfinite(row["actor_loss"]) and np.isfinite(row["critic_loss"])
    with open(tmp_path / "progress.csv") as f:
        assert len(list(csv.DictReader(f))) == 1
    policy = load_policy(tmp_path / "final.pt")
    with BatchedEnv("easy", num_envs=2, num_uavs=2) as env:
        action = policy(env.reset(seed=0))
    assert action.shape == (2, 2, 3) and np.all(np.abs(action) <= 1)


def test_the_cost_to_go_field_interpolates_as_the_numpy_one_with_its_gradient():
    with BatchedEnv("easy", num_envs=2, num_uavs=2) as env:
        env.reset(seed=4)
        fields = CostToGoCache(env.world).fields(env)
    rng = np.random.default_rng(1)
    inside = rng.uniform([-3.5, -3.5, 0.3], [3.5, 3.5, 3.5], size=(2, 2, 3))
    outside = rng.uniform([-4.5, -4.5, -0.5], [4.5, 4.5, 4.5], size=(2, 2, 3))  # beyond the lattice on some axes
    ctg = shac.CostToGoField(fields)
    for pos in (inside, outside):
        c = ctg.at(torch.tensor(pos))
        np.testing.assert_allclose(c.numpy(), np.stack([f.at(x) for f, x in zip(fields, pos)]), atol=1e-5)
    p = torch.tensor(inside, requires_grad=True)
    ctg.at(p).sum().backward()
    assert p.grad.abs().sum() > 0
    eps = 1e-4
    for axis in range(3):  # against the numpy field's central differences
        up, down = inside.copy(), inside.copy()
        up[..., axis] += eps
        down[..., axis] -= eps
        numeric = np.stack([(f.at(u) - f.at(d)) / (2 * eps) for f, u, d in zip(fields, up, down)])
        np.testing.assert_allclose(p.grad[..., axis].numpy(), numeric, atol=2e-2)


def _window_parts(num_uavs: int = 1):
    with BatchedEnv("easy", num_envs=2, num_uavs=num_uavs) as env:
        env.reset(seed=2)
        state = shac.ModelState.of(env)
        ctg = shac.CostToGoField(CostToGoCache(env.world).fields(env))
        world = env.world
    model = ModelConfig(algo="ec-informappo", **ENCODER)
    torch.manual_seed(0)
    return state, ctg, world, build_actor(model), build_critic(model)


def test_the_shaped_window_pays_the_world_reward_plus_the_telescoped_potential_and_its_gradient():
    state, ctg, world, actor, critic = _window_parts()
    cfg = shac.ShacConfig(horizon=5, gamma=0.9, cost_to_go_shaping=30.0)
    w = shac.fly_window(actor, critic, state, world, cfg, torch.Generator().manual_seed(0), ctg)
    discount = cfg.gamma ** torch.arange(5, dtype=torch.float64)[:, None, None]
    shaping = 30.0 * (ctg.at(state.pos) - cfg.gamma ** 5 * ctg.at(w.state.pos.detach()))
    torch.testing.assert_close((discount * (w.rewards - w.world_rewards)).sum(0), shaping.detach())
    assert not torch.equal(w.rewards, w.world_rewards)
    plain = shac.fly_window(actor, critic, state, world, cfg, torch.Generator().manual_seed(0))
    torch.testing.assert_close(plain.rewards, w.world_rewards)  # the same flight, unshaped
    shaped_grad = torch.autograd.grad(w.loss, actor.parameters(), allow_unused=True)
    plain_grad = torch.autograd.grad(plain.loss, actor.parameters(), allow_unused=True)
    # the shaping reaches the actor
    assert any(a is not None and not torch.allclose(a, b) for a, b in zip(shaped_grad, plain_grad))


def test_the_critic_fits_the_shaped_returns_or_table_1s():
    state, ctg, world, actor, critic = _window_parts()
    cfg = shac.ShacConfig(horizon=5, cost_to_go_shaping=30.0, critic_iters=2)
    w = shac.fly_window(actor, critic, state, world, cfg, torch.Generator().manual_seed(0), ctg)
    unshaped = dataclasses.replace(w, rewards=w.world_rewards)
    fitted = {}
    for name, window, in_critic in (("world", w, False), ("as_world", unshaped, True), ("shaped", w, True)):
        c = copy.deepcopy(critic)
        shac.fit_critic(c, torch.optim.Adam(c.parameters(), lr=1e-2), window,
                        dataclasses.replace(cfg, shaping_in_critic=in_critic))
        fitted[name] = torch.cat([x.flatten() for x in c.parameters()])
    torch.testing.assert_close(fitted["world"], fitted["as_world"])
    assert not torch.allclose(fitted["world"], fitted["shaped"])


@pytest.mark.parametrize("over, what", [
    ({"horizon": 24}, "horizon"),
    ({"seed": 999, "total_steps": 10_000_000}, "evaluation scenes"),
    ({"model": {**ENCODER, "velocity_gain": 2.0}}, "feed-forward"),
    ({"model": {**ENCODER, "memory": 16}}, "feed-forward"),
    ({"cost_to_go_shaping": -1.0}, "cost_to_go_shaping"),
    ({"restitution": 1.5}, "restitution"),
])
def test_what_cannot_train_honestly_is_refused(tmp_path, over, what):
    with pytest.raises(ValueError, match=what):
        shac.train(shac.ShacConfig(**{"scenario": "easy", "scenario_overrides": {"num_uavs": 1}, "model": ENCODER,
                                      "total_steps": 10, **over}), tmp_path, log=lambda s: None)


def test_a_run_can_start_from_another_runs_actor_and_critic(tmp_path):
    base = dict(scenario="easy", scenario_overrides={"num_uavs": 1}, model=ENCODER, total_steps=500, num_envs=2,
                critic_iters=1, threads=1)
    shac.train(shac.ShacConfig(**base), tmp_path / "a", log=lambda s: None)
    frozen = dict(base, actor_lr=0.0, critic_lr=0.0, seed=1, init_from=str(tmp_path / "a" / "final.pt"))
    shac.train(shac.ShacConfig(**frozen), tmp_path / "b", log=lambda s: None)
    a, b = (torch.load(tmp_path / k / "final.pt", weights_only=True) for k in "ab")
    for part in ("actor", "critic"):
        assert all(torch.equal(a[part][name], b[part][name]) for name in a[part])
    other = dict(base, model={**ENCODER, "hidden": 64}, init_from=str(tmp_path / "a" / "final.pt"))
    with pytest.raises(ValueError, match="not a SHAC checkpoint of this network"):
        shac.train(shac.ShacConfig(**other), tmp_path / "c", log=lambda s: None)


def test_shac_ladder_trains_on_a_rung_and_flies_the_result_in_mujoco(load_tool, tmp_path):
    tool = load_tool("shac_ladder")
    out = tmp_path / "run"
    result = tool.main(["--rung", "one-box", "--steps", "500", "--set", "num_envs=2", "critic_iters=1", "threads=1",
                        "contacts=false", "--out", str(out), "--episodes", "2", "--json", str(tmp_path / "r.json")])
    assert result["config"]["contacts"] is False and result["config"]["scenario_overrides"]["boxes_on_path"] == 1
    assert result["metrics"]["episodes"] == 2 and (out / "final.pt").is_file()
    assert json.loads((tmp_path / "r.json").read_text())["rung"] == "one-box"


def test_shac_ladder_refuses_a_field_it_does_not_have(load_tool, tmp_path):
    with pytest.raises(SystemExit, match="horizn"):
        load_tool("shac_ladder").main(["--set", "horizn=5", "--out", str(tmp_path)])
