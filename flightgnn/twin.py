"""The PyBullet twin held against MuJoCo (issue 5): open loop, closed loop, contact response, speed.

- `open_loop`: the same scenes and the same random action sequences in both backends. Before a UAV's first
  contact the two must agree to round-off (both integrate DESIGN §3's update exactly); reported are the
  largest position difference before first contact, the first-contact step in each, and how fast the
  twins part after contact.
- `closed_loop`: the same policy over the same seeds in both, the paper's four metrics side by side with
  their paired differences and 95 % intervals.
- `contact_response`: a UAV flown head-on into a box (or into another UAV) in either backend; the rebound
  ratio, depth and duration of the contact. This is how PyBullet's contact parameters were chosen
  (`physics_pybullet.CONTACT`): measured against MuJoCo's soft contact, not guessed.
- `bench_backends`: environment steps/s of both backends on the same scenes and actions, interleaved.
- `plot_twin_episode`: one episode's trajectories from both simulators, overlaid, and their difference.

Contact everywhere means what the environment counts (DESIGN §3): clearance <= 0 at some physics sub-step.
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from flightgnn.config import WorldConfig, load_world
from flightgnn.env import BatchedEnv, make_backend
from flightgnn.evaluate import EVAL_SEED_BASE, run_episodes
from flightgnn.geometry import box_clearance, norm3
from flightgnn.metrics import EpisodeStats, mean_interval, summarize
from flightgnn.scene import Scene

BACKEND_PAIR = ("mujoco", "pybullet")


# ----------------------------------------------------------------------------------------------- contact


@dataclass
class ContactResponse:
    """One head-on contact per trial, (T,) each."""

    approach_speed_m_s: np.ndarray  # normal approach speed on the last physics step before overlap
    rebound_speed_m_s: np.ndarray  # normal separation speed on the first physics step after contact
    depth_m: np.ndarray  # deepest overlap
    duration_steps: np.ndarray  # physics steps in contact

    @property
    def restitution(self) -> np.ndarray:
        return self.rebound_speed_m_s / self.approach_speed_m_s

    def summary(self) -> dict:
        e = self.restitution
        return {"restitution_mean": float(e.mean()), "restitution_min": float(e.min()),
                "restitution_max": float(e.max()), "depth_mean_m": float(self.depth_mean()),
                "duration_mean_steps": float(self.duration_steps.mean()), "trials": int(len(e))}

    def depth_mean(self) -> float:
        return float(self.depth_m.mean())


def _backend(name: str, world: WorldConfig, num_envs: int, contact=None):
    if contact is not None and name == "pybullet":
        from flightgnn.physics_pybullet import PybulletBackend

        return PybulletBackend(world, num_envs, contact=contact)
    return make_backend(name, world, num_envs)


def _contact_scene(world: WorldConfig, kind: str, gap_m: float) -> Scene:
    """UAV 0 at z = 2 flies along +x into a box face (kind 'box') or into UAV 1 coming the other way ('uav')."""
    lo, hi = np.asarray(world.arena.low_m, float), np.asarray(world.arena.high_m, float)
    r = world.uav.radius_m
    if kind == "box":
        half = np.array([[0.3, 0.5, 0.5]])
        center = np.array([[0.0, 0.0, 2.0]])
        starts = np.array([[center[0, 0] - half[0, 0] - r - gap_m, 0.0, 2.0]])
        targets = np.array([[3.0, 0.0, 2.0]])
    elif kind == "uav":
        half = center = np.zeros((0, 3))
        starts = np.array([[-r - gap_m / 2, 0.0, 2.0], [r + gap_m / 2, 0.0, 2.0]])
        targets = starts[::-1].copy()
    else:
        raise ValueError(f"kind must be 'box' or 'uav', got {kind!r}")
    return Scene("contact-probe", None, lo, hi, center, half, starts, targets)


def contact_response(backend: str, kind: str = "box", accel_ratio: float = 1.0, trials: int = 20,
                     gap_m: float = 1.5, world: WorldConfig | None = None, max_steps: int = 600,
                     contact=None) -> ContactResponse:
    """Fly head-on contacts in `backend` and measure each one's rebound.

    The UAV(s) accelerate at `accel_ratio` toward the obstacle from `gap_m` (plus a per-trial offset of up
    to one physics step's travel, so the overlap at first contact samples its whole range), then coast
    (u = 0) from the first physics step in contact. Runs at one physics step per control step.
    """
    world = world or load_world()
    world1 = dataclasses.replace(world, time=dataclasses.replace(world.time, substeps=1))
    h = world.time.physics_step_s
    v_term = world.uav.accel_max_m_s2 * accel_ratio / world.uav.drag_1_s
    closing = 2.0 if kind == "uav" else 1.0  # a head-on pair closes at twice the speed of one UAV
    offsets = np.linspace(0.0, closing * v_term * h, trials, endpoint=False)
    scenes = [_contact_scene(world, kind, gap_m + o) for o in offsets]
    n = scenes[0].num_uavs
    direction = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])[:n]  # (N, 3) toward the obstacle
    backend_obj = _backend(backend, world1, trials, contact)
    r = world.uav.radius_m
    v_in = np.full(trials, np.nan)
    v_out = np.full(trials, np.nan)
    depth = np.zeros(trials)
    duration = np.zeros(trials, int)
    started = np.zeros(trials, bool)
    done = np.zeros(trials, bool)
    last_v = np.zeros(trials)
    try:
        backend_obj.set_scenes(np.arange(trials), scenes)
        for _ in range(max_steps):
            u = np.where(started[:, None, None], 0.0, accel_ratio * direction[None])
            pos, vel = backend_obj.step(u)
            pos, vel = pos[:, -1], vel[:, -1]  # (B, N, 3)
            if kind == "box":
                clear = np.array([box_clearance(pos[b, :1], s.box_center_m, s.box_half_m, r).min()
                                  for b, s in enumerate(scenes)])
            else:
                clear = norm3(pos[:, 0] - pos[:, 1]) - 2 * r
            v_normal = vel[:, 0, 0]  # UAV 0 moves along +x toward the obstacle
            closing_m_s = closing * v_normal
            touch = clear <= 0.0
            onset = touch & ~started
            v_in[onset] = last_v[onset]
            started |= touch
            depth = np.maximum(depth, np.where(touch, -clear, 0.0))
            duration += touch & ~done
            ended = started & ~touch & ~done
            v_out[ended] = -closing_m_s[ended]
            done |= ended
            last_v = closing_m_s
            if done.all():
                break
    finally:
        backend_obj.close()
    if not started.all():
        raise RuntimeError(f"{backend}: {int((~started).sum())} of {trials} probes never reached the obstacle")
    v_out[~done] = 0.0  # still in contact after max_steps: came to rest, no rebound
    return ContactResponse(v_in, v_out, depth, duration)


# ----------------------------------------------------------------------------------------------- open loop


@dataclass
class OpenLoopResult:
    """The same scenes and action sequences flown in both backends. Steps count from 1; -1 means never."""

    max_position_error_m: float  # largest |Δp| of a UAV at any control step before its first contact
    max_position_error_scene_m: float  # ... before the first contact of any UAV of the scene
    first_contact_step: dict[str, np.ndarray]  # backend -> (E, N) step of each UAV's first collision event
    divergence_after_contact_m: dict[int, float]  # k -> median |Δp| k steps after a UAV's first contact
    positions_m: dict[str, np.ndarray]  # backend -> (E, T + 1, N, 3), index 0 the starts
    scene_seeds: np.ndarray  # (E,)

    def summary(self) -> dict:
        a, b = (self.first_contact_step[k] for k in BACKEND_PAIR)
        return {
            "max_position_error_before_contact_m": self.max_position_error_m,
            "max_position_error_before_scene_first_contact_m": self.max_position_error_scene_m,
            "uavs": int(a.size),
            "uavs_contact_free_whole_episode": int(((a < 0) & (b < 0)).sum()),
            "first_contact_same_step_fraction": float((a == b).mean()),
            "first_contact_step_median": {k: _median_or_none(v[v > 0]) for k, v in self.first_contact_step.items()},
            "divergence_after_contact_median_m": {str(k): v for k, v in self.divergence_after_contact_m.items()},
        }


def _median_or_none(values: np.ndarray) -> float | None:
    return float(np.median(values)) if len(values) else None


def random_actions(episodes: int, steps: int, num_uavs: int, seed: int = 0) -> np.ndarray:
    """(E, T, N, 3) i.i.d. U[-1, 1] acceleration ratios; episode e's sequence depends on (seed, e) only."""
    return np.stack([np.random.default_rng([seed, e]).uniform(-1.0, 1.0, (steps, num_uavs, 3))
                     for e in range(episodes)])


def fly_open_loop(backend: str, scenario: str, actions: np.ndarray, seed: int = EVAL_SEED_BASE,
                  num_envs: int = 50) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fly episode e (scene seed + e) with actions[e] (E, T, N, 3).

    Returns positions (E, T + 1, N, 3), the first collision-event step of each UAV (E, N) and scene seeds (E,).
    """
    episodes, steps = actions.shape[:2]
    num_envs = min(num_envs, episodes)
    tracks, first, seeds = [], [], []
    with BatchedEnv(scenario, num_envs=num_envs, backend=backend) as env:
        if steps > env.world.time.episode_steps:
            raise ValueError(f"{steps} action steps exceed the episode length {env.world.time.episode_steps}")
        env.reset(seed=seed)
        for start in range(0, episodes, num_envs):
            ids = np.arange(start, start + num_envs)
            take = ids < episodes
            seeds.append(env.scene_seeds[take].copy())
            track = [env.pos.copy()]
            first_event = np.full((num_envs, env.num_uavs), -1)
            for t in range(steps):
                u = np.zeros((num_envs, env.num_uavs, 3))
                u[take] = actions[ids[take], t]
                _, _, _, info = env.step(u)
                track.append(info.positions_m)
                first_event[(first_event < 0) & (info.collision_events > 0)] = t + 1
            while not info.truncated.all():  # finish the episodes so the next batch starts on fresh scenes
                _, _, _, info = env.step(np.zeros((num_envs, env.num_uavs, 3)))
            tracks.append(np.stack(track, axis=1)[take])
            first.append(first_event[take])
    return np.concatenate(tracks), np.concatenate(first), np.concatenate(seeds)


def open_loop(scenario: str = "hard", episodes: int = 200, *, seed: int = EVAL_SEED_BASE, action_seed: int = 0,
              steps: int | None = None, num_envs: int = 50, after: tuple[int, ...] = (1, 10, 50)) -> OpenLoopResult:
    """Both backends, the same scenes (seeds seed, seed + 1, ...) and the same random action sequences."""
    world = load_world()
    steps = steps or world.time.episode_steps
    from flightgnn.config import load_scenario

    actions = random_actions(episodes, steps, load_scenario(scenario).num_uavs, action_seed)
    runs = {name: fly_open_loop(name, scenario, actions, seed, num_envs) for name in BACKEND_PAIR}
    (pos_a, first_a, seeds_a), (pos_b, first_b, seeds_b) = runs.values()
    if not np.array_equal(seeds_a, seeds_b):
        raise RuntimeError("the backends flew different scenes")
    err = norm3(pos_a - pos_b)  # (E, T + 1, N)
    t = np.arange(steps + 1)[None, :, None]
    first = _earliest(first_a, first_b, steps + 1)  # (E, N): first step with contact in either
    before = t < first[:, None, :]  # positions at index < first step are pre-contact
    scene_first = first.min(axis=1)  # (E,)
    before_scene = t < scene_first[:, None, None]
    divergence = {}
    for k in after:
        idx = first + k
        ok = idx <= steps
        e_ix, i_ix = np.nonzero(ok)
        divergence[k] = float(np.median(err[e_ix, idx[ok], i_ix])) if len(e_ix) else float("nan")
    return OpenLoopResult(
        max_position_error_m=float(err[before].max()),
        max_position_error_scene_m=float(err[np.broadcast_to(before_scene, err.shape)].max()),
        first_contact_step={name: run[1] for name, run in runs.items()},
        divergence_after_contact_m=divergence,
        positions_m={name: run[0] for name, run in runs.items()},
        scene_seeds=seeds_a,
    )


def _earliest(first_a: np.ndarray, first_b: np.ndarray, never: int) -> np.ndarray:
    a = np.where(first_a < 0, never, first_a)
    b = np.where(first_b < 0, never, first_b)
    return np.minimum(a, b)


# ----------------------------------------------------------------------------------------------- closed loop

_PAIRED = {  # metric -> per-episode value from (E, N) stats
    "success_rate": lambda s: (s.arrived & (s.collisions == 0)).mean(axis=1),
    "collision_rate": lambda s: (s.collisions > 0).mean(axis=1),
    "avg_reward": lambda s: s.returns.mean(axis=1),
    "avg_collision_count": lambda s: s.collisions.sum(axis=1).astype(float),
}


@dataclass
class ClosedLoopResult:
    metrics: dict[str, dict]  # backend -> DESIGN §9 metrics dict (with intervals)
    difference: dict[str, dict]  # metric -> {"pybullet_minus_mujoco", "ci95"} (paired over episodes)
    discordant_uavs: dict[str, int]  # outcome -> UAVs whose outcome differs between the backends
    first_divergence_step: np.ndarray  # (E, N) first step with |Δp| > 1e-6, -1 = never
    stats: dict[str, EpisodeStats]
    positions_m: dict[str, np.ndarray]  # backend -> (E, T + 1, N, 3)

    def summary(self) -> dict:
        return {"mujoco": self.metrics["mujoco"], "pybullet": self.metrics["pybullet"],
                "difference": self.difference, "discordant_uavs": self.discordant_uavs,
                "uavs_never_diverging": int((self.first_divergence_step < 0).sum())}


def paired_difference(a: EpisodeStats, b: EpisodeStats) -> dict[str, dict]:
    """b − a for each metric, with a 95 % interval over the per-episode differences (same seeds in both)."""
    if not np.array_equal(a.scene_seeds, b.scene_seeds):
        raise ValueError("paired_difference needs the same scene seeds in both runs")
    out = {}
    for name, per_episode in _PAIRED.items():
        d = per_episode(b) - per_episode(a)
        out[name] = {"pybullet_minus_mujoco": float(d.mean()), "ci95": mean_interval(d)}
    return out


def closed_loop(policy: Callable, scenario: str = "hard", episodes: int = 200, *, seed: int = EVAL_SEED_BASE,
                num_envs: int = 50, progress: bool = False) -> ClosedLoopResult:
    """The same policy over the same seeded episodes in both backends."""
    stats, positions = {}, {}
    for name in BACKEND_PAIR:
        stats[name], positions[name] = run_episodes(policy, scenario, episodes, seed=seed, num_envs=num_envs,
                                                    backend=name, record_positions=True, progress=progress)
    a, b = stats["mujoco"], stats["pybullet"]
    success = {k: s.arrived & (s.collisions == 0) for k, s in stats.items()}
    discordant = {
        "success": int((success["mujoco"] != success["pybullet"]).sum()),
        "collided": int(((a.collisions > 0) != (b.collisions > 0)).sum()),
        "arrived": int((a.arrived != b.arrived).sum()),
        "collision_count": int((a.collisions != b.collisions).sum()),
    }
    err = norm3(positions["mujoco"] - positions["pybullet"])  # (E, T + 1, N)
    diverged = err > 1e-6
    first_div = np.where(diverged.any(axis=1), diverged.argmax(axis=1), -1)
    return ClosedLoopResult(metrics={k: summarize(s) for k, s in stats.items()}, difference=paired_difference(a, b),
                            discordant_uavs=discordant, first_divergence_step=first_div, stats=stats,
                            positions_m=positions)


# ----------------------------------------------------------------------------------------------- speed


def bench_backends(scenario: str = "hard", num_envs: int = 64, steps: int = 100, repeats: int = 3,
                   backends: tuple[str, ...] = BACKEND_PAIR, seed: int = 0) -> dict:
    """Environment steps/s (control steps of one scene per second) of each backend's BatchedEnv.

    Same scenes (a pool of num_envs, generated once per backend, same seeds) and the same pre-drawn random
    actions; the backends take turns within each repeat, and medians over the repeats are reported.
    """
    actions = np.random.default_rng(seed).uniform(-1, 1, (steps, num_envs, 5, 3))
    envs = {name: BatchedEnv(scenario, num_envs=num_envs, backend=name, scene_pool=num_envs) for name in backends}
    runs: dict[str, list[float]] = {name: [] for name in backends}
    try:
        for name, env in envs.items():
            actions = actions[..., : env.num_uavs, :]
        for _ in range(repeats):
            for name, env in envs.items():
                env.reset(seed=seed)
                t0 = time.perf_counter()
                for a in actions:
                    env.step(a)
                runs[name].append(steps * num_envs / (time.perf_counter() - t0))
    finally:
        for env in envs.values():
            env.close()
    med = {name: statistics.median(v) for name, v in runs.items()}
    return {"scenario": scenario, "num_envs": num_envs, "steps": steps, "repeats": repeats,
            "median_env_steps_per_s": med, "runs": runs}


# ----------------------------------------------------------------------------------------------- figure


def plot_twin_episode(scene: Scene, tracks_m: dict[str, np.ndarray], path: str | Path, title: str = "") -> Path:
    """Top view of one episode flown in both backends (tracks (T + 1, N, 3) each) and |Δp| over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    from flightgnn.render import save_figure

    (name_a, a), (name_b, b) = tracks_m.items()
    fig, (top, diff) = plt.subplots(1, 2, figsize=(13, 5.8), gridspec_kw={"width_ratios": [1, 1.15]})
    for c, h in zip(scene.box_center_m, scene.box_half_m):
        top.add_patch(Rectangle(c[:2] - h[:2], *(2 * h[:2]), facecolor=(0.55, 0.5, 0.45, 0.35), edgecolor="0.4"))
    colours = plt.cm.tab10(np.arange(scene.num_uavs) % 10)
    for i in range(scene.num_uavs):
        top.plot(*a[:, i, :2].T, "-", color=colours[i], lw=2.2, alpha=0.6, label=name_a if i == 0 else None)
        top.plot(*b[:, i, :2].T, "--", color="k", lw=0.9, label=name_b if i == 0 else None)
        top.plot(*scene.starts_m[i, :2], "o", color=colours[i])
        top.plot(*scene.targets_m[i, :2], "*", color=colours[i], ms=12)
    lo, hi = scene.arena_low_m, scene.arena_high_m
    top.set_xlim(lo[0], hi[0]), top.set_ylim(lo[1], hi[1]), top.set_aspect("equal")
    top.set_xlabel("x east [m]"), top.set_ylabel("y north [m]")
    top.set_title(f"{scene.scenario} scene, seed {scene.seed}: top view (boxes at every height)")
    top.legend(loc="upper right", fontsize=8)
    err = norm3(a - b)  # (T + 1, N)
    steps = np.arange(len(err))
    for i in range(scene.num_uavs):
        diff.semilogy(steps, np.maximum(err[:, i], 1e-17), color=colours[i], label=f"UAV {i}")
    diff.axhline(1e-6, color="r", ls=":", lw=1, label="1e-6 m target")
    diff.set_xlabel("control step"), diff.set_ylabel(f"|p_{name_a} - p_{name_b}| [m]")
    diff.set_ylim(1e-17, 10), diff.grid(True, which="major", alpha=0.3)
    diff.set_title("position difference (floor 1e-17 m drawn for exact agreement)")
    diff.legend(fontsize=8, loc="lower right")
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)


