"""The `flightgnn` command: a thin layer over library functions, one module per subcommand.

Each module `flightgnn/cli/<name>_cmd.py` defines `add_arguments(parser)` and `run(args) -> int`; it is
imported only when its command runs, so `flightgnn --help` and the bridge stay free of torch. A `run`
starts with `check_paths`, so a missing input or an unwritable output is one line and exit 2 before any
heavy import or work. Every option's help shows its default.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from pathlib import Path
from typing import Iterable

from flightgnn.paths import check_input_path, check_output_path

COMMANDS = {
    "scene": ("scene_cmd", "generate, preview or check MJCF scenes"),
    "fly": ("fly_cmd", "fly a scripted controller or a checkpoint and print the paper's metrics"),
    "train": ("train_cmd", "train EC-InforMAPPO / InforMAPPO / RMAPPO (with --curriculum: easy -> medium -> hard) "
                           "or the off-policy RMADDPG / RMATD3"),
    "evaluate": ("evaluate_cmd", "evaluate a checkpoint over seeded episodes (the paper's four metrics)"),
    "export-onnx": ("export_cmd", "export a checkpoint's deterministic actor to ONNX and verify it"),
    "twin-check": ("twin_cmd", "hold the PyBullet twin against MuJoCo (open and closed loop)"),
    "endpoint": ("endpoint_cmd", "run the simulated MAVLink autopilot endpoint (fake ArduCopter)"),
    "bridge": ("bridge_cmd", "run the MAVLink bridge daemon: ONNX policy -> SET_POSITION_TARGET_LOCAL_NED"),
    "demo": ("demo_cmd", "fly the best available policy on a fresh hard scene and draw the flight"),
}


class _HelpFormatter(argparse.HelpFormatter):
    """Appends "(default: X)" to an option's help unless it says its default already (or there is none)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        help_text = action.help or ""
        default = action.default
        unset = default is None or default is False or default is argparse.SUPPRESS or default == []
        if "default" in help_text or not action.option_strings or action.required or unset:
            return help_text
        shown = " ".join(map(str, default)) if isinstance(default, (list, tuple)) else str(default)
        return f"{help_text} (default: {shown.replace('%', '%%')})".lstrip()


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    """The parser; only the subcommand named in `argv` gets its (lazily imported) arguments."""
    requested = {a for a in argv[:2] if a in COMMANDS}
    parser = argparse.ArgumentParser(prog="flightgnn", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text, formatter_class=_HelpFormatter)
        p.set_defaults(_module=module)
        if name in requested:
            _load(module).add_arguments(p)
    return parser


def _load(module: str):
    return importlib.import_module(f"flightgnn.cli.{module}")


def check_paths(args: argparse.Namespace, *, read: Iterable[str] = (), write: Iterable[str] = (),
                write_parents: Iterable[str] = (), write_dirs: Iterable[str] = ()) -> None:
    """Check the paths of these options (attribute names of `args`; unset ones are skipped) before any work.

    read: input files; write: output files whose folder must exist; write_parents: output files whose
    missing folders the command creates; write_dirs: output folders (created, with their parents, by the
    command). Raises flightgnn.paths.PathError; creates nothing.
    """
    def given(names: Iterable[str]):
        for name in names:
            value = getattr(args, name)
            for path in value if isinstance(value, list) else [value]:
                if path is not None:
                    yield f"--{name.replace('_', '-')}", Path(path)

    for what, path in given(read):
        check_input_path(path, what=what)
    for what, path in given(write):
        check_output_path(path, what=what, make_parents=False)
    for what, path in given(write_parents):
        check_output_path(path, what=what, make_parents=True)
    for what, path in given(write_dirs):
        check_output_path(path, what=what, make_parents=True, directory=True)


def main(argv: list[str] | None = None) -> int:
    # OpenMP threads that spin while waiting starve each other as soon as another process holds a core:
    # the training run went from ~2,100 to ~250 environment steps/s on this 2-core machine under load.
    # Set before torch is imported (the commands import it lazily); an explicit setting wins.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    try:
        return int(_load(args._module).run(args) or 0)
    except KeyboardInterrupt:
        return 130
    except (ValueError, FileNotFoundError, RuntimeError) as e:  # the library's errors name the problem
        print(f"flightgnn {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
