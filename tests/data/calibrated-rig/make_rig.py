"""Produce tests/data/calibrated-rig/{rig.json,session.json} by a real mbrig calibration of a rendered session."""
import shutil, sys, time
from pathlib import Path
import numpy as np
from mbrig.formats.board import BoardSpec, save_board_spec
from mbrig.calibrate.pipeline import run_intrinsics, run_rectify, run_stage
from mbrig.calibrate.board_views import default_camera

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # tests/: the synthetic session
from synthetic_session import StageTruth, SyntheticSession, write_synthetic_session  # noqa: E402
from mbrig.formats.session import SessionFolder

t0 = time.time()
BOARD = BoardSpec()
CAM = default_camera((640, 480))
AXIS = np.array([0.9990, 0.012, 0.043]) / np.linalg.norm([0.9990, 0.012, 0.043])
folder = Path(sys.argv[1])
if folder.exists():
    shutil.rmtree(folder)
rng = np.random.default_rng(23)
plan = SyntheticSession(n_intrinsics=20, n_stage_captures=3, n_scenes=1, stage=StageTruth(AXIS, 1.002), noise_dn=1.0, supersample=1)
write_synthetic_session(folder, CAM, BOARD, rng, plan)
save_board_spec(BOARD, folder / "board.toml")
images = SessionFolder(folder).intrinsics_images()
run_intrinsics(images, BOARD, folder, workers=1)
stage, rig = run_stage(folder, BOARD, workers=1)
summary = run_rectify(folder, workers=1)
print("done", time.time() - t0, "s", rig.baselines_mm, rig.K_rect[0][0], rig.rect_size, rig.mirrored)
