"""Fit the ArduCopter response model to the SITL traces and report its error per trace (issue 13, item 2).

    python tools/fit_arducopter.py                      # replay with the shipped fit, print the table
    python tools/fit_arducopter.py --fit                # fit again (all sysid segments together), print both
    python tools/fit_arducopter.py --fit --json results/arducopter_fit.json

Traces: `../shared/sitl/` (or --traces DIR), see its README. Every segment of the system-identification
set (the accel, velocity, ramp and hold tests and the position re-centres between them) is replayed from
its first setpoint: the model starts at the measured state there, receives the recorded setpoints at their
autopilot times (`time_boot_ms_est`) and runs open loop (nothing measured is fed back but its own
integrated state) to the segment's end; position and velocity are compared with LOCAL_POSITION_NED at
every telemetry sample. The flights of `arducopter_guided_accel.csv` (the policy in accel mode, 3
vehicles, 2 runs) are replayed the same way, from their first step, as a check the fit never saw: the
bridge's holds there were zero-velocity setpoints.

The fit minimises, over all sysid segments together with equal weight per segment, the mean squared
velocity error plus (0.3 /s)² times the mean squared position error, plus a weak pull of every parameter
towards ArduCopter's default (PRIOR_WEIGHT per parameter range: the SITL flew the default parameters, and
the two vertical segments alone cannot pin the vertical gains) — scipy least_squares, the Jacobian by
finite differences evaluated as one batch of parameter sets.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path
from typing import NamedTuple

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from flightgnn.vehicle_model import (ACCEL, ARDUCOPTER_FIT, POS, POSVELACCEL, VELACCEL,  # noqa: E402
                                     ArduCopterParams, ArduCopterResponse)

DEFAULT_TRACES = REPO.parent / "shared" / "sitl"
DT = 0.01
POSITION_WEIGHT_1_S = 0.3
PRIOR_WEIGHT = 0.4  # m/s of RMS velocity error per parameter range moved away from ArduCopter's default
_MASK_SUBMODE = {0x0C3F: ACCEL, 0x0DC7: VELACCEL, 0x0C07: VELACCEL, 0x0DF8: POS, 0x0C00: POSVELACCEL}
_BOUNDS = {  # name -> (low, high)
    "jerk_xy_m_s3": (1.0, 20.0), "accel_xy_m_s2": (0.5, 6.0), "kp_pos_xy_1_s": (0.2, 4.0),
    "kp_vel_xy_1_s": (0.3, 8.0), "lag_xy_s": (0.01, 0.6), "delay_xy_s": (0.0, 0.4),
    "accel_limit_xy_m_s2": (1.5, 8.0), "accel_limit_slope_1_s": (0.0, 0.6), "jerk_z_m_s3": (1.0, 20.0), "accel_z_m_s2": (0.3, 6.0),
    "kp_pos_z_1_s": (0.2, 4.0), "kp_vel_z_1_s": (0.5, 12.0), "lag_z_s": (0.01, 0.6), "delay_z_s": (0.0, 0.4),
}


def ned_to_enu(x: np.ndarray) -> np.ndarray:
    return np.stack([x[..., 1], x[..., 0], -x[..., 2]], axis=-1)


class Trace(NamedTuple):
    """One replay: setpoints (times, sub-modes, ENU targets) and telemetry (times, ENU position, velocity)."""

    name: str
    kind: str  # sysid | flight
    sp_t: np.ndarray  # (K,) s, autopilot time
    sp_mode: np.ndarray  # (K,) sub-mode
    sp_p: np.ndarray  # (K, 3)
    sp_v: np.ndarray
    sp_a: np.ndarray
    tel_t: np.ndarray  # (M,)
    tel_p: np.ndarray  # (M, 3)
    tel_v: np.ndarray
    floor_z_m: float | None = None  # the ground (flights: the scene's floor), where the vehicle stops


def _floats(rows, cols) -> np.ndarray:
    return np.array([[float(r[c]) if r[c] != "" else np.nan for c in cols] for r in rows], np.float64)


def load_sysid(traces: Path) -> list[Trace]:
    with (traces / "arducopter_sysid_setpoints.csv").open() as f:
        sp = list(csv.DictReader(f))
    with (traces / "arducopter_sysid_telemetry.csv").open() as f:
        tel = list(csv.DictReader(f))
    names = list(dict.fromkeys(r["segment"] for r in sp))
    out = []
    for name in names:
        s = [r for r in sp if r["segment"] == name]
        t = [r for r in tel if r["segment"] == name]
        if not s or not t:
            continue
        mask = np.array([int(r["type_mask"], 16) for r in s])
        out.append(Trace(
            name=name, kind="sysid", sp_t=_floats(s, ["time_boot_ms_est"])[:, 0] / 1000.0,
            sp_mode=np.array([_MASK_SUBMODE[m] for m in mask]),
            sp_p=ned_to_enu(_floats(s, ["x_north_m", "y_east_m", "z_down_m"])),
            sp_v=ned_to_enu(_floats(s, ["vx_north_mps", "vy_east_mps", "vz_down_mps"])),
            sp_a=ned_to_enu(_floats(s, ["afx_north_mps2", "afy_east_mps2", "afz_down_mps2"])),
            tel_t=_floats(t, ["time_boot_ms"])[:, 0] / 1000.0,
            tel_p=ned_to_enu(_floats(t, ["x_north_m", "y_east_m", "z_down_m"])),
            tel_v=ned_to_enu(_floats(t, ["vx_north_mps", "vy_east_mps", "vz_down_mps"]))))
    return out


def load_flights(traces: Path) -> list[Trace]:
    """The bridge flights (ENU already): accel setpoints, zero-velocity holds where `hold` is set."""
    with (traces / "arducopter_guided_accel.csv").open() as f:
        rows = list(csv.DictReader(f))
    out = []
    for run in dict.fromkeys(r["run"] for r in rows):
        for vehicle in dict.fromkeys(r["vehicle"] for r in rows if r["run"] == run):
            rr = [r for r in rows if r["run"] == run and r["vehicle"] == vehicle]
            t = _floats(rr, ["t_s"])[:, 0]
            held = np.array([r["hold"] != "" for r in rr])
            a = np.nan_to_num(_floats(rr, ["sent_ax", "sent_ay", "sent_az"]))
            zeros = np.zeros_like(a)
            age = _floats(rr, ["telemetry_age_s"])[:, 0]
            out.append(Trace(name=f"{run}/{vehicle}", kind="flight", sp_t=t,
                             sp_mode=np.where(held, VELACCEL, ACCEL), sp_p=zeros, sp_v=zeros,
                             sp_a=np.where(held[:, None], 0.0, a), tel_t=t - age,
                             tel_p=_floats(rr, ["px", "py", "pz"]), tel_v=_floats(rr, ["vx", "vy", "vz"]),
                             floor_z_m=0.0))
    return out


def _initial_accel(tr: Trace) -> np.ndarray:
    """The vehicle's acceleration at the first setpoint, from the velocity over the first 0.1 s."""
    k = np.searchsorted(tr.tel_t, tr.sp_t[0])
    j = min(k + 5, len(tr.tel_t) - 1)
    if j <= k:
        return np.zeros(3)
    return (tr.tel_v[j] - tr.tel_v[k]) / max(tr.tel_t[j] - tr.tel_t[k], 1e-3)


