"""Procedural multi-UAV scenes (DESIGN §3) and their MJCF form.

A `Scene` is plain data: the arena, the box obstacles, one start and one target per UAV. `generate_scene`
samples one reproducibly from a seed: boxes first (uniform, inside the arena and outside the start and
target slabs), then starts and targets with rejection against the boxes (python-fcl distance queries),
then a solvability check on a voxel grid of free space. `Scene.to_mjcf()` writes the whole scene as one
MJCF document built from the shared assets in `models/mjcf/`; `load_scene` reads it back exactly.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import fcl
import numpy as np
from scipy import ndimage

from flightgnn.config import ScenarioConfig, WorldConfig, load_scenario, load_world
from flightgnn.geometry import box_clearance, wall_boxes
from flightgnn.paths import write_atomic

MJCF_DIR = Path(__file__).resolve().parent.parent / "models" / "mjcf"
SCENE_FORMAT_VERSION = 1
_PLACEMENT_TRIES = 200  # candidate draws per start/target before the attempt is abandoned


class SceneError(ValueError):
    """A scene cannot be generated or read; the message names the parameter or element at fault."""


@dataclass(frozen=True, eq=False)
class Scene:
    """One scene. Arrays are float64, ENU metres; UAV i starts at starts[i] and flies to targets[i]."""

    scenario: str
    seed: int | None
    arena_low_m: np.ndarray  # (3,)
    arena_high_m: np.ndarray  # (3,)
    box_center_m: np.ndarray  # (M, 3)
    box_half_m: np.ndarray  # (M, 3)
    starts_m: np.ndarray  # (N, 3)
    targets_m: np.ndarray  # (N, 3)

    @property
    def num_uavs(self) -> int:
        return len(self.starts_m)

    @property
    def num_boxes(self) -> int:
        return len(self.box_center_m)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Scene):
            return NotImplemented
        arrays = ("arena_low_m", "arena_high_m", "box_center_m", "box_half_m", "starts_m", "targets_m")
        return (self.scenario, self.seed) == (other.scenario, other.seed) and all(
            np.array_equal(getattr(self, a), getattr(other, a)) for a in arrays
        )

    def obstacles(self, world: WorldConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Boxes followed by the six walls: centres (M + 6, 3), half-extents (M + 6, 3)."""
        world = world or load_world()
        wall_c, wall_h = wall_boxes(world.arena)
        return np.concatenate([self.box_center_m, wall_c]), np.concatenate([self.box_half_m, wall_h])

    def to_mjcf(self, world: WorldConfig | None = None) -> str:
        return _scene_to_mjcf(self, world or load_world())

    def save(self, path: str | Path, world: WorldConfig | None = None) -> Path:
        """Write the MJCF file atomically (`flightgnn.paths.write_atomic`), creating missing folders."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        return write_atomic(path, self.to_mjcf(world))


# ----------------------------------------------------------------------------------------------- sampling


def generate_scene(
    scenario: str | ScenarioConfig = "hard",
    seed: int | None = None,
    world: WorldConfig | None = None,
    **overrides,
) -> Scene:
    """Sample a solvable scene of `scenario` (a preset name, TOML path or config; overrides replace fields).

    The same (scenario, seed) always gives the same scene. Raises SceneError naming the parameter that
    cannot be satisfied after `max_retries` attempts.
    """
    cfg = load_scenario(scenario, **overrides)
    world = world or load_world()
    _check_feasible(cfg, world)
    rng = np.random.default_rng(seed)
    failures = {"starts": 0, "targets": 0, "solvable": 0}
    for _ in range(cfg.max_retries):
        scene, failed = _attempt(cfg, world, rng, seed)
        if scene is not None:
            return scene
        failures[failed] += 1
    worst = max(failures, key=failures.get)
    hint = {
        "starts": f"num_uavs={cfg.num_uavs} starts do not fit the start slab with min_separation_m="
        f"{cfg.min_separation_m} and min_clearance_m={cfg.min_clearance_m}",
        "targets": f"num_uavs={cfg.num_uavs} targets do not fit the target slab with min_separation_m="
        f"{cfg.min_separation_m} and min_clearance_m={cfg.min_clearance_m}",
        "solvable": f"num_obstacles={cfg.num_obstacles} blocks the start->target paths",
    }[worst]
    raise SceneError(
        f"scenario {cfg.name!r}: no valid scene after max_retries={cfg.max_retries} attempts ({failures}); {hint}"
    )


def _check_feasible(cfg: ScenarioConfig, world: WorldConfig) -> None:
    """Reject parameters that no amount of retrying can satisfy, before sampling."""
    lo, hi = np.asarray(world.arena.low_m), np.asarray(world.arena.high_m)
    r = world.uav.radius_m
    if cfg.slab_depth_m * 2 >= (hi[:2] - lo[:2]).min():
        raise SceneError(f"slab_depth_m={cfg.slab_depth_m} leaves no room between the start and target slabs")
    if 2 * cfg.box_half_extent_m[1] > (hi[:2] - lo[:2]).min() - 2 * cfg.slab_depth_m:
        raise SceneError(f"box_half_extent_m={cfg.box_half_extent_m} boxes do not fit between the slabs")
    usable_depth = cfg.slab_depth_m - (cfg.min_clearance_m + r)
    if usable_depth <= 0:
        raise SceneError(f"slab_depth_m={cfg.slab_depth_m} is thinner than the wall clearance")
    z_lo, z_hi = cfg.z_range_m
    if not (lo[2] + r + cfg.min_clearance_m <= z_lo < z_hi <= hi[2] - r - cfg.min_clearance_m):
        raise SceneError(f"z_range_m={cfg.z_range_m} violates the wall clearance of the arena")
    # packing bound: discs of diameter min_separation_m on the slab's face area
    face_area = (max(usable_depth, cfg.min_separation_m)) * ((hi[:2] - lo[:2]).min() - 2 * (r + cfg.min_clearance_m))
    face_area *= z_hi - z_lo + cfg.min_separation_m
    capacity = face_area / (np.pi / 4 * cfg.min_separation_m**2) * 1.5 if cfg.min_separation_m > 0 else np.inf
    if cfg.num_uavs > capacity:
        raise SceneError(
            f"num_uavs={cfg.num_uavs} cannot be {cfg.min_separation_m} m apart in a start slab of this arena "
            f"(at most about {int(capacity)})"
        )


def _attempt(cfg: ScenarioConfig, world: WorldConfig, rng: np.random.Generator, seed):
    lo, hi = np.asarray(world.arena.low_m, float), np.asarray(world.arena.high_m, float)
    r = world.uav.radius_m
    axis = int(rng.integers(2))  # the lateral axis the UAVs cross (0: x, 1: y)
    sign = 1 if rng.integers(2) else -1  # start face: -1 low side, +1 high side

    # boxes: half-extents U[a, b]^3, the whole box inside the arena and between the slabs
    half = rng.uniform(*cfg.box_half_extent_m, size=(cfg.num_obstacles, 3))
    box_lo, box_hi = np.tile(lo, (cfg.num_obstacles, 1)) + half, np.tile(hi, (cfg.num_obstacles, 1)) - half
    box_lo[:, axis] += cfg.slab_depth_m
    box_hi[:, axis] -= cfg.slab_depth_m
    center = rng.uniform(box_lo, box_hi)

    boxes = BoxSet(center, half)
    starts = _place_in_slab(cfg, lo, hi, r, axis, sign, boxes, rng)
    if starts is None:
        return None, "starts"
    targets = _place_in_slab(cfg, lo, hi, r, axis, -sign, boxes, rng)
    if targets is None:
        return None, "targets"
    targets = targets[rng.permutation(cfg.num_uavs)]
    if cfg.boxes_on_path:  # centred on a uniform point of the middle third of each UAV's straight line
        k = cfg.boxes_on_path
        frac = rng.uniform(1 / 3, 2 / 3, size=(k, 1))
        center[:k] = starts[:k] + frac * (targets[:k] - starts[:k])
    scene = Scene(cfg.name, seed, lo, hi, center, half, starts, targets)
    if not is_solvable(scene, world, cfg.voxel_m, cfg.voxel_inflation_m):
        return None, "solvable"
    return scene, None


class BoxSet:
    """Axis-aligned boxes in an fcl broad-phase manager, for sphere distance queries."""

    def __init__(self, center_m: np.ndarray, half_m: np.ndarray):
        # fcl holds raw pointers: the Python objects must live as long as the manager
        self._objects = [fcl.CollisionObject(fcl.Box(*(2 * h)), fcl.Transform(c)) for c, h in zip(center_m, half_m)]
        self._manager = fcl.DynamicAABBTreeCollisionManager()
        self._manager.registerObjects(self._objects)
        self._manager.setup()

    def sphere_distance(self, point_m: np.ndarray, radius_m: float) -> float:
        """Surface distance from a sphere to the nearest box (negative when they overlap); +inf with none."""
        if not self._objects:
            return np.inf
        sphere = fcl.CollisionObject(fcl.Sphere(radius_m), fcl.Transform(np.asarray(point_m, float)))
        data = fcl.DistanceData(request=fcl.DistanceRequest(enable_signed_distance=True))
        self._manager.distance(sphere, data, fcl.defaultDistanceCallback)
        return float(data.result.min_distance)


def _place_in_slab(cfg, lo, hi, r, axis, side, boxes: BoxSet, rng) -> np.ndarray | None:
    """N points in the slab on `side` of `axis`: apart, clear of walls and boxes (fcl); None on failure."""
    margin = cfg.min_clearance_m + r  # centre distance to a wall
    p_lo, p_hi = lo + margin, hi - margin
    p_lo[2], p_hi[2] = cfg.z_range_m
    if side < 0:
        p_hi[axis] = lo[axis] + cfg.slab_depth_m
    else:
        p_lo[axis] = hi[axis] - cfg.slab_depth_m
    points: list[np.ndarray] = []
    for _ in range(cfg.num_uavs):
        for _ in range(_PLACEMENT_TRIES):
            p = rng.uniform(p_lo, p_hi)
            if points and np.min(np.linalg.norm(np.array(points) - p, axis=1)) < cfg.min_separation_m:
                continue
            if boxes.sphere_distance(p, r) < cfg.min_clearance_m:
                continue
            points.append(p)
            break
        else:
            return None
    return np.array(points)


def _voxel_axes(scene: Scene, voxel_m: float) -> list[np.ndarray]:
    """Voxel centre coordinates along x, y, z."""
    lo, hi = scene.arena_low_m, scene.arena_high_m
    shape = np.floor((hi - lo) / voxel_m + 1e-9).astype(int)
    return [lo[a] + (np.arange(shape[a]) + 0.5) * voxel_m for a in range(3)]


def _box_voxels(scene: Scene, axes: list[np.ndarray], inflate_m: float) -> list[tuple[slice, slice, slice]]:
    """Per box, the voxel index ranges it blocks (the box grown by `inflate_m`, conservative)."""
    return [tuple(slice(np.searchsorted(axes[a], c[a] - h[a] - inflate_m, side="left"),
                        np.searchsorted(axes[a], c[a] + h[a] + inflate_m, side="right")) for a in range(3))
            for c, h in zip(scene.box_center_m, scene.box_half_m)]


def free_space_grid(scene: Scene, world: WorldConfig, voxel_m: float, inflation_m: float) -> np.ndarray:
    """Boolean voxel grid (X, Y, Z) of voxel centres a UAV (plus `inflation_m`) can occupy."""
    lo, hi = scene.arena_low_m, scene.arena_high_m
    axes = _voxel_axes(scene, voxel_m)
    inflate = world.uav.radius_m + inflation_m
    free = np.ones([len(x) for x in axes], dtype=bool)
    for a in range(3):  # walls
        bad = (axes[a] < lo[a] + inflate) | (axes[a] > hi[a] - inflate)
        index = [slice(None)] * 3
        index[a] = bad
        free[tuple(index)] = False
    for box in _box_voxels(scene, axes, inflate):
        free[box] = False
    return free


def _voxel_of(scene: Scene, shape: tuple[int, ...], voxel_m: float, p: np.ndarray) -> tuple[int, ...]:
    return tuple(np.clip(((p - scene.arena_low_m) / voxel_m).astype(int), 0, np.array(shape) - 1))


def is_solvable(scene: Scene, world: WorldConfig | None = None, voxel_m: float = 0.1, inflation_m: float = 0.05) -> bool:
    """True when every start is connected to its own target through free voxels (6-connectivity)."""
    world = world or load_world()
    free = free_space_grid(scene, world, voxel_m, inflation_m)
    labels, _ = ndimage.label(free)
    for s, t in zip(scene.starts_m, scene.targets_m):
        ls, lt = labels[_voxel_of(scene, free.shape, voxel_m, s)], labels[_voxel_of(scene, free.shape, voxel_m, t)]
        if ls == 0 or ls != lt:
            return False
    return True


def blocked_uavs(scene: Scene, world: WorldConfig | None = None, voxel_m: float = 0.1,
                 inflation_m: float = 0.05) -> list[str]:
    """One line per UAV whose start is not connected to its target (as `is_solvable` decides), naming the
    box(es) that block it: the box a start or target is too close to, else the boxes around the smaller of
    the two free regions (the one that is cut off). Empty when the scene is solvable."""
    world = world or load_world()
    radius = world.uav.radius_m
    free = free_space_grid(scene, world, voxel_m, inflation_m)
    labels, _ = ndimage.label(free)
    boxes = _box_voxels(scene, _voxel_axes(scene, voxel_m), radius + inflation_m)

    def named(js) -> str:
        names = [f"box{j} (centre {_xyz(scene.box_center_m[j])})" for j in sorted(js)[:4]]
        return ", ".join(names) + (f" and {len(js) - 4} more" if len(js) > 4 else "")

    problems = []
    for i, ends in enumerate(zip(scene.starts_m, scene.targets_m)):
        voxels = [_voxel_of(scene, free.shape, voxel_m, p) for p in ends]
        ls, lt = (int(labels[v]) for v in voxels)
        if ls and ls == lt:
            continue
        if not ls or not lt:
            k = 0 if not ls else 1
            p, v = ends[k], voxels[k]
            near = [j for j, box in enumerate(boxes) if all(box[a].start <= v[a] < box[a].stop for a in range(3))]
            if near:
                gaps = box_clearance(p[None], scene.box_center_m[near], scene.box_half_m[near], radius)[0]
                j, gap = near[int(gaps.argmin())], float(gaps.min())
                how = f"overlaps {named([j])}" if gap < 0 else f"is only {gap:.2f} m clear of {named([j])}"
            else:
                how = f"is within {radius + inflation_m:.2f} m of the arena wall"
            problems.append(f"uav{i}: its {('start', 'target')[k]} {_xyz(p)} {how}")
        else:
            cut = ls if (labels == ls).sum() <= (labels == lt).sum() else lt
            rim = ndimage.binary_dilation(labels == cut)
            around = [j for j, box in enumerate(boxes) if rim[box].any()]
            by = named(around) if around else "the arena walls"
            problems.append(f"uav{i}: its start {_xyz(ends[0])} is not connected to its target {_xyz(ends[1])} "
                            f"through free space; the {('start', 'target')[cut == lt]}'s side is cut off by {by}")
    return problems


def _xyz(p: np.ndarray) -> str:
    return "(" + ", ".join(f"{x:.2f}" for x in p) + ")"


# ----------------------------------------------------------------------------------------------- MJCF


def _f(values) -> str:
    return " ".join(repr(float(v)) for v in np.atleast_1d(values))


def _asset_children(name: str) -> list[ET.Element]:
    return list(ET.parse(MJCF_DIR / name).getroot())


def _merge_defaults(root: ET.Element, elements: list[ET.Element]) -> None:
    """Append asset elements to `root`, merging repeated top-level sections (one <default> etc.)."""
    for element in elements:
        existing = root.find(element.tag)
        if existing is not None and element.tag in ("default", "asset"):
            existing.extend(list(element))
        else:
            root.append(element)


def _scene_to_mjcf(scene: Scene, world: WorldConfig) -> str:
    u = world.uav
    root = ET.Element("mujoco", model=f"flightgnn-{scene.scenario}")
    _merge_defaults(root, _asset_children("arena.xml") + _asset_children("uav.xml"))
    root.find("option").set("timestep", repr(world.time.physics_step_s))
    custom = ET.SubElement(root, "custom")
    meta = f"version={SCENE_FORMAT_VERSION} scenario={scene.scenario} seed={scene.seed}"
    ET.SubElement(custom, "text", name="flightgnn_scene", data=meta)
    ET.SubElement(custom, "numeric", name="flightgnn_arena", data=_f(np.concatenate([scene.arena_low_m, scene.arena_high_m])))

    body = ET.SubElement(root, "worldbody")
    ET.SubElement(body, "light", pos=_f((scene.arena_low_m + scene.arena_high_m) / 2 + [0, 0, 6]), dir="0 0 -1", directional="true")
    wall_c, wall_h = wall_boxes(world.arena)
    for name, c, h in zip(("x_low", "x_high", "y_low", "y_high", "floor", "ceiling"), wall_c, wall_h):
        ET.SubElement(body, "geom", name=f"wall_{name}", pos=_f(c), size=_f(h), **{"class": "floor" if name == "floor" else "wall"})
    for j, (c, h) in enumerate(zip(scene.box_center_m, scene.box_half_m)):
        ET.SubElement(body, "geom", name=f"box{j}", pos=_f(c), size=_f(h), **{"class": "obstacle"})
    for i, t in enumerate(scene.targets_m):
        ET.SubElement(body, "site", name=f"target{i}", pos=_f(t), size=_f(u.radius_m), **{"class": "target"})
    actuator = ET.SubElement(root, "actuator")
    for i, s in enumerate(scene.starts_m):
        uav = ET.SubElement(body, "body", name=f"uav{i}", pos=_f(s), childclass="uav")
        for axis, vec in zip("xyz", ("1 0 0", "0 1 0", "0 0 1")):
            # linear drag k [1/s] on a body of mass m [kg] is joint damping m*k [N s/m]
            ET.SubElement(uav, "joint", name=f"uav{i}_{axis}", axis=vec, damping=repr(u.mass_kg * u.drag_1_s))
        ET.SubElement(uav, "geom", name=f"uav{i}", size=_f(u.radius_m), mass=repr(u.mass_kg))
        for axis in "xyz":
            # force = gear * u = m * a_max * u
            ET.SubElement(actuator, "motor", name=f"uav{i}_{axis}", joint=f"uav{i}_{axis}", gear=repr(u.mass_kg * u.accel_max_m_s2), **{"class": "uav"})
    ET.indent(root)
    return ET.tostring(root, encoding="unicode") + "\n"


def load_scene(path: str | Path) -> Scene:
    """Read a scene written by `Scene.save`; SceneError names what is malformed or missing."""
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except FileNotFoundError:
        raise SceneError(f"scene file not found: {path}") from None
    except OSError as e:
        raise SceneError(f"{path}: cannot read: {e.strerror}") from None
    except ET.ParseError as e:
        raise SceneError(f"{path}: malformed XML: {e}") from None
    return scene_from_mjcf_root(root, str(path))


def scene_from_mjcf_root(root: ET.Element, where: str = "<string>") -> Scene:
    if root.tag != "mujoco":
        raise SceneError(f"{where}: not an MJCF file (root element <{root.tag}>, expected <mujoco>)")
    meta_el = root.find("custom/text[@name='flightgnn_scene']")
    arena_el = root.find("custom/numeric[@name='flightgnn_arena']")
    if meta_el is None or arena_el is None:
        raise SceneError(f"{where}: not a flightgnn scene (no <custom> text 'flightgnn_scene' / numeric 'flightgnn_arena')")
    # "version=1 scenario=NAME seed=S": a value runs to the next " key=", so names may contain spaces
    meta = dict(re.findall(r"(\w+)=(.*?)(?=\s+\w+=|\s*$)", meta_el.get("data", "")))
    if meta.get("version") != str(SCENE_FORMAT_VERSION):
        raise SceneError(f"{where}: scene format version {meta.get('version')!r}, expected {SCENE_FORMAT_VERSION}")
    arena = _floats(arena_el.get("data"), 6, where, "flightgnn_arena")
    world = root.find("worldbody")
    if world is None:
        raise SceneError(f"{where}: no <worldbody>")

    def indexed(tag: str, prefix: str) -> list[ET.Element]:
        found = {}
        for el in world.iter(tag):
            name = el.get("name", "")
            if name.startswith(prefix) and name[len(prefix):].isdigit():
                found[int(name[len(prefix):])] = el
        if sorted(found) != list(range(len(found))):
            raise SceneError(f"{where}: {prefix}* elements are not numbered 0..n-1: {sorted(found)}")
        return [found[i] for i in range(len(found))]

    boxes = indexed("geom", "box")
    uavs = indexed("body", "uav")
    targets = indexed("site", "target")
    if not uavs:
        raise SceneError(f"{where}: no UAV bodies (uav0, uav1, ...)")
    if len(targets) != len(uavs):
        raise SceneError(f"{where}: {len(uavs)} UAV bodies but {len(targets)} target sites")
    try:
        seed = None if meta.get("seed") in (None, "None") else int(meta["seed"])
    except ValueError:
        raise SceneError(f"{where}: flightgnn_scene seed is not an integer: {meta['seed']!r}") from None

    def vec(el, attr, n):
        return _floats(el.get(attr), n, where, f"{el.get('name')}.{attr}")

    return Scene(
        scenario=meta.get("scenario", "custom"),
        seed=seed,
        arena_low_m=arena[:3],
        arena_high_m=arena[3:],
        box_center_m=np.array([vec(b, "pos", 3) for b in boxes]).reshape(-1, 3),
        box_half_m=np.array([vec(b, "size", 3) for b in boxes]).reshape(-1, 3),
        starts_m=np.array([vec(b, "pos", 3) for b in uavs]),
        targets_m=np.array([vec(t, "pos", 3) for t in targets]),
    )


def _floats(text: str | None, n: int, where: str, what: str) -> np.ndarray:
    try:
        values = np.array([float(v) for v in (text or "").split()])
    except ValueError:
        raise SceneError(f"{where}: {what} is not numeric: {text!r}") from None
    if values.shape != (n,) or not np.all(np.isfinite(values)):
        raise SceneError(f"{where}: {what} needs {n} finite numbers, got {text!r}")
    return values


def check_scene_file(path: str | Path, world: WorldConfig | None = None) -> Scene:
    """Validate a scene file: readable as a scene, compiles in MuJoCo, starts/targets clear and solvable."""
    import mujoco

    scene = load_scene(path)
    try:
        mujoco.MjModel.from_xml_path(str(path))
    except ValueError as e:
        raise SceneError(f"{path}: MuJoCo cannot compile it: {e}") from None
    world = world or load_world()
    problems = blocked_uavs(scene, world)
    if problems:
        raise SceneError(f"{path}: some start is not connected to its target: " + "; ".join(problems))
    return scene
