"""The training jobs of ``mbrig bench depth``: every model x training seed, on the same data and split,
run one after another or side by side in worker processes, each scored along the way on the
validation split (its learning curve).

A job is one (training seed, model). Its run folder is ``OUT/runs/s{seed}/{model}`` and its curve
``OUT/runs/s{seed}/{model}/curve.json`` (points with their per-scene rows), written after each
point, so an interrupted set goes on with ``--resume`` and finished jobs are not trained again.
The jobs are ordered seed by seed (multi, single(small), single(wide) of the first seed, then the
next seed's), the supervised oracle last and for the first seed only: whatever is cut short, the
finished seeds are complete sets.

Side by side: ``jobs`` worker processes (spawned), each with ``threads`` torch threads. On a 2-core
machine two 1-thread runs side by side trained 1.13x more images per second than one 2-thread run
(measured with ``mbrig bench train``: 3.13 + 3.08 against 5.51 images/s for multi at 128x256,
batch 4, on a 2-core AMD EPYC with AVX-512), so on the CPU the default is one job per core with 1
thread each (:func:`default_parallel`). The thread count changes the float rounding, so each run
records its own (train_config.json) and a run repeats bit for bit only with the same count.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait
from dataclasses import dataclass
from multiprocessing import active_children, get_context
from pathlib import Path
from typing import Any, TypeVar

import torch

from mbrig.fileio import atomic_write_json
from mbrig.formats.run import RunFolder
from mbrig.tools.depth_curves import (
    EXTENSION_NOTE,
    CurveRun,
    CurveScoring,
    extend_run,
    load_points,
    run_epochs,
    train_with_curve,
)
from mbrig.tools.depth_experiment import SUPERVISED, ModelSpec, TrainBudget, TrainedRun, _train_config
from mbrig.train.evaluate import select_scenes
from mbrig.train.metrics import parse_ranges

__all__ = ["Job", "JobSetup", "CURVE_FILE", "job_list", "job_dir", "default_parallel", "run_jobs", "in_workers", "JobsStopped", "load_curves", "finished_run"]

log = logging.getLogger(__name__)

CURVE_FILE = "curve.json"


@dataclass(frozen=True)
class Job:
    """One model trained with one training seed."""

    seed: int
    spec: ModelSpec

    @property
    def name(self) -> str:
        """``s0/multi``: the run's folder under OUT/runs."""
        return f"s{self.seed}/{self.spec.name}"

    @property
    def title(self) -> str:
        """``multi seed 0``: the curve's and the output's label."""
        return f"{self.spec.title} seed {self.seed}"


def job_list(models: Sequence[ModelSpec], seeds: Sequence[int]) -> list[Job]:
    """Seed by seed, the compared models in their order; the supervised oracle once (first seed), last."""
    compared = [m for m in models if m != SUPERVISED]
    jobs = [Job(int(s), m) for s in seeds for m in compared]
    if SUPERVISED in models:
        jobs.append(Job(int(seeds[0]), SUPERVISED))
    return jobs


def job_dir(out: Path, job: Job) -> Path:
    return Path(out) / "runs" / f"s{job.seed}" / job.spec.name