def replay(traces: list[Trace], params: ArduCopterParams | dict) -> list[tuple[np.ndarray, np.ndarray]]:
    """Model position and velocity at every telemetry time of every trace, for P parameter sets at once.

    params: an ArduCopterParams, or a dict of arrays (P,) per field (others from ARDUCOPTER_FIT).
    Returns per trace (pos (P, M, 3), vel (P, M, 3)).
    """
    if isinstance(params, ArduCopterParams):
        params = {k: np.array([v]) for k, v in params.as_dict().items()}
    n_sets = len(next(iter(params.values())))
    base = ARDUCOPTER_FIT.as_dict()
    fields = {k: np.asarray(params.get(k, np.full(n_sets, base[k])), np.float64).reshape(n_sets, 1)
              for k in base}
    model = ArduCopterResponse((n_sets, len(traces)), DT, ArduCopterParams(**fields))
    t0 = np.array([tr.sp_t[0] for tr in traces])
    t_end = np.array([max(tr.tel_t[-1], tr.sp_t[-1]) for tr in traces])
    steps = int(np.ceil((t_end - t0).max() / DT)) + 2
    shape = (n_sets, len(traces), 3)
    pos = np.zeros(shape)
    vel = np.zeros(shape)
    for s, tr in enumerate(traces):
        k = int(np.clip(np.searchsorted(tr.tel_t, tr.sp_t[0]), 0, len(tr.tel_t) - 1))
        pos[:, s], vel[:, s] = tr.tel_p[k], tr.tel_v[k]
    a0 = np.array([_initial_accel(tr) for tr in traces])
    model.reset(np.ones((n_sets, len(traces)), bool), pos, vel)
    model.submode[:] = -1  # the first setpoint re-initialises from the measured state
    model.accel[:] = a0
    model._lagged[:] = a0
    model._buf[:] = a0
    sp_index = [0] * len(traces)
    floor = np.array([-np.inf if tr.floor_z_m is None else tr.floor_z_m for tr in traces])[None, :]
    hist_t = np.arange(steps) * DT
    hist_p = np.zeros((steps,) + shape)
    hist_v = np.zeros((steps,) + shape)
    for j in range(steps):
        now = t0 + j * DT
        new = {}
        for s, tr in enumerate(traces):
            while sp_index[s] < len(tr.sp_t) and tr.sp_t[sp_index[s]] <= now[s] + 1e-9:
                new[s] = sp_index[s]
                sp_index[s] += 1
        for mode in set(traces[s].sp_mode[k] for s, k in new.items()):
            where = np.zeros((n_sets, len(traces)), bool)
            p_cmd, v_cmd, a_cmd = np.zeros(shape), np.zeros(shape), np.zeros(shape)
            for s, k in new.items():
                if traces[s].sp_mode[k] == mode:
                    where[:, s] = True
                    p_cmd[:, s], v_cmd[:, s], a_cmd[:, s] = traces[s].sp_p[k], traces[s].sp_v[k], traces[s].sp_a[k]
            model.command(where, int(mode), pos, vel, p_cmd, v_cmd, a_cmd)
        hist_p[j], hist_v[j] = pos, vel
        a = model.step(pos, vel)
        vel = vel + DT * a
        pos = pos + DT * vel
        ground = pos[..., 2] < floor
        pos[..., 2] = np.where(ground, floor, pos[..., 2])
        vel = np.where(ground[..., None], 0.0, vel)
    out = []
    for s, tr in enumerate(traces):
        tq = np.clip(tr.tel_t - t0[s], 0.0, hist_t[-1])
        mp = np.stack([[np.interp(tq, hist_t, hist_p[:, q, s, ax]) for ax in range(3)] for q in range(n_sets)], 0)
        mv = np.stack([[np.interp(tq, hist_t, hist_v[:, q, s, ax]) for ax in range(3)] for q in range(n_sets)], 0)
        out.append((mp.transpose(0, 2, 1), mv.transpose(0, 2, 1)))
    return out


