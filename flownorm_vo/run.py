"""Run the VO on a dataset folder: the frame loop, its sinks, and the final scoring.

Used by ``flownorm-vo run`` and ``flownorm-vo demo``. Every run writes into its output
folder the resolved ``config.yaml`` first (and ``groundtruth.txt``, the dataset's ground
truth at the run's frames, when it has one), then ``trajectory.txt`` frame by frame, and
at the end ``keyframes.txt``, ``points.ply`` and ``summary.json`` (with the metrics
against ground truth when the dataset has it). An interrupted or failed run closes its
sinks with that status, so what was computed stays on disk.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import math
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from flownorm_vo.config import Config, dump_config
from flownorm_vo.degrade import LoadShedder
from flownorm_vo.degrade import apply as apply_shed
from flownorm_vo.errors import ConfigError, FlownormError, InputError
from flownorm_vo.interrupt import (
    caused_by_interrupt,
    checkpoint,
    deferred_interrupts,
    sigint_test_point,
)
from flownorm_vo.pacing import PacedFrames

if TYPE_CHECKING:
    from flownorm_vo.flow.oracle import SequenceOracleFlow

log = logging.getLogger(__name__)

GROUND_TRUTH_FILE = "groundtruth.txt"  # the dataset's GT at the run's frames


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


class Playback:
    """The frame loop: feeds ``frames`` to the system at ``system.playback_speed``
    (:mod:`flownorm_vo.pacing`), with the degradation policy of :mod:`flownorm_vo.degrade`
    when paced. Any iterable of :class:`~flownorm_vo.datasets.base.FrameRecord` works: a
    dataset, or a live camera (a source with ``live = True``), which then runs through the
    same pacing, newest-frame hand-over, latency accounting and degradation.
    """

    def __init__(self, system: Any, cfg: Any, frames: Any,
                 oracle: SequenceOracleFlow | None = None) -> None:
        self.system = system
        self.cfg = cfg
        self.oracle = oracle
        self.paced = PacedFrames(frames, cfg.playback_speed)
        self.shedder = (LoadShedder.from_order(cfg.degrade_order, cfg.degrade_budget_ms,
                                               cfg.degrade_recover, cfg.degrade_backoff)
                        if self.paced.paced and cfg.degrade_order else None)
        self.done = 0  # frames processed or dropped so far (the next one's position)
        self.visuals = system.visuals  # what the run wants when nothing is shed

    def run(self) -> None:
        """Process every frame the pacing hands over (after the warm-up, when paced);
        exceptions propagate."""
        system, shedder, paced = self.system, self.shedder, self.paced
        if paced.paced and self.cfg.warm_up_frames > 0 and self.oracle is None:
            paced.source = self._warm_up(paced.source, self.cfg.warm_up_frames, paced.live)
        ahead = None  # as fast as possible with a flow method: the next frame read ahead
        if not paced.paced and self.oracle is None and system.requests.wants_flow:
            ahead = paced.source = _Lookahead(paced.source)
        for item in paced:
            checkpoint()
            sigint_test_point("frame")
            rec = item.frame
            self.done += item.dropped_before
            if shedder is not None:
                apply_shed(system, shedder.shed, self.cfg.degrade_ba_iterations, self.visuals)
            flow = None
            host = system.flow_host_index
            if self.oracle is not None and host is not None:
                flow = self.oracle.flow(host, rec.index)
            system.process(rec.index, rec.timestamp, rec.image, rec.exposure_ms, flow=flow,
                           upcoming=ahead.peek() if ahead is not None else None)
            latency_ms = paced.posed(item)
            if shedder is not None:
                if self.cfg.degrade_budget_ms <= 0 and math.isfinite(paced.period_ms):
                    shedder.budget_ms = paced.period_ms  # one frame period
                if system.initialized:  # tracked frames move the level
                    shedder.update(latency_ms)
            self.done += 1

    def _warm_up(self, frames: Any, n: int, live: bool) -> Any:
        """Run a throw-away system over the first ``n`` frames before the clock starts, so
        the first paced frames do not pay for loading the compiled kernels (0.6 s on the
        first pyramid, 0.1-0.5 s on the first track and initialisation). A recorded
        source is then played from its first frame; a live one goes on from where it is.
        """
        from flownorm_vo.system import System

        s = self.system
        it = iter(frames)
        head = list(itertools.islice(it, n))
        cfg = dataclasses.replace(s.cfg, system=dataclasses.replace(s.cfg.system,
                                                                    mode="deterministic"))
        t0 = time.perf_counter()
        spare = System(cfg, s.K, s.width, s.height, flow_source=s.flow_source)
        try:
            for rec in head:
                spare.process(rec.index, rec.timestamp, rec.image, rec.exposure_ms)
        finally:
            spare.finish()
        log.info("warm-up on %d frames: %.1f s", len(head), time.perf_counter() - t0)
        return _LiveRest(it) if live else itertools.chain(head, it)

    def close(self) -> None:
        """Stop the pacing's producer thread."""
        self.paced.close()

    def report(self) -> dict[str, Any]:
        """summary.json entries: ``frames_dropped``, ``latency_ms`` (p50/p95/max, release to
        pose), ``playback`` (speed, live, frames taken), ``degradation`` when paced."""
        stats = self.paced.stats()
        out: dict[str, Any] = {
            "frames_dropped": stats["frames_dropped"],
            "latency_ms": stats["latency_ms"],
            "playback": {k: stats[k] for k in ("playback_speed", "live", "frames_taken")},
        }
        if self.shedder is not None:
            out["degradation"] = self.shedder.report()
        return out