# ----------------------------------------------------------------------------------------------- the check

TARGET_OPEN_LOOP_M = 1e-6  # issue 5: positions agree to this before any contact
TARGET_RATE_DIFFERENCE = 0.02  # issue 5: success and collision rates differ by at most 2 points


def contact_table(trials: int = 100, accel_ratio: float = 0.5) -> dict[str, dict[str, dict]]:
    """Head-on rebound of each backend against a box and against another UAV (see `contact_response`)."""
    return {kind: {name: contact_response(name, kind, accel_ratio, trials).summary() for name in BACKEND_PAIR}
            for kind in ("box", "uav")}


def twin_check(policy: Callable, policy_name: str, scenario: str = "hard", episodes: int = 200, *,
               seed: int = EVAL_SEED_BASE, num_envs: int = 50, open_loop_episodes: int | None = None,
               contact_trials: int = 100, plot: str | Path | None = None, progress: bool = False) -> dict:
    """The whole comparison as one JSON-ready dict (see the module docstring)."""
    from flightgnn.physics_pybullet import CONTACT
    from flightgnn.scene import generate_scene

    ol = open_loop(scenario, open_loop_episodes or episodes, seed=seed, num_envs=num_envs)
    cl = closed_loop(policy, scenario, episodes, seed=seed, num_envs=num_envs, progress=progress)
    diff = cl.difference
    report = {
        "scenario": scenario, "episodes": episodes, "first_seed": seed, "policy": policy_name,
        "open_loop_max_position_error": ol.max_position_error_m,
        "open_loop": ol.summary(),
        "closed_loop": cl.summary(),
        "contact_model_pybullet": dataclasses.asdict(CONTACT),
        "targets": {
            "open_loop_max_position_error_m": TARGET_OPEN_LOOP_M,
            "closed_loop_rate_difference": TARGET_RATE_DIFFERENCE,
            "open_loop_met": ol.max_position_error_m <= TARGET_OPEN_LOOP_M,
            "closed_loop_met": all(abs(diff[k]["pybullet_minus_mujoco"]) <= TARGET_RATE_DIFFERENCE
                                   for k in ("success_rate", "collision_rate")),
        },
    }
    if contact_trials:
        report["contact_response"] = contact_table(contact_trials)
    if plot:
        e = _most_divergent_episode(cl)
        scene = generate_scene(scenario, seed=int(cl.stats["mujoco"].scene_seeds[e]))
        plot_twin_episode(scene, {k: v[e] for k, v in cl.positions_m.items()}, plot,
                          title=f"closed loop, {policy_name}: MuJoCo (solid) vs PyBullet (dashed)")
        report["plot"] = {"path": str(plot), "episode": int(e), "scene_seed": int(scene.seed)}
    return report