def _window(tr: Trace) -> np.ndarray:
    return tr.tel_t >= tr.sp_t[0]


def errors(traces: list[Trace], params) -> list[dict]:
    """Per trace: RMS velocity error (m/s, 3-D), RMS position error (m), max position error, samples."""
    rows = []
    for tr, (mp, mv) in zip(traces, replay(traces, params)):
        w = _window(tr)
        ev = np.linalg.norm(mv[0][w] - tr.tel_v[w], axis=-1)
        ep = np.linalg.norm(mp[0][w] - tr.tel_p[w], axis=-1)
        rows.append({"trace": tr.name, "kind": tr.kind, "samples": int(w.sum()),
                     "duration_s": round(float(tr.tel_t[w][-1] - tr.tel_t[w][0]), 2),
                     "vel_rms_m_s": round(float(np.sqrt(np.mean(ev ** 2))), 4),
                     "pos_rms_m": round(float(np.sqrt(np.mean(ep ** 2))), 4),
                     "pos_max_m": round(float(ep.max()), 4),
                     "peak_speed_m_s": round(float(np.linalg.norm(tr.tel_v[w], axis=-1).max()), 3)})
    return rows


def fit(traces: list[Trace], start: ArduCopterParams, max_nfev: int = 40) -> tuple[ArduCopterParams, dict]:
    from scipy.optimize import least_squares

    names = list(ArduCopterParams.FIELDS_FITTED)
    lo = np.array([_BOUNDS[n][0] for n in names])
    hi = np.array([_BOUNDS[n][1] for n in names])
    x0 = np.clip(np.array([getattr(start, n) for n in names]), lo, hi)
    x_prior = x0.copy()
    scale = hi - lo
    cache: dict = {}

    def residuals_batch(xs: np.ndarray) -> np.ndarray:
        out = replay(traces, {n: xs[:, i] for i, n in enumerate(names)})
        res = []
        for tr, (mp, mv) in zip(traces, out):
            w = _window(tr)
            n = w.sum()
            r_v = (mv[:, w] - tr.tel_v[w]).reshape(len(xs), -1) / np.sqrt(n)
            r_p = POSITION_WEIGHT_1_S * (mp[:, w] - tr.tel_p[w]).reshape(len(xs), -1) / np.sqrt(n)
            res += [r_v, r_p]
        res.append(PRIOR_WEIGHT * (xs - x_prior) / scale / np.sqrt(len(traces)))
        return np.concatenate(res, axis=1)

    def fun(x):
        key = x.tobytes()
        if key not in cache:
            cache.clear()
            step = 1e-3 * scale
            xs = np.vstack([x] + [x + np.eye(len(x))[i] * step[i] for i in range(len(x))])
            r = residuals_batch(xs)
            cache[key] = (r[0], ((r[1:] - r[0]) / step[:, None]).T)
        return cache[key][0]

    def jac(x):
        fun(x)
        return cache[x.tobytes()][1]

    result = least_squares(fun, x0, jac=jac, bounds=(lo, hi), max_nfev=max_nfev, x_scale=scale, verbose=0)
    fitted = start.replace(**{n: float(round(v, 4)) for n, v in zip(names, result.x)})
    info = {"cost": float(result.cost), "nfev": int(result.nfev), "status": int(result.status),
            "message": str(result.message)}
    return fitted, info