def default_parallel(n_jobs: int, device: str, cpu_count: int | None = None) -> tuple[int, int]:
    """(worker processes, torch threads each) when neither is given: on CUDA one job at a time;
    on the CPU one job per core, 1 thread each (the measured faster way on 2 cores, module doc)."""
    if device.startswith("cuda"):
        return 1, 0
    cores = max(1, int(cpu_count or os.cpu_count() or 1))
    jobs = max(1, min(int(n_jobs), cores))
    return jobs, max(1, cores // jobs)


@dataclass(frozen=True)
class JobSetup:
    """What every job of a benchmark shares (picklable): the budget, the rendered set ``data``,
    the trainer's split file ``train_split``, the three-way split ``eval_split`` whose val split
    scores the curves, the benchmark folder ``out``, the depth ranges (a preset name or ranges
    text, :func:`mbrig.train.metrics.parse_ranges`) and the scoring device."""

    budget: TrainBudget
    data: Path
    train_split: Path
    eval_split: Path
    out: Path
    ranges: str
    device: str


@dataclass(frozen=True)
class _JobInputs:
    """What a worker needs to train and score one job (picklable)."""

    job: Job
    setup: JobSetup
    progress: bool


def _curve_path(out: Path, job: Job) -> Path:
    return job_dir(out, job) / CURVE_FILE


def _run_job(inputs: _JobInputs) -> dict[str, Any]:
    """Train one job to its budget (or on from its checkpoint), scoring it on the validation split
    at the curve points; returns the TrainedRun's fields and the notes (worker process entry)."""

    job, setup = inputs.job, inputs.setup
    budget = setup.budget
    if budget.threads:
        torch.set_num_threads(budget.threads)  # also for the scoring between segments

    def say(text: str) -> None:
        print(f"[{job.name}] {text.strip()}", flush=True)

    cfg = _train_config(job.spec, _seeded(budget, job.seed), [setup.data])
    run_dir = job_dir(setup.out, job)
    notes = []
    have = run_epochs(run_dir)
    if have is not None and extend_run(run_dir, budget.epochs):
        notes.append(f"{job.title}: {EXTENSION_NOTE} ({have[0]} -> {budget.epochs} epochs, schedule total {have[2]} steps)")
        say(notes[-1])
    curve_path = _curve_path(setup.out, job)
    saved = load_points(curve_path)
    points = saved.get("curves", {}).get(job.title, [])
    scenes = select_scenes([setup.data], "val", setup.eval_split)
    say(f"training {job.title} (baseline ratio {cfg.model.baseline_ratio:.3f}, {budget.threads or 'default'} "
        f"thread(s)) into {run_dir}" + (f", on from step {have[1]}" if have else ""))

    def save() -> None:
        atomic_write_json(curve_path, {"curves": {job.title: points}, "seed": job.seed, "model": job.spec.name})

    run = train_with_curve(CurveRun(job.spec, cfg, (setup.data,), setup.train_split, run_dir),
                           CurveScoring(scenes, parse_ranges(setup.ranges), setup.device, split_name="val"),
                           points, save, say=say, progress=inputs.progress)
    say(run.line())
    return {"run": run, "notes": notes}


def _seeded(budget: TrainBudget, seed: int) -> TrainBudget:
    return dataclasses.replace(budget, seed=int(seed))


def run_jobs(jobs: Sequence[Job], setup: JobSetup, *, workers: int, progress: bool) -> tuple[list[TrainedRun], list[str]]:
    """Train ``jobs`` (``workers`` at a time; 1: in this process) as ``setup`` says. Returns the
    runs in job order and the notes. An interrupted job raises KeyboardInterrupt after its
    checkpoint."""
    inputs = [_JobInputs(j, setup, progress and workers == 1) for j in jobs]
    if workers <= 1:
        results = [_run_job(i) for i in inputs]
    else:
        results = _in_workers(inputs, workers)
    runs = [r["run"] for r in results]
    notes = [n for r in results for n in r["notes"]]
    return runs, notes


def _in_workers(inputs: Sequence[_JobInputs], workers: int) -> list[dict[str, Any]]:
    """The jobs in ``workers`` spawned processes, longest-queued first in the given order."""
    t0 = time.perf_counter()
    results = in_workers(_run_job, inputs, workers, [f"[{i.job.name}]" for i in inputs])
    log.info("%d jobs in %d workers: %.0f s", len(inputs), workers, time.perf_counter() - t0)
    return results


_T = TypeVar("_T")
_R = TypeVar("_R")
_WORKER: dict[str, Any] = {"busy": False, "stop": None}  # in a worker process: a call running; the pool's stop event


class JobsStopped(RuntimeError):
    """A queued job that did not start because another one failed or the run was interrupted."""


def _worker_init(stop: Any) -> None:
    """A worker ignores SIGINT between calls (so a Ctrl-C or :func:`in_workers`' stop leaves an idle
    worker be) and raises KeyboardInterrupt on it during one; a training loop's own handler
    (mbrig.train.trainer) takes over while it trains: it stops after the step, with a checkpoint."""
    _WORKER["stop"] = stop
    signal.signal(signal.SIGINT, _on_sigint)


def _on_sigint(signum: int, frame: Any) -> None:
    if _WORKER["busy"]:
        raise KeyboardInterrupt


def _busy_call(fn: Callable[[_T], _R], arg: _T) -> _R:
    if _WORKER["stop"] is not None and _WORKER["stop"].is_set():
        raise JobsStopped("not started: another job failed or the run was interrupted")
    _WORKER["busy"] = True
    try:
        return fn(arg)
    except BaseException:
        if _WORKER["stop"] is not None:  # before the error reaches the parent, so no queued call starts here
            _WORKER["stop"].set()
        raise
    finally:
        _WORKER["busy"] = False


def in_workers(fn: Callable[[_T], _R], inputs: Sequence[_T], workers: int, names: Sequence[str]) -> list[_R]:
    """``fn`` on each of ``inputs`` in ``workers`` spawned processes, in the given order; the
    results in that order. When one call raises, the error is said at once (``names[i]`` and the
    error, one line on stderr), no queued call starts (:class:`JobsStopped`), the running ones get
    SIGINT (a training job stops after its step, with its checkpoint, and raises KeyboardInterrupt),
    and the first error is raised once they have stopped: an error in one job never waits for the
    others to finish, and nothing they did since their last checkpoint is lost. A Ctrl-C (which the
    workers get too) starts no queued call either. Nor does a SIGTERM to this process alone (`kill
    PID`, a scheduler; a background job of a script, which ignores SIGINT, is stopped so): the
    running workers get SIGINT and stop after their step, and KeyboardInterrupt is raised once they
    have. Before, this process died and its workers trained on, unseen, to their jobs' end."""
    ctx = get_context("spawn")
    stop = ctx.Event()
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init, initargs=(stop,)) as pool:
        futures = [pool.submit(_busy_call, fn, i) for i in inputs]
        try:
            with _sigterm_stops_the_workers():
                done, _ = wait(futures, return_when=FIRST_EXCEPTION)
        except BaseException:
            _stop_queued(stop, futures)
            raise
        failed = [(names[k], f.exception()) for k, f in enumerate(futures) if f in done and f.exception() is not None]
        if not failed:
            return [f.result() for f in futures]
        name, exc = failed[0]
        print(f"{name} failed: {type(exc).__name__}: {exc}; stopping the other jobs after their step "
              "(continue with --resume once it is mended)", file=sys.stderr, flush=True)
        _stop_queued(stop, futures)
        _interrupt_workers()
        raise exc  # leaving the block waits for the stopped workers