def _most_divergent_episode(cl: ClosedLoopResult) -> int:
    """The episode whose outcomes differ most between the backends (else the first with a contact)."""
    a, b = cl.stats["mujoco"], cl.stats["pybullet"]
    score = (a.arrived != b.arrived).sum(axis=1) + ((a.collisions > 0) != (b.collisions > 0)).sum(axis=1)
    if score.max() > 0:
        return int(score.argmax())
    diverged = (cl.first_divergence_step >= 0).any(axis=1)
    return int(diverged.argmax()) if diverged.any() else 0


def format_report(report: dict) -> str:
    """The twin-check report as plain text tables."""
    from flightgnn.metrics import format_table

    ol, cl = report["open_loop"], report["closed_loop"]
    lines = [f"PyBullet twin vs MuJoCo — {report['scenario']}, {report['episodes']} episodes from seed "
             f"{report['first_seed']}, policy {report['policy']}", "",
             "open loop (same scenes, same random actions):",
             f"  max |Δp| before each UAV's first contact  {ol['max_position_error_before_contact_m']:.3e} m"
             f"   (target <= {report['targets']['open_loop_max_position_error_m']:.0e} m)",
             f"  UAVs contact-free all episode             {ol['uavs_contact_free_whole_episode']} of {ol['uavs']}",
             f"  first contact on the same step            {100 * ol['first_contact_same_step_fraction']:.1f} % of UAVs",
             "  first-contact step, median                " + ", ".join(
                 f"{k} {v}" for k, v in ol["first_contact_step_median"].items()),
             "  median |Δp| k steps after first contact   " + ", ".join(
                 f"k={k}: {v:.2e} m" for k, v in ol["divergence_after_contact_median_m"].items()),
             "", "closed loop (same policy, same seeds):",
             format_table({"mujoco": cl["mujoco"], "pybullet": cl["pybullet"]}),
             "  pybullet - mujoco (paired over episodes, 95 % CI):"]
    for k, d in cl["difference"].items():
        scale, unit = (100, " pp") if k.endswith("rate") else (1, "")
        lo, hi = d["ci95"]
        lines.append(f"    {k:22s} {scale * d['pybullet_minus_mujoco']:+9.2f}{unit}  [{scale * lo:+.2f}, {scale * hi:+.2f}]")
    lines.append("  UAVs with different outcomes: " + ", ".join(f"{k} {v}" for k, v in cl["discordant_uavs"].items()))
    if "contact_response" in report:
        lines += ["", "head-on contact rebound (restitution mean [min, max], depth, steps in contact):"]
        for kind, rows in report["contact_response"].items():
            for name, s in rows.items():
                lines.append(f"  {kind:3s} {name:8s} e = {s['restitution_mean']:.3f} [{s['restitution_min']:.2f}, "
                             f"{s['restitution_max']:.2f}]  depth {1000 * s['depth_mean_m']:.1f} mm  "
                             f"{s['duration_mean_steps']:.1f} steps")
    t = report["targets"]
    lines += ["", f"targets: open loop {'met' if t['open_loop_met'] else 'NOT met'}, "
                  f"closed-loop rates {'met' if t['closed_loop_met'] else 'NOT met'}"]
    return "\n".join(lines)
