"""Pictures of scenes and flights as PNG files.

`render_scene_png` uses MuJoCo's offscreen renderer (MUJOCO_GL=osmesa on a CPU machine: Debian's
libosmesa6 and PyOpenGL; egl where a GPU is present) and falls back to a matplotlib 3-D view when no GL
context can be made. `plot_flight_png` draws trajectories over the scene's boxes with matplotlib.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from flightgnn.paths import atomic_path
from flightgnn.scene import Scene


def render_scene_png(scene: Scene, path: str | Path, width: int = 960, height: int = 720) -> tuple[Path, str]:
    """Write a picture of `scene`; returns (path, how) with how = "mujoco" or "matplotlib"."""
    path = Path(path)
    try:
        image = _mujoco_image(scene, width, height)
    except Exception:  # no GL context on this machine: fall back to a 3-D plot
        plot_flight_png(scene, path)
        return path, "matplotlib"
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        Image.fromarray(image).save(tmp)
    return path, "mujoco"


def _mujoco_image(scene: Scene, width: int, height: int) -> np.ndarray:
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    import mujoco

    model = mujoco.MjModel.from_xml_string(scene.to_mjcf())
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    camera = mujoco.MjvCamera()
    camera.lookat[:] = (scene.arena_low_m + scene.arena_high_m) / 2
    camera.distance = 1.9 * float(np.max(scene.arena_high_m - scene.arena_low_m))
    camera.azimuth, camera.elevation = 120.0, -40.0
    renderer = mujoco.Renderer(model, height=height, width=width)
    try:
        renderer.update_scene(data, camera=camera)
        return renderer.render().copy()
    finally:
        renderer.close()


def _box_faces(center: np.ndarray, half: np.ndarray) -> list[np.ndarray]:
    corners = center + half * np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
    faces = [(0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5)]
    return [corners[list(f)] for f in faces]


def plot_flight_png(scene: Scene, path: str | Path, tracks_m: dict[str, np.ndarray] | None = None,
                    title: str | None = None) -> Path:
    """3-D view of the scene with optional trajectories: tracks_m maps a label to (T, N, 3) positions."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    fig = plt.figure(figsize=(8, 7))
    ax = fig.add_subplot(projection="3d")
    faces = [f for c, h in zip(scene.box_center_m, scene.box_half_m) for f in _box_faces(c, h)]
    if faces:
        ax.add_collection3d(Poly3DCollection(faces, facecolor=(0.55, 0.5, 0.45, 0.25), edgecolor=(0.3, 0.3, 0.3, 0.3)))
    colours = plt.cm.tab10(np.arange(scene.num_uavs) % 10)
    ax.scatter(*scene.starts_m.T, c=colours, marker="o", s=40, label="starts")
    ax.scatter(*scene.targets_m.T, c=colours, marker="*", s=120, label="targets")
    styles = ["-", "--", ":", "-."]
    for k, (label, track) in enumerate((tracks_m or {}).items()):
        for i in range(track.shape[1]):
            ax.plot(*track[:, i].T, styles[k % len(styles)], color=colours[i], lw=1.5,
                    label=label if i == 0 else None)
    lo, hi = scene.arena_low_m, scene.arena_high_m
    ax.set_xlim(lo[0], hi[0]), ax.set_ylim(lo[1], hi[1]), ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(hi - lo)
    ax.set_xlabel("x east [m]"), ax.set_ylabel("y north [m]"), ax.set_zlabel("z up [m]")
    ax.set_title(title or f"{scene.scenario} scene, seed {scene.seed}")
    ax.legend(loc="upper left", fontsize=8)
    return save_figure(fig, path)


def save_figure(fig, path: str | Path) -> Path:
    """Save a matplotlib figure as PNG atomically (creating missing folders) and close it, even on failure."""
    import matplotlib.pyplot as plt

    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=110, bbox_inches="tight")
    finally:
        plt.close(fig)
    return path