class _Lookahead:
    """Frames with the next one read ahead (:meth:`peek`), for the flow lookahead of
    :mod:`flownorm_vo.flow.requests`. An error reading the next frame is raised when its
    turn comes, so the frame before it is still processed and written."""

    _EMPTY = object()

    def __init__(self, frames: Any) -> None:
        self._it = iter(frames)
        self._next: Any = self._EMPTY
        self._error: Exception | None = None

    def peek(self) -> Any:
        """The next frame, read now if not yet (None at the end or if it cannot be read)."""
        if self._next is self._EMPTY and self._error is None:
            try:
                self._next = next(self._it, None)
            except Exception as exc:  # raised in its turn by __iter__
                self._error = exc
        return None if self._next is self._EMPTY else self._next

    def __iter__(self) -> Any:
        while True:
            frame = self.peek()
            if self._error is not None:
                raise self._error
            if frame is None:
                return
            self._next = self._EMPTY
            yield frame


class _LiveRest:
    """The rest of a live source after the warm-up, still marked live."""

    live = True

    def __init__(self, it: Any) -> None:
        self._it = it

    def __iter__(self) -> Any:
        return self._it


def run_sequence(
    path: str | Path | None,
    cfg: Config,
    out_dir: str | Path,
    progress: bool = True,
    extra_sinks: list[Any] | None = None,
    calib: str | Path | None = None,
    camera: int | None = None,
    capture: Any = None,
) -> dict[str, Any]:
    """Run the configured VO over a dataset, a video (``calib``) or a live camera (``camera``
    with ``calib``; ``capture`` replaces the OpenCV device, for tests); returns the summary."""
    from flownorm_vo.backend.mapper import scale_drift_summary
    from flownorm_vo.backend.warmup import start_backend_warmup
    from flownorm_vo.datasets import DatasetOptions, open_dataset
    from flownorm_vo.output.base import SinkGroup
    from flownorm_vo.output.files import RunFolderSink
    from flownorm_vo.output.health import scale_warning
    from flownorm_vo.output.progress import ProgressSink
    from flownorm_vo.system import System

    start_backend_warmup(cfg)  # cold numba cache: the BA kernels compile on the other core
    out = Path(out_dir)
    d = cfg.dataset
    options = DatasetOptions(start=d.start, end=d.end, skip=d.skip, max_frames=d.max_frames,
                             photometric=d.photometric, prefetch=d.prefetch)
    if camera is not None:
        from flownorm_vo.datasets.video import open_camera

        ds: Any = open_camera(camera, calib, options, capture)
        path = f"camera {camera}"
    else:
        if path is None:
            raise ConfigError("run needs a dataset path, a video or --camera N")
        ds = open_dataset(path, options, calib=calib)
    n_total = len(ds) if hasattr(ds, "__len__") else None  # a live camera has no length
    oracle = None
    flow_source = None
    if cfg.method != "dso" or cfg.initializer.method == "flow":
        if cfg.flow.source == "oracle":
            gt = ds.ground_truth
            if gt is None:
                raise ConfigError("flow.source=oracle needs a dataset with ground truth")
            oracle = _make_oracle(Path(str(path)), ds, cfg)
        elif cfg.flow.source == "none":
            if cfg.method != "dso":
                raise ConfigError(f"method {cfg.method} needs a flow source (flow.source=none)")
        else:
            flow_source = make_flow_source(cfg)
    # the output folder is made only once the dataset and the flow source are known good
    out.mkdir(parents=True, exist_ok=True)
    dump_config(cfg, out / "config.yaml")
    if ds.ground_truth is not None:  # so that `eval RUN` needs no --gt
        from flownorm_vo.trajectory import write_tum

        write_tum(out / GROUND_TRUTH_FILE, ds.ground_truth)
    files = RunFolderSink(out, save_points=cfg.output.save_points,
                          rmse_warn_ratio=cfg.output.rmse_warn_ratio)
    sinks = [files, ProgressSink(total=n_total, enabled=progress), *(extra_sinks or [])]
    group = SinkGroup(sinks)
    system = System(cfg, ds.K, ds.width, ds.height, flow_source=flow_source, sinks=group,
                    external_flow=oracle is not None)
    system.visuals = any(type(sk).__name__ == "RerunSink" for sk in sinks)
    system.mapper.photometric_linear = ds.photometric_mode != "none"
    group.on_start({
        "dataset": str(path), "layout": ds.layout, "frames_total": n_total,
        "width": ds.width, "height": ds.height, "K": np.asarray(ds.K).tolist(),
        "method": cfg.method, "flow_source": cfg.flow.source,
        "ground_truth": ds.ground_truth,
    })
    status, error = "finished", None
    playback = Playback(system, cfg.system, ds, oracle)
    try:
        with deferred_interrupts():
            playback.run()
    except KeyboardInterrupt:
        status, error = "interrupted", "interrupted by the user"
        raise
    except FlownormError as exc:
        status, error = "failed", str(exc)
        raise
    except Exception as exc:
        if caused_by_interrupt(exc):
            status, error = "interrupted", "interrupted by the user"
            raise KeyboardInterrupt from None
        status, error = "failed", f"{type(exc).__name__}: {exc}"
        raise
    finally:
        playback.close()
        done = playback.done
        if status != "finished" and done < len(ds.indices):
            # where the run stopped: full-sequence index of the frame being loaded/processed
            files.summary["stopped_at_frame"] = int(ds.indices[done])
        files.summary.update(playback.report())
        counters = system.finish(status, error)
        counters["scale_drift"] = scale_drift_summary(system.mapper.depth_ratios)
        if hasattr(ds, "close"):
            ds.close()
    summary = json.loads((out / "summary.json").read_text())
    summary.update(counters)
    drift_warning = scale_warning(counters["scale_drift"], cfg.output.scale_warn_ratio)
    if drift_warning:
        summary["warnings"] = [*summary.get("warnings", []), drift_warning]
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
