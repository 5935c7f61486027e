"""The main job end to end on the virtual rig: what ``mbrig demo`` runs.

One call, :func:`run_demo`, runs the lab workflow with the same code a lab uses:

1. board: write the ChArUco board spec (and a picture of the board) into the session;
2. capture: start the simulated Zaber stage on a pseudo-terminal in this process, open it with
   the real pyserial driver, put the virtual camera on it, and capture an intrinsics set (board
   moved by the randomiser), a stage set (board fixed, many stage positions) and N small-object
   scenes at 0, 2 and 10 mm through the capture session code; then check the session;
3. calibrate intrinsics (report.png) and 4. the stage axis and true baselines;
5. rectify the scenes and 6. check the rectification (dy, epipolar picture);
7. train the multi-baseline model and the single-baseline baselines briefly, same budget;
8. evaluate them per depth range (the paper's Table I) with the qualitative figure;
then write ``report.md`` (see :mod:`mbrig.tools.demo_report`).

A step that fails is reported with its one-line message and the steps that need it are
skipped; a step whose code is missing from the tree is reported as not available. Nothing is
faked: every figure in the report comes from the files the steps wrote.
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mbrig.calibrate.pipeline import run_check, run_intrinsics, run_rectify, run_stage
from mbrig.capture.camera import CameraSettings
from mbrig.capture.engine import CaptureRun
from mbrig.capture.pipeline import INTRINSICS_POSITIONS_MM, capture_intrinsics, capture_scenes, capture_stage
from mbrig.capture.plan import CapturePlan, parse_positions
from mbrig.errors import MbrigError, UsageError
from mbrig.fileio import atomic_write_image, atomic_write_json
from mbrig.formats.board import DEFAULT_BOARD, save_board_spec
from mbrig.formats.rigfile import RIG_FILE
from mbrig.formats.run import SPLIT_FILE
from mbrig.formats.session import SessionFolder
from mbrig.sim.virtual_rig import SimRigConfig, open_sim_rig
from mbrig.tools.demo_report import write_report
from mbrig.tools.depth_experiment import (
    MODELS_ALL,
    ModelSpec,
    TrainBudget,
    TrainedRun,
    evaluate_test_split,
    full_range_comparison,
    prior_comparison,
    train_models,
    write_split_file,
)
from mbrig.train.data import discover_scenes
from mbrig.train.evaluate import EvalConfig
from mbrig.train.metrics import parse_ranges

__all__ = ["DemoConfig", "StepRecord", "DemoResult", "run_demo", "prepare_out", "eval_line", "STEPS", "MARKER"]

log = logging.getLogger(__name__)

Say = Callable[[str], None]

#: The file that marks a folder as written by `mbrig demo` (so a rerun may replace it).
MARKER = "demo.json"

#: (name, title, steps it needs)
STEPS: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    ("board", "Board spec", ()),
    ("capture", "Capture on the virtual rig", ("board",)),
    ("intrinsics", "Camera calibration", ("capture",)),
    ("stage", "Stage axis and true baselines", ("intrinsics",)),
    ("rectify", "Rectification", ("stage",)),
    ("check", "Rectification check", ("rectify",)),
    ("train", "Training", ("rectify",)),
    ("eval", "Evaluation", ("train",)),
)


@dataclass(frozen=True)
class DemoConfig:
    """Sizes of the demo. :meth:`preset` gives the default (<= 10 min on 2 cores) and ``quick``
    (<= 2 min) settings; any field can be overridden.

    width, height: virtual camera frame (px); time_scale: simulated stage speed-up;
    settle_ms: wait after IDLE (real time; 300 ms on a real rig, shortened with the speed-up);
    intrinsics_frames: board views kept; stage_positions: the stage-calibration plan (mm);
    stage_poses: board poses of the stage calibration (the lab workflow's advice: 2-3);
    scenes, test_scenes: small-object scenes captured and how many of them are held out;
    budget: what each model is trained with; models: which models.
    """

    quick: bool = False
    seed: int = 0
    width: int = 640
    height: int = 480
    time_scale: float = 50.0
    settle_ms: float = 10.0
    intrinsics_frames: int = 20
    stage_positions: str = "0:10:1"
    stage_poses: int = 3
    positions_mm: tuple[float, ...] = (0.0, 2.0, 10.0)
    scenes: int = 24
    test_scenes: int = 4
    budget: TrainBudget = field(default_factory=lambda: TrainBudget(encoder="resnet18", height=192, width=256,
                                                                    epochs=4, batch=4, near_m=0.15))
    models: tuple[ModelSpec, ...] = MODELS_ALL
    figure_scenes: int = 2
    pp: bool = True
    debug: bool = False
    progress: bool = True

    @classmethod
    def preset(cls, quick: bool = False, **overrides: Any) -> "DemoConfig":
        """The default demo, or the quick one (the test suite runs it)."""
        if quick:
            base = cls(quick=True, intrinsics_frames=12, stage_positions="0:10:2", scenes=6, test_scenes=2,
                       budget=TrainBudget(encoder="resnet18", height=96, width=128, epochs=2, batch=2, near_m=0.15),
                       models=(ModelSpec("multi"), ModelSpec("single", "wide")), figure_scenes=1, pp=False)
        else:
            base = cls()
        return dataclasses.replace(base, **{k: v for k, v in overrides.items() if v is not None})


@dataclass
class StepRecord:
    """What one step did: status done|failed|skipped|unavailable, lines for the report, the files
    it wrote (label -> path) and figures (name -> value) for demo.json."""

    name: str
    title: str
    needs: tuple[str, ...] = ()
    status: str = "pending"
    seconds: float = 0.0
    lines: list[str] = field(default_factory=list)
    files: dict[str, Path] = field(default_factory=dict)
    data: dict[str, Any] = field(default_factory=dict)


@dataclass
class DemoResult:
    """All steps, the report's path and whether every step ran."""

    out: Path
    steps: list[StepRecord]
    report: Path | None
    seconds: float

    @property
    def ok(self) -> bool:
        return all(s.status == "done" for s in self.steps)


def prepare_out(out: Path) -> None:
    """Create ``out``; a folder from an earlier demo (it holds demo.json) is replaced, any other
    non-empty folder is refused."""
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a folder; choose another --out")
    if out.is_dir() and any(out.iterdir()):
        if not (out / MARKER).is_file():
            raise UsageError(f"--out {out}: the folder is not empty and was not written by `mbrig demo`; choose another --out")
        for child in out.iterdir():
            if child.is_dir() and not child.is_symlink():
                shutil.rmtree(child)
            else:
                child.unlink()
    out.mkdir(parents=True, exist_ok=True)


class _Demo:
    """The steps, sharing paths and results. Each ``step_<name>`` fills its StepRecord."""

    def __init__(self, cfg: DemoConfig, out: Path, say: Say) -> None:
        self.cfg, self.out, self.say = cfg, out, say
        self.session = out / "session"
        self.runs_dir = out / "runs"
        self.eval_dir = out / "eval"
        self.split_file = out / SPLIT_FILE
        self.board: Any = None
        self.rig_info: dict[str, Any] = {}
        self.trained: list[TrainedRun] = []

    # ------------------------------------------------------------------ 1. board
    def step_board(self, rec: StepRecord) -> None:
        self.board = DEFAULT_BOARD
        self.session.mkdir(parents=True, exist_ok=True)
        spec = save_board_spec(self.board, self.session / "board.toml")
        png = self.session / "board.png"
        atomic_write_image(png, self.board.image(px_per_square=40, margin_px=20))
        b = self.board
        rec.lines.append(f"ChArUco {b.squares_x}x{b.squares_y} squares of {b.square_mm:g} mm, markers {b.marker_mm:g} mm, "
                         f"{b.dictionary}, legacy pattern {'on' if b.legacy else 'off'}")
        rec.lines.append("on a real rig: `mbrig board make --spec board.toml --out board.pdf`, print at 100 %, "
                         "measure a square and put the measured size into the spec")
        rec.files.update({"board spec": Path(spec), "board picture": png})
        self.say(f"  {rec.lines[0]}: {spec}")

    # ------------------------------------------------------------------ 2. capture
    def step_capture(self, rec: StepRecord) -> None:
        cfg, say = self.cfg, self.say
        folder = SessionFolder(self.session)
        settings = CameraSettings(width=cfg.width, height=cfg.height, fourcc="MJPG", fps=30.0, auto_exposure=False,
                                  exposure=156.0, white_balance_k=4500, focus=0)
        sim_cfg = SimRigConfig(preset="small-objects", seed=cfg.seed, width=cfg.width, height=cfg.height,
                               time_scale=cfg.time_scale, board=self.board)
        settle_s = cfg.settle_ms / 1000.0
        run = CaptureRun(command="mbrig demo" + (" --quick" if cfg.quick else ""),
                         resume_hint="rerun `mbrig demo` (it starts a new demo folder)")
        with folder.lock(), open_sim_rig(sim_cfg, settings) as rig:
            self._say_rig(rec, rig)
            # intrinsics: the randomiser moves the board between frames
            intr = capture_intrinsics(rig, folder, self.board, CapturePlan(positions_mm=INTRINSICS_POSITIONS_MM, settle_s=settle_s),
                                      total=cfg.intrinsics_frames, min_corners=12, run=run)
            self._line(rec, f"intrinsics: kept {len(intr.kept)} board views of {intr.tried} looked at; "
                            f"coverage {intr.coverage.bar()}")
            # stage: the board fixed, the camera at every position of the plan
            stage_plan = CapturePlan(positions_mm=parse_positions(cfg.stage_positions), settle_s=settle_s)
            poses = capture_stage(rig, folder, self.board, stage_plan, total=cfg.stage_poses, run=run).results
            self._line(rec, f"stage: {len(poses)} board pose(s) at {len(stage_plan.positions_mm)} stage positions "
                            f"({', '.join(f'{p:g}' for p in stage_plan.positions_mm)} mm)")
            # scenes: the randomiser re-arranges the objects, the stage visits 0, 2, 10 mm
            plan = CapturePlan(positions_mm=tuple(cfg.positions_mm), settle_s=settle_s, count=cfg.scenes)
            scenes = capture_scenes(rig, folder, plan, total=cfg.scenes, run=run, after_scene=lambda r: say(
                f"  scene {r.id:04d}: {len(r.views)} views in {r.duration_s:.2f} s"))
            self._line(rec, f"scenes: {len(scenes.results)} small-object scenes at "
                            f"{', '.join(f'{p:g}' for p in plan.positions_mm)} mm in {scenes.seconds:.1f} s, "
                            "with the renderer's exact depth per view")
        report = folder.check()
        rec.lines.append("session check: " + " / ".join(report.lines()))
        say("  session check: " + ("OK" if report.ok else "NOT OK"))
        if not report.ok:
            raise MbrigError(f"{self.session}: the session check found problems: " + "; ".join(report.lines()[1:]))
        rec.data.update(intrinsics_frames=len(intr.kept), stage_positions=list(stage_plan.positions_mm),
                        scenes=len(scenes.results))
        rec.files.update({"session folder": self.session, folder.session_json.name: folder.session_json,
                          "journal": folder.journal_path})

    def _say_rig(self, rec: StepRecord, rig: Any) -> None:
        """Record what the virtual rig is (its stage as the real driver identified it)."""
        cfg = self.cfg
        self.rig_info = dict(rig.info)
        ident = rig.stage_record["identity"]
        self.rig_info["driver_microstep_mm"] = ident.get("microstep_mm")
        self.say(f"  simulated Zaber stage on {rig.info['port']} (pty, time scale x{cfg.time_scale:g}), opened by the real "
                 f"driver: {ident.get('name', ident.get('device_id', 'stage'))}, homed; virtual camera {cfg.width}x{cfg.height}")
        rec.lines.append(f"simulated Zaber stage on a pty ({rig.info['port']}), driven by mbrig's Zaber driver over "
                         f"pyserial; virtual webcam {cfg.width}x{cfg.height}; stage speed-up x{cfg.time_scale:g}, "
                         f"settle {cfg.settle_ms:g} ms")

    def _line(self, rec: StepRecord, line: str) -> None:
        self.say("  " + line)
        rec.lines.append(line)

    # ------------------------------------------------------------------ 3. intrinsics
    def step_intrinsics(self, rec: StepRecord) -> None:
        images = SessionFolder(self.session).intrinsics_images()
        result, rig, verdicts = run_intrinsics(images, self.board, self.session, progress=False, virtual=True)
        K = result.K
        line = (f"fx {K[0, 0]:.2f}, fy {K[1, 1]:.2f}, cx {K[0, 2]:.2f}, cy {K[1, 2]:.2f} px; dist "
                f"{', '.join(f'{d:.4f}' for d in result.dist)}; RMS {result.rms_px:.3f} px over {result.n_views} views")
        self.say("  " + line)
        rec.lines.append(line)
        truth = self.rig_info.get("true_camera")
        if truth:
            rec.lines.append(f"virtual rig truth: fx {truth['fx']:.2f}, fy {truth['fy']:.2f}, cx {truth['cx']:.2f}, "
                             f"cy {truth['cy']:.2f}, k1 {truth.get('k1', 0.0):.4f} "
                             f"(fx error {100 * (K[0, 0] / truth['fx'] - 1):+.2f} %)")
        for d in result.dropped:
            rec.lines.append(f"dropped {Path(d.source).name}: {d.reason}")
        rec.lines += [v.line() for v in verdicts]
        rec.data.update(fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]), rms_px=float(result.rms_px))
        rec.files.update({"calibration report": self.session / "report.png", "report.json": self.session / "report.json",
                          RIG_FILE: self.session / RIG_FILE, "camera.yaml (OpenCV)": self.session / "camera.yaml",
                          "camera_info.yaml (ROS)": self.session / "camera_info.yaml"})

    # ------------------------------------------------------------------ 4. stage
    def step_stage(self, rec: StepRecord) -> None:
        stage, rig = run_stage(self.session, self.board, plan_mm=self.cfg.positions_mm, progress=False)
        axis = np.asarray(stage.axis_cam, dtype=float)
        rec.lines.append(f"stage axis in the camera frame {', '.join(f'{a:+.5f}' for a in axis)}; scale "
                         f"{stage.scale:.5f} +/- {stage.scale_sigma:.5f} mm per commanded mm; RMS {stage.rms_px:.3f} px")
        true_axis = self.rig_info.get("true_stage_axis_in_camera")
        if true_axis is not None:
            t = np.asarray(true_axis, dtype=float)
            ang = float(np.arccos(np.clip(abs(axis @ t) / (np.linalg.norm(axis) * np.linalg.norm(t)), -1, 1))) * 1e3
            rec.lines.append(f"virtual rig truth: axis {', '.join(f'{a:+.5f}' for a in t)} (error {ang:.2f} mrad)")
            rec.data["axis_error_mrad"] = ang
        true_ustep = self.rig_info.get("true_microstep_mm")
        driver_ustep = float(self.rig_info.get("driver_microstep_mm") or 0.0)
        true_scale = true_ustep / driver_ustep if true_ustep and driver_ustep > 0 else None
        for p, b, s in zip(rig.positions_mm[1:], rig.baselines_mm, rig.baselines_sigma_mm):
            truth = "" if true_scale is None else f" (virtual rig truth {abs(p - rig.positions_mm[0]) * true_scale:.4f} mm)"
            rec.lines.append(f"baseline to {p:g} mm: {b:.4f} +/- {s:.4f} mm{truth}")
        if true_scale is not None:
            rec.data["true_stage_scale"] = true_scale
        rec.lines.append(f"rectified size {rig.rect_size[0]}x{rig.rect_size[1]}, mirrored {'yes' if rig.mirrored else 'no'}")
        self.say("  " + "; ".join(ln for ln in rec.lines if ln.startswith("baseline")))
        rec.data.update(baselines_mm=[float(b) for b in rig.baselines_mm], stage_scale=float(stage.scale))
        rec.files[RIG_FILE] = self.session / RIG_FILE

    # ------------------------------------------------------------------ 5. rectify
    def step_rectify(self, rec: StepRecord) -> None:
        summary = run_rectify(self.session, progress=False)
        rec.lines.append(f"rectified {summary['done']} scene(s) into {summary['out']} (L, R1, R2 and depth.png in mm)")
        self.say("  " + rec.lines[-1])
        rec.files["rectified scenes"] = Path(summary["out"])

    # ------------------------------------------------------------------ 6. check
    def step_check(self, rec: StepRecord) -> None:
        report = run_check(self.session, board=self.board, max_scenes=3)
        cv = report.get("calibration_views")
        if cv:
            rec.lines.append(f"board corners (stage captures): dy RMS {cv['dy_rms_px']:.3f} px, max {cv['dy_max_px']:.3f} px "
                             f"over {cv['n']} corners")
            rec.data.update(board_dy_rms_px=float(cv["dy_rms_px"]), board_dy_max_px=float(cv["dy_max_px"]))
        for name, s in report.get("scene_views", {}).get("scenes", {}).items():
            rec.lines.append(f"scene {name} features: dy RMS {s['dy_rms_px']:.3f} px, max {s['dy_max_px']:.3f} px over {s['n']} matches")
        self.say("  " + "; ".join(rec.lines[:2]))
        if "picture" in report:
            rec.files["epipolar check"] = Path(report["picture"])
        rec.files["check.json"] = Path(report["written"])

    # ------------------------------------------------------------------ 7. train
    def step_train(self, rec: StepRecord) -> None:
        ids = [s.scene_id for s in discover_scenes(self.session)]
        train_ids, test_ids = write_split_file(self.split_file, ids, self.cfg.test_scenes)
        budget = self.cfg.budget
        rec.lines.append(f"split by scene: {len(train_ids)} train, {len(test_ids)} test ({', '.join(test_ids)}); {self.split_file}")
        rec.lines.append("budget (the same for every model): " + budget.describe(len(train_ids)))
        self.say("  " + rec.lines[-1])
        self.trained = train_models(self.cfg.models, budget, [self.session], self.split_file, self.runs_dir,
                                    say=self.say, progress=self.cfg.progress)
        rec.lines += [r.line() for r in self.trained]
        rec.data["runs"] = [{"model": r.spec.title, "steps": r.steps, "images_seen": r.images_seen, "seconds": r.seconds,
                             "last_loss": r.last_loss} for r in self.trained]
        for r in self.trained:
            rec.files[f"run {r.spec.title}"] = r.run_dir
            sample = sorted((r.run_dir / "samples").glob("*.png")) if (r.run_dir / "samples").is_dir() else []
            if sample:
                rec.files[f"training sample {r.spec.title}"] = sample[-1]
        rec.files["split"] = self.split_file

    # ------------------------------------------------------------------ 8. eval
    def step_eval(self, rec: StepRecord) -> None:
        config = EvalConfig(split_file=self.split_file, ranges=parse_ranges("small-objects"), pp=self.cfg.pp,
                            figure_scenes=self.cfg.figure_scenes, device=self.cfg.budget.device)
        outcome = evaluate_test_split(self.trained, [self.session], self.eval_dir, config, title="Demo evaluation",
                                      references=True)
        rec.data["table_md"] = outcome.table_md
        rec.lines += outcome.notes
        cmp = full_range_comparison(outcome.result)
        prior = prior_comparison(outcome.result)
        if prior is not None:
            rec.data["prior"] = prior
        if cmp is not None:
            rec.data["comparison"] = cmp
            rec.lines.append(eval_line(cmp, prior, max((r.images_seen for r in self.trained), default=0)))
        self.say("  " + (rec.lines[-1] if rec.lines else "evaluated"))
        rec.files.update(outcome.files)