def _interrupt_workers() -> None:
    """SIGINT to every worker process: a training job stops after its step, with its checkpoint."""
    for child in active_children():
        try:
            os.kill(child.pid, signal.SIGINT)  # type: ignore[arg-type]
        except (ProcessLookupError, TypeError):
            pass


@contextlib.contextmanager
def _sigterm_stops_the_workers() -> Iterator[None]:
    """While waiting on the workers: a SIGTERM interrupts them (SIGINT, which a Ctrl-C sends them
    itself) and raises KeyboardInterrupt here. Only the main thread can set a handler: elsewhere
    SIGTERM keeps its own."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def on_term(signum: int, frame: Any) -> None:
        _interrupt_workers()
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, on_term)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _stop_queued(stop: Any, futures: Sequence[Any]) -> None:
    stop.set()  # a call already handed to a worker sees it and does not start
    for f in futures:
        f.cancel()  # the ones still pending


def load_curves(out: Path, jobs: Sequence[Job]) -> dict[str, list[dict[str, Any]]]:
    """{job title: points} of every job's curve file that exists (finished or not)."""
    curves: dict[str, list[dict[str, Any]]] = {}
    for job in jobs:
        path = _curve_path(out, job)
        if path.is_file():
            try:
                data = json.loads(path.read_text(encoding="utf-8"))
            except (OSError, ValueError):
                continue
            pts = data.get("curves", {}).get(job.title)
            if isinstance(pts, list):
                curves[job.title] = sorted(pts, key=lambda p: p["step"])
    return curves


def finished_run(out: Path, job: Job) -> TrainedRun | None:
    """The job's run as its summary.json records it when it finished (model.pt written), else None."""
    run = RunFolder(job_dir(out, job))
    if not run.finished():
        return None
    data = run.summary()
    return TrainedRun(job.spec, run.path, "finished", int(data.get("steps", 0)), int(data.get("images_seen", 0)),
                      float(data.get("seconds", 0.0)), float(data.get("images_per_s", 0.0)), data.get("last_loss"),
                      data.get("seconds_total"))
