"""flightgnn.physics_pybullet and flightgnn.twin: the PyBullet twin against MuJoCo and the DESIGN §3 update.

Before contact both backends must integrate v <- (v + h·a)/(1 + h·k), p <- p + h·v exactly; contacts must
register as collision events through the shared BatchedEnv code in both; every box must be physical in
PyBullet; the contact model must rebound like MuJoCo's; and the backend name must reach every code path.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

import flightgnn.physics_pybullet as physics_pybullet
from flightgnn.cli import main
from flightgnn.config import ConfigError
from flightgnn.controllers import greedy
from flightgnn.dynamics import physics_step
from flightgnn.env import BatchedEnv, MultiUAVEnv, make_backend
from flightgnn.evaluate import run_episodes
from flightgnn.geometry import box_clearance
from flightgnn.metrics import METRIC_KEYS, EpisodeStats
from flightgnn.physics_mujoco import MujocoBackend
from flightgnn.physics_pybullet import PybulletBackend
from flightgnn.scene import Scene, generate_scene
from flightgnn.twin import bench_backends, contact_response, paired_difference

from conftest import FixedScenes

BACKENDS = ("mujoco", "pybullet")
H_S, DRAG_1_S, A_MAX, RADIUS_M = 0.01, 1.5, 3.0, 0.1  # DESIGN §3


def one_step_world(world):
    """The world with one physics step per control step, to script and read every physics step."""
    return dataclasses.replace(world, time=dataclasses.replace(world.time, substeps=1))


def scene_env(backend: str, *scenes: Scene) -> BatchedEnv:
    """BatchedEnv(num_envs=1) on `backend`, reset on scenes[0]; each further reset takes the next scene."""
    first = scenes[0]
    env = BatchedEnv("easy", num_envs=1, backend=backend, num_uavs=first.num_uavs, num_obstacles=first.num_boxes,
                     nthread=1)
    env.scenes = FixedScenes(scenes)
    env.reset()
    return env


# ----------------------------------------------------------------------------------------------- dynamics


def test_pybullet_integrates_semi_implicit_euler_with_implicit_drag(world, make_scene):
    """From rest: a resting spell (Bullet would put a body to sleep after 2 s), then full thrust, then a
    reversal, physics step by physics step against flightgnn.dynamics. Semi-implicit Euler moves the UAV
    in its first step (p1 = h·v1); explicit Euler would leave it where it was."""
    scene = make_scene([[0.0, 0.0, 2.0]], [[1.0, 0.0, 2.0]])
    u = np.concatenate([np.zeros((300, 3)), np.tile([1.0, -0.5, 0.25], (150, 1)), np.tile([-1.0, 1.0, 0.0], (150, 1))])
    with PybulletBackend(one_step_world(world), 1) as backend:
        backend.set_scenes(np.array([0]), [scene])
        p, v = scene.starts_m[0].copy(), np.zeros(3)
        worst = 0.0
        for k, uk in enumerate(u):
            pos, vel = backend.step(uk[None, None])
            p, v = physics_step(p, v, A_MAX * uk, H_S, DRAG_1_S)
            if k == 300:  # first thrust step: v1 = h·a/(1 + h·k), p1 - p0 = h·v1
                v1 = H_S * A_MAX / (1 + H_S * DRAG_1_S)
                assert vel[0, 0, 0, 0] == pytest.approx(v1, abs=1e-15)
                assert pos[0, 0, 0, 0] - scene.starts_m[0, 0] == pytest.approx(H_S * v1, abs=1e-15)
            worst = max(worst, np.abs(pos[0, 0, 0] - p).max(), np.abs(vel[0, 0, 0] - v).max())
    assert np.abs(p - scene.starts_m[0]).max() > 1.0  # it flew
    assert worst < 1e-12


def test_open_loop_agreement_over_a_whole_contact_free_episode():
    """Two hard scenes, 250 control steps of a scripted zero-mean weave in both backends through BatchedEnv:
    no collision event anywhere, and positions, velocities and observations agree to <= 1e-6 (in fact ~1e-14)."""
    steps, t = 250, np.arange(250) * 0.05
    phase = np.random.default_rng(0).uniform(0, 2 * np.pi, (2, 5, 3))
    u = 0.3 * np.sin(2 * np.pi * t[:, None, None, None] / 2.0 + phase)  # (T, B, N, 3)
    tracks, obs_last = {}, {}
    for name in BACKENDS:
        with BatchedEnv("hard", num_envs=2, backend=name, nthread=1) as env:
            env.reset(seed=11)
            pos, vel = [], []
            for k in range(steps):
                _, _, done, info = env.step(u[k])
                assert info.collision_events.sum() == 0, f"{name}: the scripted weave touched something"
                pos.append(info.positions_m)
                if k < steps - 1:  # after the last step the slots have been reset
                    vel.append(env.vel.copy())
            assert done.all()  # the whole episode was flown
            tracks[name] = (np.array(pos), np.array(vel))
            obs_last[name] = info.final_observation
    (pos_a, vel_a), (pos_b, vel_b) = tracks.values()
    assert np.abs(pos_a - pos_a[0]).max() > 0.05  # it moved
    assert np.abs(pos_a - pos_b).max() <= 1e-6 and np.abs(vel_a - vel_b).max() <= 1e-6
    for key, value in obs_last["mujoco"].items():
        np.testing.assert_allclose(obs_last["pybullet"][key], value, atol=1e-6)


# ----------------------------------------------------------------------------------------------- contacts


def test_head_on_collision_with_a_box_is_one_event_in_both_backends(make_scene):
    """A UAV accelerates along +x into a box face, coasts from its first collision event, and bounces off:
    exactly one event, on the same control step, in both backends. Slot reuse is exercised: each env
    first flies a different scene of the same size."""
    decoy = make_scene([[-3.0, 2.0, 1.0]], [[3.0, 2.0, 1.0]], [[2.0, -2.0, 3.0]], [[0.3, 0.2, 0.4]])
    scene = make_scene([[-2.0, 0.1, 2.0]], [[3.0, 0.1, 2.0]], [[0.0, 0.0, 2.0]], [[0.3, 0.5, 0.5]])
    face_x = -0.3 - RADIUS_M  # UAV centre at first touch
    results = {}
    for name in BACKENDS:
        env = scene_env(name, decoy, scene)
        try:
            env.reset()  # the collision scene, loaded into the decoy's slot
            assert np.array_equal(env.pos[0], scene.starts_m)
            events, track, coast = [], [], False
            for _ in range(120):
                u = np.zeros((1, 1, 3)) if coast else np.array([[[1.0, 0.0, 0.0]]])
                _, _, _, info = env.step(u)
                events.append(int(info.collision_events[0, 0]))
                track.append((env.pos[0, 0, 0], env.vel[0, 0, 0], info.min_clearance_m[0, 0]))
                coast = coast or events[-1] > 0
            results[name] = (np.array(events), np.array(track))
        finally:
            env.close()
    for name, (events, track) in results.items():
        assert events.sum() == 1, f"{name}: {events.sum()} collision events"
        hit = int(np.argmax(events))
        assert track[hit, 0] > face_x - 0.05  # stopped at the face, did not pass through
        assert track[-1, 1] < 0 and track[-1, 2] > 0.05, f"{name}: no bounce"  # flying away, clear
    (ev_a, tr_a), (ev_b, tr_b) = results.values()
    assert np.argmax(ev_a) == np.argmax(ev_b)
    np.testing.assert_allclose(tr_a[: np.argmax(ev_a)], tr_b[: np.argmax(ev_b)], atol=1e-9)  # same approach


@pytest.mark.parametrize("backend", BACKENDS)
def test_contact_acts_on_the_physics_step_after_overlap(world, make_scene, backend):
    """As in MuJoCo (margin 0), a PyBullet contact starts at overlap and acts at once: on the physics step
    after the first overlapping one, the UAV no longer flies on freely, whatever the overlap depth
    (24 phases over one step's travel). A zero contactBreakingThreshold fails this: Bullet then drops a
    fresh contact point on round-off in its tangential drift test, and the UAV sinks one step deeper."""
    w1 = one_step_world(world)
    trials = 24
    offsets = np.linspace(0.0, 0.0096, trials, endpoint=False)  # ~ one step's travel at 0.96 m/s
    scenes = [make_scene([[-0.3 - RADIUS_M - 1.0 - o, 0.0, 2.0]], [[3.0, 0.0, 2.0]], [[0.0, 0.0, 2.0]], [[0.3, 0.5, 0.5]])
              for o in offsets]
    with make_backend(backend, w1, trials) as physics:
        physics.set_scenes(np.arange(trials), scenes)
        overlapped = np.zeros(trials, bool)
        checked = np.zeros(trials, bool)
        last_vx = np.zeros(trials)
        for _ in range(300):
            before = overlapped.copy()
            pos, vel = physics.step(np.where(overlapped[:, None, None], 0.0, [[[0.5, 0.0, 0.0]]]))
            x, vx = pos[:, -1, 0, 0], vel[:, -1, 0, 0]
            newly = before & ~checked  # this step followed the first overlapping one
            late = newly & (vx >= 0.5 * last_vx)
            assert not late.any(), f"{backend}: the contact came late in trials {np.flatnonzero(late).tolist()}"
            checked |= newly
            overlapped |= x + RADIUS_M >= -0.3
            last_vx = vx
            if checked.all():
                break
    assert checked.all()


def test_every_box_of_a_hard_scene_stops_a_uav(world):
    """Each of the 45 boxes (and a wall) is physical in PyBullet: a UAV started 2 cm off a free face and
    pushed into it stays out. (pybullet's createCollisionShapeArray silently keeps only 16 shapes.)"""
    base = generate_scene("hard", seed=5)
    probes = []  # (scene with one UAV, push direction)
    for j in range(base.num_boxes + 1):
        if j == base.num_boxes:  # the floor
            start, normal = np.array([0.5, 0.5, RADIUS_M + 0.02]), np.array([0.0, 0.0, 1.0])
        else:
            start, normal = _free_face_point(base, j)
        probes.append((Scene("probe", None, base.arena_low_m, base.arena_high_m, base.box_center_m,
                             base.box_half_m, start[None], start[None]), normal))
    w1 = one_step_world(world)
    with PybulletBackend(w1, len(probes)) as backend:
        backend.set_scenes(np.arange(len(probes)), [s for s, _ in probes])
        u = np.array([-n for _, n in probes])[:, None]  # (B, 1, 3) into the face
        deepest = np.zeros(len(probes))
        for _ in range(40):
            pos, _ = backend.step(u)
            obstacles = [s.obstacles(world) for s, _ in probes]
            clear = np.array([box_clearance(pos[b, 0], c, h, RADIUS_M).min() for b, (c, h) in enumerate(obstacles)])
            deepest = np.minimum(deepest, clear)
    assert deepest.min() > -0.02, f"UAVs passed into boxes {np.flatnonzero(deepest <= -0.02).tolist()}"


def _free_face_point(scene: Scene, j: int) -> tuple[np.ndarray, np.ndarray]:
    """A point 2 cm (surface gap) off a face of box j, clear of the other boxes and the walls."""
    c, h = scene.box_center_m[j], scene.box_half_m[j]
    for axis in range(3):
        for sign in (1.0, -1.0):
            n = np.zeros(3)
            n[axis] = sign
            p = c + n * (h[axis] + RADIUS_M + 0.02)
            others = np.delete(np.arange(scene.num_boxes), j)
            clear_boxes = box_clearance(p[None], scene.box_center_m[others], scene.box_half_m[others], RADIUS_M).min()
            clear_walls = np.minimum(p - scene.arena_low_m, scene.arena_high_m - p).min() - RADIUS_M
            if clear_boxes > 0.03 and clear_walls > 0.03:
                return p, n
    pytest.skip(f"box {j} has no free face")


@pytest.mark.parametrize("kind, tolerance", [("box", 0.05), ("uav", 0.12)])
def test_pybullet_rebounds_like_mujoco(kind, tolerance):
    """The measured contact model (physics_pybullet.CONTACT): head-on rebound ratios of PyBullet and MuJoCo
    agree on average (box: 0.20 vs 0.19 measured over 100 trials; UAV pair: 0.45 vs 0.43)."""
    means = {name: contact_response(name, kind, accel_ratio=0.5, trials=24).restitution.mean() for name in BACKENDS}
    assert 0.05 < means["mujoco"] < 0.8  # a real bounce, neither dead nor elastic
    assert means["pybullet"] == pytest.approx(means["mujoco"], abs=tolerance)


def test_a_slot_s_history_does_not_change_an_episode(monkeypatch):
    """A collision-rich greedy episode flown in a fresh backend and in a slot that has flown (and been
    rebuilt after) other scenes first is bit-identical: the state of a slot is its scene and its UAVs."""
    monkeypatch.setattr(physics_pybullet, "_REBUILD_EVERY", 2)
    seed = 1_000_003

    def fly(first_seed: int, episodes: int) -> np.ndarray:
        with BatchedEnv("hard", num_envs=1, backend="pybullet", nthread=1) as env:
            obs = env.reset(seed=first_seed)
            for _ in range(episodes - 1):
                for _ in range(250):
                    obs, _, _, _ = env.step(greedy(obs))
            assert env.scene_seeds[0] == seed
            track = []
            for _ in range(250):
                obs, _, _, info = env.step(greedy(obs))
                track.append(info.positions_m[0])
            assert info.episodes.collisions.sum() > 0  # the episode has contacts: a real test
            return np.array(track)

    np.testing.assert_array_equal(fly(seed, 1), fly(seed - 3, 4))


# ----------------------------------------------------------------------------------------------- plumbing


def test_backend_choice_reaches_every_code_path(monkeypatch, tmp_path):
    """backend="pybullet" steps PyBullet, and never MuJoCo, through BatchedEnv, MultiUAVEnv, run_episodes
    and `flightgnn fly --backend pybullet`."""
    calls = {"mujoco": 0, "pybullet": 0}
    for name, cls in (("mujoco", MujocoBackend), ("pybullet", PybulletBackend)):
        original = cls.step

        def counted(self, accel_ratio, _original=original, _name=name):
            calls[_name] += 1
            return _original(self, accel_ratio)

        monkeypatch.setattr(cls, "step", counted)

    def only_pybullet(steps_at_least: int) -> None:
        assert calls["mujoco"] == 0 and calls["pybullet"] >= steps_at_least, calls
        calls["pybullet"] = 0

    with BatchedEnv("easy", num_envs=2, backend="pybullet") as env:
        assert env.physics.name == "pybullet"
        obs = env.reset(seed=0)
        env.step(greedy(obs))
    only_pybullet(1)
    env = MultiUAVEnv("easy", backend="pybullet")
    obs, _ = env.reset(seed=0)
    env.step({a: np.zeros(3) for a in env.agents})
    env.close()
    only_pybullet(1)
    run_episodes(greedy, "easy", 1, num_envs=1, backend="pybullet")
    only_pybullet(250)
    out = tmp_path / "fly.json"
    assert main(["fly", "--scenario", "easy", "--episodes", "1", "--num-envs", "1", "--backend", "pybullet",
                 "--json", str(out)]) == 0
    only_pybullet(250)
    assert json.loads(out.read_text())["backend"] == "pybullet"


def test_unknown_backend_is_a_clear_error(world, capsys):
    for make in (lambda: make_backend("bullet", world, 1), lambda: BatchedEnv("easy", 1, backend="bullet"),
                 lambda: MultiUAVEnv("easy", backend="bullet"),
                 lambda: run_episodes(greedy, "easy", 1, backend="bullet")):
        with pytest.raises(ConfigError, match=r"unknown backend 'bullet'.*'mujoco', 'pybullet'"):
            make()
    with pytest.raises(SystemExit):
        main(["fly", "--backend", "bullet"])
    assert "invalid choice: 'bullet'" in capsys.readouterr().err


def test_paired_difference_by_hand():
    """Two episodes of two UAVs. MuJoCo: episode 0 both succeed; episode 1 UAV 0 collides twice.
    PyBullet: episode 0 UAV 1 collides once; episode 1 as MuJoCo but UAV 1 does not arrive.
    Success per episode: mj (1, 0.5), pb (0.5, 0) -> differences (-0.5, -0.5): mean -0.5, zero spread.
    Collision rate: mj (0, 0.5), pb (0.5, 0.5) -> (+0.5, 0): mean +0.25.
    Collision count: mj (0, 2), pb (1, 2) -> (+1, 0): mean +0.5, CI 0.5 ± 1.96·0.7071/√2 = 0.5 ± 0.98.
    Mean return: mj (10, -40), pb (-40, -45) -> (-50, -5): mean -27.5."""
    seeds = np.array([7, 8])
    mj = EpisodeStats(returns=np.array([[10.0, 10.0], [-90.0, 10.0]]), collisions=np.array([[0, 0], [2, 0]]),
                      arrived=np.ones((2, 2), bool), scene_seeds=seeds)
    pb = EpisodeStats(returns=np.array([[10.0, -90.0], [-90.0, 0.0]]), collisions=np.array([[0, 1], [2, 0]]),
                      arrived=np.array([[True, True], [True, False]]), scene_seeds=seeds)
    d = paired_difference(mj, pb)
    assert d["success_rate"]["pybullet_minus_mujoco"] == pytest.approx(-0.5)
    assert d["success_rate"]["ci95"] == pytest.approx((-0.5, -0.5))
    assert d["collision_rate"]["pybullet_minus_mujoco"] == pytest.approx(0.25)
    assert d["avg_collision_count"]["ci95"] == pytest.approx((0.5 - 0.98, 0.5 + 0.98), abs=1e-3)
    assert d["avg_reward"]["pybullet_minus_mujoco"] == pytest.approx(-27.5)
    with pytest.raises(ValueError, match="same scene seeds"):
        paired_difference(mj, dataclasses.replace(pb, scene_seeds=np.array([7, 9])))


def test_twin_check_command_writes_json_and_figure(tmp_path, capsys):
    out, png = tmp_path / "twin.json", tmp_path / "twin.png"
    assert main(["twin-check", "--scenario", "easy", "--episodes", "2", "--num-envs", "2", "--contact-trials", "0",
                 "--json", str(out), "--plot", str(png)]) == 0
    report = json.loads(out.read_text())
    assert report["open_loop_max_position_error"] <= 1e-6
    for name in BACKENDS:
        assert set(METRIC_KEYS) <= set(report["closed_loop"][name])
        assert report["closed_loop"][name]["episodes"] == 2
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "open loop" in capsys.readouterr().out


def test_importing_the_pybullet_backend_prints_no_banner():
    """pybullet's C code prints "pybullet build time: ..." when imported; a command's output must not show it."""
    proc = subprocess.run([sys.executable, "-c", "import flightgnn.physics_pybullet"], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0 and proc.stdout == "" and proc.stderr == "", proc.stderr


def test_bench_backends_reports_both():
    result = bench_backends("easy", num_envs=2, steps=3, repeats=1)
    assert set(result["median_env_steps_per_s"]) == set(BACKENDS)
    assert all(v > 0 for v in result["median_env_steps_per_s"].values())
