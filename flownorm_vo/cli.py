"""Command line: ``flownorm-vo <command>``.

This module imports only the standard library so ``--help`` is instant; each command
imports what it needs when it runs (``flownorm_vo.commands``). Known failures (bad
input, bad configuration) become one line on stderr and exit code 2; ``--debug``
shows the traceback instead.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="YAML config overriding the defaults")
    p.add_argument(
        "--set",
        dest="overrides",
        metavar="KEY=VALUE",
        action="append",
        default=[],
        help="dotted override applied last, e.g. --set dataset.skip=4 (repeatable)",
    )


def _add_viewer_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--rerun",
        metavar="SPEC",
        help="live view in rerun: spawn | save:FILE.rrd | connect[:URL] | serve[:PORT]",
    )


# commands that run numba kernels: a cold cache prints the compile notice
COMPILING_COMMANDS = ("run", "demo", "synth", "experiment", "flow", "train-flow")

# Shown by ``run --help``; tests/test_cli.py checks them against the Config defaults.
RUN_DEFAULTS = {"method": "flownorm", "flow": "dis", "out": "runs/latest"}


def preset_names() -> list[str]:
    """Renderer presets (configs/synth/*.yaml of the checkout or the installed package)."""
    here = Path(__file__).resolve()
    dirs = (here.parents[1] / "configs" / "synth", here.parent / "configs" / "synth")
    return sorted({p.stem for d in dirs if d.is_dir() for p in d.glob("*.yaml")})


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every command (standard library only)."""
    parser = argparse.ArgumentParser(
        prog="flownorm-vo",
        description="Monocular direct visual odometry with FlowNorm.",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser("demo", help="render the built-in demo sequence and run on it end to end")
    p.add_argument("--out", default="runs/demo", help="output folder (default: runs/demo)")
    p.add_argument("--frames", type=int, default=None, help="number of frames to render")
    p.add_argument("--seed", type=int, default=0, help="scene and trajectory seed")
    p.add_argument("--preset", default="handheld_room",
                   help="renderer preset (default: handheld_room; see synth --help)")
    _add_viewer_arg(p)
    _add_config_args(p)

    p = sub.add_parser("run", help="run the VO on a dataset folder, a video or a camera")
    p.add_argument("path", nargs="?", help="TUM-MonoVO, ICL-NUIM, EuRoC (SEQ or SEQ/mav0), "
                   "KITTI (sequences/NN) or image folder (with calibration.yaml), or a video "
                   "file (with --calib)")
    p.add_argument("--calib", metavar="FILE", help="camera.txt or calibration.yaml of a video "
                   "or camera")
    p.add_argument("--camera", type=int, metavar="N", help="live OpenCV camera N (with --calib)")
    p.add_argument("--out", default=None, help=f"output folder (default: output.out_dir, "
                   f"{RUN_DEFAULTS['out']})")
    p.add_argument("--method", choices=("dso", "flowinit", "flownorm"),
                   help=f"tracking method (default: {RUN_DEFAULTS['method']})")
    p.add_argument("--flow", choices=("network", "dis", "oracle", "none"),
                   help=f"flow source (default: {RUN_DEFAULTS['flow']}; oracle needs rendered "
                   "depth maps, see synth --write-depth)")
    p.add_argument("--skip", type=int, help="keep every k-th frame (default: 1)")
    p.add_argument("--start", type=int, help="first frame index (default: 0)")
    p.add_argument("--end", type=int, help="stop before this frame index (default: the end)")
    p.add_argument("--max-frames", type=int, help="stop after this many frames (default: all)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_viewer_arg(p)
    _add_config_args(p)

    presets = ", ".join(preset_names()) or "none found"
    p = sub.add_parser("synth", help="render a synthetic sequence in the TUM-MonoVO layout",
                       epilog=f"presets: {presets}")
    p.add_argument("--preset", default="handheld_room",
                   help=f"preset name or YAML path (default: handheld_room; one of {presets})")
    p.add_argument("--write-depth", action="store_true",
                   help="also write depth/NNNNN.npy per frame (needed by run --flow oracle)")
    p.add_argument("--frames", type=int, default=None, help="number of frames (preset default)")
    p.add_argument("--seed", type=int, default=None, help="seed (preset default)")
    p.add_argument("--out", required=True, help="output folder")

    p = sub.add_parser("info", help="validate a dataset folder and print what it holds")
    p.add_argument("path", help="dataset folder (TUM-MonoVO, ICL-NUIM, EuRoC, KITTI or image "
                   "folder) or a video file")
    p.add_argument("--calib", metavar="FILE", help="camera.txt or calibration.yaml of a video")

    p = sub.add_parser("eval", help="score a trajectory against ground truth")
    p.add_argument("trajectory", help="estimated trajectory (TUM format) or a run folder")
    p.add_argument("--gt", help="ground-truth trajectory (TUM format; default: the run "
                   "folder's groundtruth.txt)")
    p.add_argument("--json", dest="json_out", metavar="FILE", help="also write the metrics as JSON")
    p.add_argument("--plots", metavar="DIR", help="write trajectory and error plots (PNG) to "
                   "DIR (default: into the run folder when given one)")
    _add_config_args(p)

    p = sub.add_parser("experiment", help="run an experiment spec (pair benchmark or skip sweep)")
    p.add_argument("spec", help="YAML spec, e.g. configs/experiments/pairs.yaml")
    p.add_argument("--out", required=True, help="output folder (results, tables, plots)")
    p.add_argument("--scheduler", help="Dask scheduler address (tcp://host:port) to spread runs")
    p.add_argument("--workers", type=int, help="local worker processes")
    p.add_argument(
        "--set", dest="overrides", metavar="KEY=VALUE", action="append", default=[],
        help="dotted override of the spec, e.g. --set skips=[1,4] (repeatable)",
    )

    p = sub.add_parser("report", help="tables and plots from an experiment's results")
    p.add_argument("results", help="results folder or file of an experiment")
    p.add_argument("--out", help="where to write (default: beside the results)")

    p = sub.add_parser("flow", help="optical flow from image A to image B (.flo, optional PNG)")
    p.add_argument("image_a", help="first image (host)")
    p.add_argument("image_b", help="second image (target)")
    p.add_argument("--out", required=True, help="output .flo file, at A's full resolution")
    p.add_argument("--source", choices=("network", "dis"), default="network", help="flow source")
    p.add_argument("--png", help="also write a colour-coded PNG")
    p.add_argument("--weights", help="network weights file (default: the shipped ones)")

    p = sub.add_parser("train-flow", help="train the flow network on rendered pairs")
    p.add_argument("config", nargs="?", default="configs/train_flow.yaml", help="training YAML")
    p.add_argument(
        "--set", dest="overrides", metavar="KEY=VALUE", action="append", default=[],
        help="dotted override of the training config (repeatable)",
    )

    p = sub.add_parser("config", help="print the resolved configuration or its reference")
    p.add_argument("--reference", action="store_true", help="print the key reference (Markdown)")
    _add_config_args(p)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    from flownorm_vo.jit_cache import CompileNotice, configure_cache_dir, reduce_compile_costs

    configure_cache_dir()  # a per-user numba cache when the package folder is read-only
    if args.command in COMPILING_COMMANDS:
        reduce_compile_costs()  # before any kernel compiles
    from flownorm_vo import commands  # heavy imports start here, after --help
    from flownorm_vo.errors import FlownormError

    handler = getattr(commands, "cmd_" + args.command.replace("-", "_"))
    notice = CompileNotice().install() if args.command in COMPILING_COMMANDS else None
    ok = False
    try:
        code = int(handler(args) or 0)
        ok = code == 0
        return code
    except FlownormError as exc:
        if args.debug:
            raise
        print(f"flownorm-vo: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("flownorm-vo: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # an unexpected bug: still one line unless --debug
        from flownorm_vo.interrupt import caused_by_interrupt

        if caused_by_interrupt(exc):  # SIGINT surfacing inside a C call (numba dispatcher)
            print("flownorm-vo: interrupted", file=sys.stderr)
            return 130
        if args.debug:
            raise
        print(
            f"flownorm-vo: internal error: {type(exc).__name__}: {exc} (rerun with --debug)",
            file=sys.stderr,
        )
        return 1
    finally:
        if notice is not None:
            notice.close(report=ok)


if __name__ == "__main__":
    sys.exit(main())
