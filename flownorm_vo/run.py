"""Run the VO on a dataset folder: the frame loop, its sinks, and the final scoring.

Used by ``flownorm-vo run`` and ``flownorm-vo demo``. Every run writes into its output
folder the resolved ``config.yaml`` first, then ``trajectory.txt`` frame by frame, and
at the end ``keyframes.txt``, ``points.ply`` and ``summary.json`` (with the metrics
against ground truth when the dataset has it). An interrupted or failed run closes its
sinks with that status, so what was computed stays on disk.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from flownorm_vo.config import Config, dump_config
from flownorm_vo.errors import ConfigError, FlownormError, InputError

if TYPE_CHECKING:
    from flownorm_vo.flow.oracle import SequenceOracleFlow

log = logging.getLogger(__name__)


def make_flow_source(cfg: Config) -> Any:
    """The flow source the config names (None for ``none`` or ``oracle``: see run loop)."""
    fc = cfg.flow
    if fc.source == "dis":
        from flownorm_vo.flow.dis import DisFlowSource

        return DisFlowSource(preset=fc.dis_preset, working_size=(fc.dis_width, fc.dis_height),
                             sigma=fc.sigma, shift_search=fc.shift_search)
    if fc.source == "network":
        from flownorm_vo.flow import network_source

        # looked up now (not at import) so a `flow.weights` key or a patched default applies
        weights = fc.weights or network_source.DEFAULT_WEIGHTS
        return network_source.NetworkFlowSource(weights=weights, sigma=fc.sigma,
                                                shift_search=fc.shift_search)
    return None


def run_sequence(
    path: str | Path,
    cfg: Config,
    out_dir: str | Path,
    progress: bool = True,
    extra_sinks: list[Any] | None = None,
) -> dict[str, Any]:
    """Run the configured VO over a dataset; returns the final summary dict."""
    from flownorm_vo.datasets import DatasetOptions, open_dataset
    from flownorm_vo.output.base import SinkGroup
    from flownorm_vo.output.files import RunFolderSink
    from flownorm_vo.output.progress import ProgressSink
    from flownorm_vo.system import System

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    dump_config(cfg, out / "config.yaml")
    d = cfg.dataset
    ds = open_dataset(path, DatasetOptions(start=d.start, end=d.end, skip=d.skip,
                                           max_frames=d.max_frames, photometric=d.photometric,
                                           prefetch=d.prefetch))
    oracle = None
    flow_source = None
    if cfg.method != "dso" or cfg.initializer.method == "flow":
        if cfg.flow.source == "oracle":
            gt = ds.ground_truth
            if gt is None:
                raise ConfigError("flow.source=oracle needs a dataset with ground truth")
            oracle = _make_oracle(Path(path), ds, cfg)
        elif cfg.flow.source == "none":
            if cfg.method != "dso":
                raise ConfigError(f"method {cfg.method} needs a flow source (flow.source=none)")
        else:
            flow_source = make_flow_source(cfg)
    files = RunFolderSink(out, save_points=cfg.output.save_points)
    sinks = [files, ProgressSink(total=len(ds), enabled=progress), *(extra_sinks or [])]
    group = SinkGroup(sinks)
    system = System(cfg, ds.K, ds.width, ds.height, flow_source=flow_source, sinks=group,
                    external_flow=oracle is not None)
    system.visuals = any(type(sk).__name__ == "RerunSink" for sk in sinks)
    group.on_start({
        "dataset": str(path), "layout": ds.layout, "frames_total": len(ds),
        "width": ds.width, "height": ds.height, "K": np.asarray(ds.K).tolist(),
        "method": cfg.method, "flow_source": cfg.flow.source,
        "ground_truth": ds.ground_truth,
    })
    status, error = "finished", None
    done = 0  # selected frames fully processed; ds.indices[done] is the one in hand
    try:
        for rec in ds:
            flow = None
            host = system.flow_host_index
            if oracle is not None and host is not None:
                flow = oracle.flow(host, rec.index)
            system.process(rec.index, rec.timestamp, rec.image, rec.exposure_ms, flow=flow)
            done += 1
    except KeyboardInterrupt:
        status, error = "interrupted", "interrupted by the user"
        raise
    except FlownormError as exc:
        status, error = "failed", str(exc)
        raise
    except Exception as exc:
        status, error = "failed", f"{type(exc).__name__}: {exc}"
        raise
    finally:
        if status != "finished" and done < len(ds):
            # where the run stopped: full-sequence index of the frame being loaded/processed
            files.summary["stopped_at_frame"] = int(ds.indices[done])
        counters = system.finish(status, error)
        if hasattr(ds, "close"):
            ds.close()
    summary = json.loads((out / "summary.json").read_text())
    summary.update(counters)
    if ds.ground_truth is not None and (out / "trajectory.txt").stat().st_size > 0:
        summary["metrics"] = _score(out, ds, cfg)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=_plain))
    return summary


def _make_oracle(root: Path, ds: Any, cfg: Config) -> SequenceOracleFlow:
    from flownorm_vo.flow.oracle import SequenceOracleFlow
    from flownorm_vo.trajectory import read_tum

    gt_file = root / "groundtruth.txt"
    if not gt_file.is_file():
        raise InputError(gt_file, "flow.source=oracle needs the renderer's groundtruth.txt")
    traj = read_tum(gt_file)
    return SequenceOracleFlow(root, np.asarray(ds.K, np.float64), traj.T_world_cam,
                              cfg.flow.oracle_sigma)


def _score(out: Path, ds: Any, cfg: Config) -> dict[str, Any]:
    from flownorm_vo.evaluation.metrics import score_trajectory
    from flownorm_vo.trajectory import read_tum

    return score_trajectory(read_tum(out / "trajectory.txt"), ds.ground_truth, cfg.evaluation)


def _plain(v: Any) -> Any:
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return str(v)
