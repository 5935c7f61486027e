"""mbrig.capture.pipeline called directly on the virtual rig (what `mbrig capture` and the
demo run): scenes, intrinsics and stage captures into one session, the session's totals
honoured on resume, and the session check OK afterwards."""

from __future__ import annotations

import pytest

from mbrig.capture.camera import CameraSettings
from mbrig.capture.engine import CaptureRun
from mbrig.capture.errors import CaptureError
from mbrig.capture.pipeline import INTRINSICS_POSITIONS_MM, capture_intrinsics, capture_scenes, capture_stage
from mbrig.capture.plan import CapturePlan
from mbrig.formats.board import DEFAULT_BOARD
from mbrig.formats.session import SessionFolder
from mbrig.sim.scene.model import Realism
from mbrig.sim.virtual_rig import SimRigConfig, open_sim_rig

SETTINGS = CameraSettings(width=320, height=240, fourcc="YUYV")

RESUME = CaptureRun(resume=True)


def _cfg(width: int = 320, height: int = 240) -> SimRigConfig:
    return SimRigConfig(width=width, height=height, time_scale=50, board=DEFAULT_BOARD, realism=Realism.clean(supersampling=1))


@pytest.mark.timeout(180)
def test_scenes_then_resume_to_the_total(tmp_path):
    folder = SessionFolder(tmp_path / "S")
    plan = CapturePlan(positions_mm=(0.0, 2.0, 10.0), settle_s=0.0, count=3)
    started: list[tuple[int, int]] = []
    seen: list[int] = []
    with folder.lock(), open_sim_rig(_cfg(), SETTINGS) as rig:
        out = capture_scenes(rig, folder, plan, total=2, run=CaptureRun(command="test"), on_start=lambda f, n: started.append((f, n)),
                             after_scene=lambda r: seen.append(r.id))
        assert out.first == 0 and [r.id for r in out.results] == [0, 1] == seen and started == [(0, 2)]
        assert all(len(r.views) == 3 for r in out.results) and out.seconds > 0
        # the total is the session's: a resumed run captures what is left of it
        out = capture_scenes(rig, folder, plan, total=3, run=RESUME, on_start=lambda f, n: started.append((f, n)))
        assert out.first == 2 and [r.id for r in out.results] == [2] and started[-1] == (2, 1)
        out = capture_scenes(rig, folder, plan, total=3, run=RESUME)
        assert out.results == []
        # without a total the caller's loop captures over the open engine
        out = capture_scenes(rig, folder, plan, total=None, run=RESUME,
                             interactive=lambda engine, first: [engine.capture_scene(first)])
        assert [r.id for r in out.results] == [3]
        with pytest.raises(CaptureError) as exc:
            capture_scenes(rig, folder, plan, total=None, run=RESUME)
        assert exc.value.field == "count"
    assert folder.completed_scenes() == [0, 1, 2, 3]
    assert folder.check().ok


@pytest.mark.timeout(240)
def test_intrinsics_and_stage_into_one_session(tmp_path):
    folder = SessionFolder(tmp_path / "S")
    lines: list[str] = []
    poses: list[int] = []
    with folder.lock(), open_sim_rig(_cfg(640, 480), CameraSettings(width=640, height=480, fourcc="YUYV")) as rig:
        intr = capture_intrinsics(rig, folder, DEFAULT_BOARD, CapturePlan(positions_mm=INTRINSICS_POSITIONS_MM),
                                  total=3, min_corners=12, on_frame=lambda text, cap: lines.append(text))
        assert not intr.nothing_left and intr.have == 0 and len(intr.kept) == 3 and intr.tried >= 3
        assert intr.coverage is not None and lines
        again = capture_intrinsics(rig, folder, DEFAULT_BOARD, CapturePlan(positions_mm=INTRINSICS_POSITIONS_MM),
                                   total=3, run=RESUME)
        assert again.nothing_left and again.have == 3 and again.kept == []
        plan = CapturePlan(positions_mm=(0.0, 5.0, 10.0), settle_s=0.0)
        stage = capture_stage(rig, folder, DEFAULT_BOARD, plan, total=2, after_pose=lambda r: poses.append(r.id))
        assert stage.have == 0 and [r.id for r in stage.results] == [0, 1] == poses
        assert all(len(r.views) == 3 for r in stage.results)
        assert capture_stage(rig, folder, DEFAULT_BOARD, plan, total=2, run=RESUME).nothing_left
    assert len(folder.completed("intrinsics")) == 3 and len(folder.stage_captures()) == 2
    assert folder.check().ok