def eval_line(cmp: dict[str, Any], prior: dict[str, Any] | None, images: int) -> str:
    """The demo's evaluation line: multi against the best single model, and both against the best
    prior (a depth that never sees the image), said in words: whether any model beats it."""
    line = (f"full range {cmp['range']}: multi abs_rel {cmp['multi']:.4f} vs best single ({cmp['best_single_name']}) "
            f"{cmp['best_single']:.4f}, ratio {cmp['ratio']:.3f}")
    if prior is None:
        return line + "; no prior row to compare with"
    beaten = [m for m, r in prior["ratios"].items() if r < 1.0]
    line += f"; best prior ({prior['best_prior_name']}, never sees the image) {prior['best_prior']:.4f}: "
    if not beaten:
        return line + (f"no model beats it: at {images} training images no model has learned depth yet "
                       "(see `mbrig bench depth` for the comparison at a real budget)")
    ratios = ", ".join(f"{m} {prior['ratios'][m]:.2f}x" for m in beaten)
    return line + f"{' and '.join(beaten)} beat{'s' if len(beaten) == 1 else ''} it ({ratios} of its error)"


def _run_step(demo: _Demo, rec: StepRecord, records: dict[str, StepRecord]) -> None:
    blocked = [n for n in rec.needs if records[n].status != "done"]
    if blocked:
        rec.status = "skipped"
        rec.lines.append(f"skipped: needs the step(s) {', '.join(blocked)}, which did not complete")
        demo.say(f"  skipped (needs {', '.join(blocked)})")
        return
    t0 = time.perf_counter()
    try:
        getattr(demo, f"step_{rec.name}")(rec)
        rec.status = "done"
    except ImportError as exc:
        if demo.cfg.debug:
            raise
        rec.status = "unavailable"
        rec.lines.append(f"unavailable: a module it needs failed to import ({exc})")
        demo.say(f"  not available: {exc}")
    except MbrigError as exc:
        if demo.cfg.debug:
            raise
        rec.status = "failed"
        rec.lines.append(f"failed: {exc}")
        demo.say(f"  FAILED: {exc}")
    except Exception as exc:  # a bug in a step: report it, keep the other steps' results
        if demo.cfg.debug:
            raise
        log.debug("step %s failed", rec.name, exc_info=True)
        rec.status = "failed"
        rec.lines.append(f"failed with an internal error: {type(exc).__name__}: {exc} (rerun with --debug for the traceback)")
        demo.say(f"  FAILED (internal error): {type(exc).__name__}: {exc}")
    finally:
        rec.seconds = time.perf_counter() - t0


def run_demo(cfg: DemoConfig, out: str | Path, say: Say = print) -> DemoResult:
    """Run every step into ``out`` and write ``out/report.md``; returns what each step did."""

    out = Path(out)
    prepare_out(out)

    atomic_write_json(out / MARKER, {"status": "running", "quick": cfg.quick})
    demo = _Demo(cfg, out, say)
    records = {name: StepRecord(name, title, needs) for name, title, needs in STEPS}
    t0 = time.perf_counter()
    try:
        for i, rec in enumerate(records.values(), 1):
            say(f"[{i}/{len(records)}] {rec.title} ...")
            try:
                _run_step(demo, rec, records)
            except KeyboardInterrupt:
                rec.status = "interrupted"
                rec.lines.append("interrupted (Ctrl-C); rerun `mbrig demo` to start again")
                raise
            if rec.status == "done":
                say(f"[{i}/{len(records)}] {rec.title}: done in {rec.seconds:.1f} s")
    finally:  # the report says what ran, also after Ctrl-C
        result = DemoResult(out, list(records.values()), None, time.perf_counter() - t0)
        result.report = write_report(result, cfg)
    return result
