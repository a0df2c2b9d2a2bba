"""Where a bridge flight differs from the environment's before the policy does anything (issue 13, diagnostics).

Flies scenes as `tools/fly_bridge_suite.py` does (the bridge against the simulated endpoint on a paced
clock) with the endpoint instrumented, and reports:
- timing: how long after a LOCAL_POSITION_NED the setpoint that answers it takes effect, in vehicle time
  (the environment applies an action at once, on the observation's physics step);
- the start: each vehicle's offset from its scene start and its speed when its scored flight begins (the
  environment starts every UAV at rest on its start).

    python tools/bridge_flight_probe.py --vehicle-model arducopter --scenes 2
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import fly_bridge_suite as suite  # noqa: E402

from firmware_bridge import endpoint, fleet_sim  # noqa: E402
from flightgnn.evaluate import EVAL_SEED_BASE  # noqa: E402
from flightgnn.scene import generate_scene  # noqa: E402


def probe(seeds: list[int], vehicle_model: str, time_scale: float) -> dict:
    sent_at: dict[int, float] = {}
    delays_s: list[float] = []
    starts: list[tuple[np.ndarray, float]] = []
    send, setpoint = endpoint.SimulatedEndpoint._send_stream, endpoint.SimulatedEndpoint._setpoint
    start_scoring = fleet_sim.FleetSim.start_scoring

    def timed_send(self, v, msg_id):
        if msg_id == endpoint._MSG_LOCAL_POSITION_NED:
            sent_at[v.index] = self.sim.t_s
        return send(self, v, msg_id)

    def timed_setpoint(self, v, message):
        if v.index in sent_at and self.sim.scoring[v.index]:
            delays_s.append(self.sim.t_s - sent_at[v.index])
        return setpoint(self, v, message)

    def first_start(self, i):
        if not self.scoring[i] and self.scored_steps[i] == 0:
            starts.append((self.pos[i].copy(), float(np.linalg.norm(self.vel[i]))))
        return start_scoring(self, i)

    endpoint.SimulatedEndpoint._send_stream, endpoint.SimulatedEndpoint._setpoint = timed_send, timed_setpoint
    fleet_sim.FleetSim.start_scoring = first_start
    offsets, speeds = [], []
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for seed in seeds:
                n0 = len(starts)
                suite.fly_scene(seed, suite.DEFAULT_POLICY[vehicle_model], vehicle_model, time_scale, Path(tmp))
                scene = generate_scene("hard", seed=seed)
                for k, (pos, speed) in enumerate(starts[n0:]):  # in the order the vehicles start
                    offsets.append(float(np.min(np.linalg.norm(scene.starts_m - pos, axis=1))))
                    speeds.append(speed)
    finally:
        endpoint.SimulatedEndpoint._send_stream, endpoint.SimulatedEndpoint._setpoint = send, setpoint
        fleet_sim.FleetSim.start_scoring = start_scoring
    d_ms = 1000 * np.array(delays_s)
    return {"setpoints": len(d_ms), "delay_ms_median": float(np.median(d_ms)), "delay_ms_max": float(d_ms.max()),
            "share_late_by_a_physics_step_or_more": float(np.mean(d_ms > 1.0)),
            "start_offset_m_max": float(max(offsets)), "start_speed_m_s_max": float(max(speeds)),
            "start_speed_m_s_median": float(np.median(speeds)), "vehicles": len(speeds)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicle-model", choices=("ideal", "arducopter"), default="arducopter")
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--seed", type=int, default=EVAL_SEED_BASE)
    ap.add_argument("--time-scale", type=float, default=4.0)
    args = ap.parse_args()
    out = probe([args.seed + k for k in range(args.scenes)], args.vehicle_model, args.time_scale)
    for k, v in out.items():
        print(f"{k:38s} {v:.3f}" if isinstance(v, float) else f"{k:38s} {v}")


if __name__ == "__main__":
    main()
