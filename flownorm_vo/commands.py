"""Implementations of the CLI commands (imported only once a command runs)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from flownorm_vo.config import Config, config_reference, load_config, to_dict
from flownorm_vo.errors import ConfigError, InputError


def _load(args: argparse.Namespace) -> Config:
    """Defaults ← --config ← the command's own flags ← --set (the most specific wins)."""
    flags = []
    for attr, key in (("method", "method"), ("flow", "flow.source"), ("skip", "dataset.skip"),
                      ("start", "dataset.start"), ("end", "dataset.end"),
                      ("max_frames", "dataset.max_frames")):
        value = getattr(args, attr, None)
        if value is not None:
            flags.append((f"{key}={value}", "--" + attr.replace("_", "-")))
    if getattr(args, "out", None) and args.command == "run":
        flags.append((f"output.out_dir={args.out}", "--out"))
    return load_config(getattr(args, "config", None), getattr(args, "overrides", []),
                       flags=flags)


def cmd_run(args: argparse.Namespace) -> int:
    """Run the VO on a dataset folder and print where the results are."""
    from flownorm_vo.run import run_sequence

    if (args.path is None) == (args.camera is None):
        raise ConfigError("run needs either a dataset path / video or --camera N")
    cfg = _load(args)
    summary = run_sequence(args.path, cfg, cfg.output.out_dir, progress=not args.no_progress,
                           extra_sinks=_viewer_sinks(args), calib=args.calib,
                           camera=args.camera)
    _print_summary(summary, cfg.output.out_dir)
    return 0


def _viewer_sinks(args: argparse.Namespace) -> list[Any]:
    """The rerun sink ``--rerun SPEC`` asks for (none without the flag)."""
    spec = getattr(args, "rerun", None)
    if not spec:
        return []
    from flownorm_vo.output.viewer import RerunSink, parse_viewer_spec

    mode, target = parse_viewer_spec(spec)
    return [RerunSink(mode, target)]


def _print_summary(summary: dict[str, Any], out_dir: str | Path) -> None:
    keys = ("status", "frames", "frames_tracked", "keyframes", "losses", "fps")
    parts = [
        f"{k}={summary[k]:.1f}" if isinstance(summary[k], float) else f"{k}={summary[k]}"
        for k in keys
        if k in summary
    ]
    print("  ".join(parts))
    metrics = summary.get("metrics") or {}
    if "ate_rmse" in metrics:
        print(f"ATE (Sim3) {metrics['ate_rmse']:.4f} = {metrics['ate_percent']:.2f} % of "
              f"{metrics['gt_length']:.2f} trajectory length; e_align {metrics['e_align']:.4f}")
    table = format_timing_table(summary)
    if table:
        print(table)
    for text in summary.get("warnings", []):
        print(f"flownorm-vo: warning: {text}", file=sys.stderr)
    print(f"results in {out_dir}")


# stage names of FrameResult.timings_ms, in the order a frame runs them
_STAGE_ORDER = ("pyramid", "features", "flow_wait", "init", "track", "mapping", "frame")


def format_timing_table(summary: dict[str, Any]) -> str:
    """Per-stage timing of a run as DSO prints it at the end: ms per frame of the run (the
    stage's share of the frame rate) and ms per call on the frames the stage ran on."""
    means = summary.get("timing_ms_per_frame") or {}
    counts = summary.get("timing_frames") or {}
    frames = summary.get("frames") or 0
    if not means or not frames:
        return ""
    stages = [k for k in _STAGE_ORDER if k in means] + sorted(set(means) - set(_STAGE_ORDER))
    lines = [f"{'stage':<10} {'ms/frame':>9} {'ms/call':>9} {'calls':>6}"]
    for k in stages:
        n = int(counts.get(k, frames))
        lines.append(f"{k:<10} {means[k] * n / frames:9.1f} {means[k]:9.1f} {n:6d}")
    return "\n".join(lines)


