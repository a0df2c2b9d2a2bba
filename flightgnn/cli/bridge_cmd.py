"""`flightgnn bridge --config bridge.toml`: the MAVLink bridge daemon (firmware_bridge.bridge).

Runs until SIGINT/SIGTERM (or bridge.max_steps), holding every vehicle on exit. Logs go to stderr;
--log-level DEBUG shows every event. --json PATH writes the flight's metrics computed from the flight log
(DESIGN §9), so it needs bridge.flight_log in the config: without one the command refuses before it
connects, rather than fly a flight whose metrics it cannot write. Never imports torch.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from flightgnn.cli import check_paths


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, required=True, help="bridge.toml (see firmware_bridge/examples)")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                   help="stderr log level; DEBUG shows every event")
    p.add_argument("--json", type=Path,
                   help="write the flight's metrics (from bridge.flight_log, which it needs) as JSON "
                        "(its folder must exist)")
    p.add_argument("--report", type=Path,
                   help="write the bridge's run report (counters, latencies) as JSON (its folder must exist)")


def run(args: argparse.Namespace) -> int:
    check_paths(args, read=["config"], write=["json", "report"])
    from firmware_bridge.bridge import BridgeError, run_bridge
    from firmware_bridge.config import load_bridge_config
    from flightgnn.paths import check_output_path, write_atomic

    config = load_bridge_config(args.config)
    if args.json and config.flight_log is None:
        raise ValueError(f"--json needs bridge.flight_log in {args.config} (the metrics are computed from the "
                         f"flight log), e.g. flight_log = \"flight.jsonl\"; nothing was flown")
    if config.flight_log is not None:
        check_output_path(config.flight_log, what=f"{args.config}: bridge.flight_log", make_parents=True)
    logging.basicConfig(level=args.log_level, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        report = run_bridge(config, install_signal_handlers=True)
    except BridgeError as e:
        print(f"flightgnn bridge: error: {e}", file=sys.stderr)
        return 3
    print(f"bridge: {report.exit_reason}; {report.steps} control steps; holds {report.hold_steps}; "
          f"telemetry->setpoint latency {report.latency_ms} ms", flush=True)
    if args.report:
        write_atomic(args.report, json.dumps(report.__dict__, indent=2, default=str) + "\n")
    if args.json:
        from firmware_bridge.flightlog import flight_metrics
        from flightgnn.metrics import format_table, write_json

        metrics = flight_metrics(report.flight_log)
        print(format_table({"bridge flight (from its log)": metrics}))
        write_json(args.json, metrics)
    return 0