def stopping_table(params: ArduCopterParams, speeds=(1.0, 2.0, 3.0)) -> list[dict]:
    """Distance a vehicle flying steadily at v (velocity setpoints) travels after a zero-velocity hold."""
    rows = []
    for v0 in speeds:
        m = ArduCopterResponse((1,), DT, params)
        pos, vel = np.zeros((1, 3)), np.array([[v0, 0.0, 0.0]])
        m.command(np.ones(1, bool), VELACCEL, pos, vel, v_cmd=vel)
        m.vel_d[:] = vel
        for _ in range(int(1.0 / DT)):  # settle at v0
            a = m.step(pos, vel)
            vel = vel + DT * a
            pos = pos + DT * vel
        start = pos[0, 0]
        m.command(np.ones(1, bool), VELACCEL, pos, vel)
        for k in range(int(8.0 / DT)):
            a = m.step(pos, vel)
            vel = vel + DT * a
            pos = pos + DT * vel
            if vel[0, 0] <= 0.0:
                break
        rows.append({"speed_m_s": v0, "stop_m": round(float(pos[0, 0] - start), 3), "stop_s": round((k + 1) * DT, 2)})
    return rows


def print_table(title: str, rows: list[dict]) -> None:
    print(f"\n{title}")
    print(f"{'trace':32s} {'s':>6s} {'peak m/s':>8s} {'vel RMS m/s':>11s} {'pos RMS m':>9s} {'pos max m':>9s}")
    for r in rows:
        print(f"{r['trace']:32s} {r['duration_s']:6.1f} {r['peak_speed_m_s']:8.2f} {r['vel_rms_m_s']:11.3f} "
              f"{r['pos_rms_m']:9.3f} {r['pos_max_m']:9.3f}")
    for kind in ("sysid", "flight"):
        sub = [r for r in rows if r["kind"] == kind]
        if sub:
            print(f"{'all ' + kind + ' (median / max)':32s} {'':6s} {'':8s} "
                  f"{np.median([r['vel_rms_m_s'] for r in sub]):5.3f}/{max(r['vel_rms_m_s'] for r in sub):5.3f} "
                  f"{np.median([r['pos_rms_m'] for r in sub]):4.2f}/{max(r['pos_rms_m'] for r in sub):4.2f}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--traces", type=Path, default=DEFAULT_TRACES, help="folder with the SITL CSV traces")
    ap.add_argument("--fit", action="store_true", help="fit the parameters again (from ArduCopter's defaults)")
    ap.add_argument("--max-nfev", type=int, default=40, help="least-squares iterations")
    ap.add_argument("--json", type=Path, help="write parameters and per-trace errors as JSON")
    args = ap.parse_args(argv)
    sysid, flights = load_sysid(args.traces), load_flights(args.traces)
    params = ARDUCOPTER_FIT
    report: dict = {}
    if args.fit:
        params, info = fit(sysid, ArduCopterParams(), args.max_nfev)
        report["fit"] = info
        print("fitted:", ", ".join(f"{n}={getattr(params, n)}" for n in ArduCopterParams.FIELDS_FITTED))
        print_table("ArduCopter defaults (before the fit)", errors(sysid + flights, ArduCopterParams()))
    rows = errors(sysid + flights, params)
    print_table("fitted model" if args.fit else "shipped fit (flightgnn.vehicle_model.ARDUCOPTER_FIT)", rows)
    stops = stopping_table(params)
    print("\nzero-velocity hold from steady speed (SITL: 0.68 m from 1 m/s, 1.60 m from 2, 2.95 m from 3):")
    for r in stops:
        print(f"  {r['speed_m_s']:.0f} m/s -> {r['stop_m']:.2f} m in {r['stop_s']:.2f} s")
    report.update(params=params.as_dict(), traces=rows, stopping=stops)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