def cmd_config(args: argparse.Namespace) -> int:
    """Print the resolved configuration (YAML) or the generated key reference."""
    import yaml

    if args.reference:
        print(format_config_reference(), end="")
        return 0
    print(yaml.safe_dump(to_dict(_load(args)), sort_keys=False, allow_unicode=True), end="")
    return 0


def format_config_reference() -> str:
    """Markdown table of every configuration key (written to docs/configuration.md)."""
    lines = [
        "# Configuration reference",
        "",
        "Generated from the config dataclasses by `flownorm-vo config --reference`;",
        "do not edit by hand. Override any key with `--set key=value`.",
        "",
        "| key | type | default | meaning |",
        "|---|---|---|---|",
    ]
    for key, tp, default, help_text in config_reference(Config):
        lines.append(f"| `{key}` | {tp} | `{default}` | {help_text.replace('|', '/')} |")
    return "\n".join(lines) + "\n"


def cmd_synth(args: argparse.Namespace) -> int:
    """Render a synthetic sequence with ground truth in the TUM-MonoVO layout."""
    from flownorm_vo.synth import load_preset, render_sequence

    cfg = load_preset(args.preset)
    if args.write_depth:
        cfg.output.write_depth = True
    info = render_sequence(cfg, args.out, frames=args.frames, seed=args.seed)
    print(f"rendered {info.n_frames} frames ({info.width}x{info.height}) to {args.out}")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    """Validate a dataset folder and print every problem found at once."""
    from flownorm_vo.datasets import inspect_dataset

    report = inspect_dataset(args.path, calib=getattr(args, "calib", None))
    print(report.format())
    return 0 if report.ok else 2


def _read_estimate(path: str) -> Any:
    from flownorm_vo.trajectory import read_tum

    p = Path(path)
    if p.is_dir():
        p = p / "trajectory.txt"
    if not p.is_file():
        raise InputError(p, "trajectory file not found")
    return read_tum(p)


def ground_truth_warnings(est: Any, gt: Any, max_diff: float) -> list[str]:
    """Signs that ``gt`` belongs to another sequence: few estimated stamps find a GT row
    (the time ranges barely overlap), or the GT spans a very different duration."""
    from flownorm_vo.trajectory import associate

    out = []
    if len(est) == 0:
        return out
    ia, _ = associate(est.timestamps, gt.timestamps, max_diff)
    share = len(ia) / len(est)
    if share < 0.5:
        out.append(f"only {len(ia)} of {len(est)} estimated poses have a ground-truth time "
                   f"within {max_diff} s (estimate {est.timestamps[0]:.3f}..."
                   f"{est.timestamps[-1]:.3f} s, ground truth {gt.timestamps[0]:.3f}..."
                   f"{gt.timestamps[-1]:.3f} s): is it the ground truth of this sequence?")
    span_est = float(est.timestamps[-1] - est.timestamps[0])
    span_gt = float(gt.timestamps[-1] - gt.timestamps[0])
    if span_est > 0 and span_gt > 2.0 * span_est * 1.5 and share >= 0.5:
        out.append(f"covers {span_gt:.1f} s but the estimate only {span_est:.1f} s "
                   "(a partial run is fine; a different sequence is not)")
    return out


