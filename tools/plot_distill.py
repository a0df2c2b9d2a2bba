"""Training curves of a distilled run: the student's own flights per DAgger round (distill.csv), then the
PPO fine-tuning's training episodes (progress.csv), success and collision rate against environment steps.

    python tools/plot_distill.py runs/distill models/policies/ec_informappo_distilled_training.png
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path


def read_rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with path.open() as f:
        return list(csv.DictReader(f))


def plot(run: Path, png: Path, title: str = "EC-InforMAPPO distilled") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from flightgnn.render import save_figure

    dagger = [r for r in read_rows(run / "distill.csv") if r.get("student_success")]
    ppo = read_rows(run / "progress.csv")
    if not dagger and not ppo:
        raise SystemExit(f"{run}: neither distill.csv nor progress.csv has rows")
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    for ax, (dkey, pkey, label) in zip(axes, (("student_success", "success_rate", "success rate"),
                                              ("student_collision", "collision_rate", "collision rate"))):
        ax.plot([int(r["step"]) / 1e6 for r in dagger], [float(r[dkey]) for r in dagger], "o-", ms=3,
                label="DAgger: the student's own flights (before each refit)")
        ax.plot([int(r["step"]) / 1e6 for r in ppo], [float(r[pkey]) for r in ppo], lw=1.2,
                label="PPO fine-tuning: training episodes (sampled actions)")
        if dagger:
            ax.axvline(int(dagger[-1]["step"]) / 1e6, color="grey", ls="--", lw=0.8)
        ax.set_xlabel("environment steps [M] (teacher flights included)")
        ax.set_ylabel(label)
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="lower right", fontsize=8)
    fig.suptitle(f"{title}: training scenes of {run.name}")
    return save_figure(fig, png)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="the run folder (distill.csv, progress.csv)")
    ap.add_argument("png", type=Path, help="the picture to write")
    args = ap.parse_args()
    print(f"wrote {plot(args.run, args.png)}")


if __name__ == "__main__":
    main()