def evaluate_files(est_path: str, gt_path: str, cfg: Config) -> dict[str, Any]:
    """ATE, RPE and the TUM-MonoVO alignment error of one estimate against ground truth."""
    import numpy as np

    from flownorm_vo.evaluation.metrics import (
        alignment_error,
        ate,
        make_segment_gt,
        rpe,
        trajectory_length,
    )
    from flownorm_vo.trajectory import read_tum

    est = _read_estimate(est_path)
    gt = read_tum(gt_path)
    valid = gt.valid_mask()
    if not valid.any():
        raise InputError(gt_path, "ground truth has no valid (non-NaN) rows")
    warnings = ground_truth_warnings(est, gt, cfg.evaluation.max_time_diff)
    gt_valid = gt.subset(np.flatnonzero(valid))
    ev = cfg.evaluation
    out: dict[str, Any] = {"estimate": str(est_path), "ground_truth": str(gt_path)}
    out["frames_estimated"] = len(est)
    try:
        res = ate(est, gt_valid, align=ev.align, max_diff=ev.max_time_diff)
    except ValueError as exc:  # too few poses associate: the files do not belong together
        raise InputError(est_path, f"cannot be scored against {gt_path}: {exc}") from None
    for text in warnings:  # scored, but maybe against the wrong sequence
        print(f"flownorm-vo: warning: {gt_path}: {text}", file=sys.stderr)
    length = trajectory_length(gt_valid)
    out["ate_rmse"] = res.rmse
    out["ate_matched"] = res.n
    out["gt_length"] = length
    out["ate_percent_of_length"] = 100.0 * res.rmse / length if length > 0 else math.nan
    if len(est) > 1:
        r = rpe(est, gt_valid, delta=1, max_diff=ev.max_time_diff)
        out["rpe_trans_rmse"] = r.trans_rmse
        out["rpe_rot_rmse_deg"] = r.rot_rmse_deg
    sync = gt if not valid.all() else make_segment_gt(gt, fraction=ev.segment_fraction)
    al = alignment_error(est, sync)
    out["e_align"] = al.e_align
    out["e_rmse"] = al.e_rmse
    out["e_scale"] = al.e_s
    out["e_rot_deg"] = al.e_r_deg
    out["e_trans"] = al.e_t
    return out


def cmd_eval(args: argparse.Namespace) -> int:
    """Print (and optionally save) the metrics of one trajectory, and write its plots.

    Plots go to ``--plots DIR``, or into the run folder when given one; without matplotlib
    an explicit ``--plots`` is an error, the run-folder default only a warning.
    """
    cfg = _load(args)
    if args.gt is None:
        args.gt = _run_ground_truth(args.trajectory)
    metrics = evaluate_files(args.trajectory, args.gt, cfg)
    width = max(len(k) for k in metrics)
    for k, v in metrics.items():
        text = f"{v:.6g}" if isinstance(v, float) else str(v)
        print(f"{k:<{width}}  {text}")
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(metrics, indent=2, default=float))
    plots_dir = getattr(args, "plots", None)
    explicit = plots_dir is not None
    if not explicit and Path(args.trajectory).is_dir():
        plots_dir = args.trajectory
    if plots_dir is not None:
        _write_plots(args.trajectory, args.gt, Path(plots_dir), cfg, explicit)
    return 0


def _run_ground_truth(trajectory: str) -> str:
    """The ground truth a run folder stored (``groundtruth.txt``), for ``eval RUN``."""
    from flownorm_vo.run import GROUND_TRUTH_FILE

    p = Path(trajectory)
    run = p if p.is_dir() else p.parent
    gt = run / GROUND_TRUTH_FILE
    if not gt.is_file():
        raise InputError(run, f"no --gt given and no {GROUND_TRUTH_FILE} here (the run's "
                         "dataset has no ground truth, or the run predates it)")
    return str(gt)


def _write_plots(est_path: str, gt_path: str, out_dir: Path, cfg: Config,
                 explicit: bool) -> None:
    import numpy as np

    from flownorm_vo.errors import FlownormError
    from flownorm_vo.evaluation.plots import require_pyplot, write_eval_plots
    from flownorm_vo.trajectory import read_tum

    try:
        require_pyplot()
    except FlownormError as exc:
        if explicit:
            raise
        print(f"flownorm-vo: warning: no plots: {exc}", file=sys.stderr)
        return
    est = _read_estimate(est_path)
    gt = read_tum(gt_path)
    gt = gt.subset(np.flatnonzero(gt.valid_mask()))
    ev = cfg.evaluation
    title = Path(est_path).name
    try:
        paths = write_eval_plots(est, gt, out_dir, align=ev.align,
                                 max_diff=ev.max_time_diff, title=title)
    except ValueError as exc:
        raise InputError(est_path, f"cannot be plotted against {gt_path}: {exc}") from None
    print("plots: " + ", ".join(str(p) for p in paths))


def cmd_demo(args: argparse.Namespace) -> int:
    """Render the demo sequence, read it back through the dataset reader and score it."""
    from flownorm_vo.demo import run_demo

    cfg = _load(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = run_demo(out, cfg, preset=args.preset, frames=args.frames, seed=args.seed,
                       extra_sinks=_viewer_sinks(args))
    for k, v in summary.items():
        text = f"{v:.6g}" if isinstance(v, float) else str(v)
        print(f"{k}: {text}")
    run_summary = Path(summary["results"]) / "summary.json"
    if run_summary.is_file():
        table = format_timing_table(json.loads(run_summary.read_text()))
        if table:
            print(table)
    sys.stdout.flush()
    return 0


def cmd_experiment(args: argparse.Namespace) -> int:
    """Run an experiment spec; its ``experiment:`` key says which kind."""
    from flownorm_vo.experiments import spec_kind

    if spec_kind(args.spec) == "pairs":
        from flownorm_vo.experiments.pairs.runner import run_pair_benchmark

        result = run_pair_benchmark(args.spec, args.out, args.overrides)
        for name, path in sorted(result.get("paths", {}).items()):
            print(f"{name}: {path}")
        return 0
    from flownorm_vo.experiments import run_experiment

    store = run_experiment(args.spec, args.out, args.overrides, scheduler=args.scheduler,
                           workers=args.workers)
    print(f"results in {store}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    """Write the tables and plots of an experiment's results."""
    from flownorm_vo.experiments import make_report

    for path in make_report(args.results, args.out):
        print(path)
    return 0


def _read_grey(path: str) -> Any:
    import cv2
    import numpy as np

    if not Path(path).is_file():
        raise InputError(path, "image not found")
    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(path, "unreadable image")
    if img.ndim == 3:
        img = cv2.cvtColor(img[:, :, :3], cv2.COLOR_BGR2GRAY)
    if img.dtype == np.uint16:
        img = img / 257.0
    return img.astype(np.float32)


def cmd_flow(args: argparse.Namespace) -> int:
    """Flow from A to B at A's full resolution, as .flo (and a colour PNG)."""
    from flownorm_vo.flow.base import resize_flow
    from flownorm_vo.flow.flo import write_flo

    a, b = _read_grey(args.image_a), _read_grey(args.image_b)
    if a.shape != b.shape:
        raise InputError(args.image_b, f"size {b.shape[1]}x{b.shape[0]} differs from image A "
                         f"({a.shape[1]}x{a.shape[0]})")
    if args.source == "dis":
        from flownorm_vo.flow.dis import DisFlowSource

        source: Any = DisFlowSource()
    else:
        from flownorm_vo.flow import network_source

        source = network_source.NetworkFlowSource(
            weights=args.weights or network_source.DEFAULT_WEIGHTS)
    field = source.predict(a, b)
    flow = resize_flow(field.flow, a.shape[1], a.shape[0])
    write_flo(args.out, flow)
    print(f"flow {args.source}: {a.shape[1]}x{a.shape[0]} -> {args.out} "
          f"(sigma {field.sigma:.2f} px at {field.width}x{field.height})")
    if args.png:
        from flownorm_vo.output.flowviz import write_flow_png

        write_flow_png(args.png, flow)
        print(f"colour-coded flow -> {args.png}")
    return 0


def cmd_train_flow(args: argparse.Namespace) -> int:
    """Train the flow network (resumes from the run folder's last checkpoint)."""
    from flownorm_vo.flow.train import main as train_main

    return train_main(args.config, args.overrides)
