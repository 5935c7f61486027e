"""The sweep of bad inputs, continued: the flags, files and fields of every command that the first
table (tests/test_bad_input_sweep.py) and issue 14's cases (tests/test_bad_inputs.py) leave out,
so that the sweep covers more than the 164 cases of issue 31. Each case must hold as there: a
non-zero exit, one or two lines on stderr with no traceback, the last naming what is wrong (the
flag, field or file), and nothing written or changed in the case's folder."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import cv2
import pytest

from test_bad_input_sweep import SIM, TRAIN, Ctx, base, check_case, rig_dict, run_main  # noqa: F401 (base: the fixture)

#: several seconds or more in all: left out of `make test-fast`
pytestmark = pytest.mark.slow


def _file(c: Ctx, name: str, text: str) -> str:
    p = c.root / name
    p.write_text(text)
    return str(p)


def _rig(c: Ctx, change: Callable[[dict], None]) -> None:
    d = rig_dict()
    change(d)
    (c.S / "rig.json").write_text(json.dumps(d))


def _train(c: Ctx, *flags: str) -> list[str]:
    return ["train", "--data", str(c.S), "--out", str(c.root / "R3"), *TRAIN, *flags]


def _eval(c: Ctx, *flags: str) -> list[str]:
    return ["eval", str(c.R), "--data", str(c.S), "--out", str(c.root / "E"), "--split", "all", "--no-progress", *flags]


def _predict(c: Ctx, *flags: str, image: str | None = None) -> list[str]:
    if image is None:
        (c.root / "in").mkdir(exist_ok=True)
        shutil.copy(c.S / "rectified" / "0000" / "L.png", c.root / "in" / "a.png")
        image = str(c.root / "in" / "a.png")
    return ["predict", str(c.R), image, "--out", str(c.root / "P"), "--no-progress", *flags]


def _spec(c: Ctx, *flags: str) -> list[str]:
    return ["board", "spec", "--out", str(c.root / "b.toml"), *flags]


def _scenes(c: Ctx, *flags: str) -> list[str]:
    return ["capture", "scenes", *SIM, "--out", str(c.root / "N"), *flags]


def _port(c: Ctx, *flags: str) -> list[str]:
    return ["stage", "info", "--port", "socket://127.0.0.1:9", *flags]


BOARD = "square_mm = 20\nmarker_mm = 15\n"
VENUS = Path(__file__).resolve().parent / "data" / "middlebury2001-venus"


def _mv(c: Ctx) -> Path:
    """A copy of the tests' Venus views (im2, im3, im6, disp2.png) in the case's folder."""
    src = c.root / "mv"
    if not src.is_dir():
        shutil.copytree(VENUS, src)
    return src


def _import(c: Ctx, *flags: str, layout: str = "middlebury2001") -> list[str]:
    return ["import", "multiview", str(_mv(c)), "--layout", layout, "--out", str(c.root / "V"), *flags]


def _generic(c: Ctx, *flags: str, views: str = "im2.png,im3.png,im6.png") -> list[str]:
    return _import(c, "--views", views, "--disparity", "disp2.png", "--wide-step", "4", *flags, layout="generic")


def _resized(c: Ctx, name: str) -> None:
    img = cv2.imread(str(_mv(c) / name), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(_mv(c) / name), cv2.resize(img, (200, 180), interpolation=cv2.INTER_NEAREST))

def _unknown_corner(c: Ctx) -> None:
    """The ground truth unknown (0) in its top-left 50x50 px."""
    gt = cv2.imread(str(_mv(c) / "disp2.png"), cv2.IMREAD_UNCHANGED)
    gt[:50, :50] = 0
    cv2.imwrite(str(_mv(c) / "disp2.png"), gt)


# (case name, setup(ctx) -> argv, what the error must name)
CASES: list[tuple[str, Callable[[Ctx], list[str]], str]] = [
    # -- train: every numeric flag out of range, the split and data files
    ("train --epochs 0", lambda c: _train(c, "--epochs", "0"), "--epochs must be >= 1"),
    ("train --epochs -3", lambda c: _train(c, "--epochs", "-3"), "--epochs must be >= 1"),
    ("train --batch 0", lambda c: _train(c, "--batch", "0"), "--batch must be >= 1"),
    ("train --lr 0", lambda c: _train(c, "--lr", "0"), "--lr: learning rate"),
    ("train --lr -1", lambda c: _train(c, "--lr", "-1"), "--lr: learning rate"),
    ("train --lr nan", lambda c: _train(c, "--lr", "nan"), "--lr: learning rate"),
    ("train --size 0x128", lambda c: _train(c, "--size", "0x128"), "--size"),
    ("train --size abc", lambda c: _train(c, "--size", "abc"), "--size"),
    ("train --size 60x128 (resnet18 needs multiples of 32)", lambda c: _train(c, "--size", "60x128"), "--size"),
    ("train --baseline-ratio 0", lambda c: _train(c, "--baseline-ratio", "0"), "baseline_ratio"),
    ("train --baseline-ratio abc", lambda c: _train(c, "--baseline-ratio", "abc"), "--baseline-ratio"),
    ("train --max-disp 0.1", lambda c: _train(c, "--max-disp", "0.1"), "--max-disp"),
    ("train --max-disp -1,0.3", lambda c: _train(c, "--max-disp", "-1,0.3"), "--max-disp"),
    ("train --near-m 0", lambda c: _train(c, "--near-m", "0"), "--near-m"),
    ("train --near-m -1", lambda c: _train(c, "--near-m", "-1"), "--near-m"),
    ("train --val-fraction 1.5", lambda c: _train(c, "--val-fraction", "1.5"), "--val-fraction 1.5 and test_fraction 0.1"),
    ("train --test-fraction -0.1", lambda c: _train(c, "--test-fraction", "-0.1"), "--test-fraction: val_fraction 0.1 and test_fraction -0.1"),
    ("train --val-fraction 0.6 --test-fraction 0.6", lambda c: _train(c, "--val-fraction", "0.6", "--test-fraction", "0.6"),
     "fraction"),
    ("train --color-aug-prob 2", lambda c: _train(c, "--color-aug-prob", "2"), "--color-aug-prob must be in [0, 1]"),
    ("train --checkpoint-every -1", lambda c: _train(c, "--checkpoint-every", "-1"), "--checkpoint-every must be >= 0"),
    ("train --log-every 0", lambda c: _train(c, "--log-every", "0"), "--log-every must be >= 1"),
    ("train --threads -1", lambda c: _train(c, "--threads", "-1"), "--threads must be >= 0"),
    ("train --workers -1", lambda c: _train(c, "--workers", "-1"), "--workers must be >= 0"),
    ("train --max-steps -1", lambda c: _train(c, "--max-steps", "-1"), "--max-steps"),
    ("train --device tpu", lambda c: _train(c, "--device", "tpu"), "device 'tpu'"),
    ("train --encoder bogus", lambda c: _train(c, "--encoder", "bogus"), "--encoder"),
    ("train --recipe bogus", lambda c: _train(c, "--recipe", "bogus"), "--recipe"),
    ("train --split a missing file", lambda c: _train(c, "--split", str(c.root / "nosplit.json")), "nosplit.json"),
    ("train --split not JSON", lambda c: _train(c, "--split", _file(c, "split.json", "{not json")), "split.json"),
    ("train --split naming an unknown scene",
     lambda c: _train(c, "--split", _file(c, "split.json", json.dumps({"train": ["0000", "0099"]}))), "0099"),
    ("train --split with an unknown split name",
     lambda c: _train(c, "--split", _file(c, "split.json", json.dumps({"training": ["0000"]}))), "training"),
    ("train --resume a missing run", lambda c: ["train", "--resume", str(c.root / "norun")], "norun"),
    ("train --data a folder without rectified scenes",
     lambda c: ((c.root / "empty").mkdir(), ["train", "--data", str(c.root / "empty"), "--out", str(c.root / "R3"), *TRAIN])[1],
     "rectif"),
    ("train without --out or --resume", lambda c: ["train", "--data", str(c.S), *TRAIN], "--out"),
    # -- eval
    ("eval --ranges 2-0.1", lambda c: _eval(c, "--ranges", "2-0.1"), "depth range 2.0-0.1 m"),
    ("eval --ranges abc", lambda c: _eval(c, "--ranges", "abc"), "--ranges"),
    ("eval --ranges 0-1", lambda c: _eval(c, "--ranges", "0-1"), "depth range 0.0-1.0 m"),
    ("eval --figure-scenes -1", lambda c: _eval(c, "--figure-scenes", "-1"), "--figure-scenes"),
    ("eval --size 0x0", lambda c: _eval(c, "--size", "0x0"), "--size"),
    ("eval --focal-px 0", lambda c: _eval(c, "--focal-px", "0"), "--focal-px"),
    ("eval --focal-px -5", lambda c: _eval(c, "--focal-px", "-5"), "--focal-px"),
    ("eval --baselines-mm 2", lambda c: _eval(c, "--baselines-mm", "2"), "--baselines-mm"),
    ("eval --baselines-mm 0,10", lambda c: _eval(c, "--baselines-mm", "0,10"), "--baselines-mm"),
    ("eval a missing run", lambda c: ["eval", str(c.root / "norun"), "--data", str(c.S), "--out", str(c.root / "E")], "norun"),
    ("eval --split-file a missing file", lambda c: _eval(c, "--split-file", str(c.root / "nosplit.json")), "nosplit.json"),
    ("eval --data a missing folder", lambda c: ["eval", str(c.R), "--data", str(c.root / "nodata"), "--out", str(c.root / "E")],
     "nodata"),
    ("eval --device tpu", lambda c: _eval(c, "--device", "tpu"), "device 'tpu'"),
    ("eval --split bogus", lambda c: _eval(c, "--split", "bogus"), "--split"),
    ("eval over an earlier evaluation",
     lambda c: ((c.root / "E").mkdir(), (c.root / "E" / "eval.md").write_text("old"), _eval(c))[-1], "--overwrite"),
    # -- predict
    ("predict a missing image", lambda c: _predict(c, image=str(c.root / "noimage.png")), "noimage.png"),
    ("predict a file that is not an image", lambda c: _predict(c, image=_file(c, "junk.png", "not a png")), "junk.png"),
    ("predict an empty folder", lambda c: ((c.root / "emptyin").mkdir(), _predict(c, image=str(c.root / "emptyin")))[1],
     "emptyin"),
    ("predict --size 0x0", lambda c: _predict(c, "--size", "0x0"), "--size"),
    ("predict --focal-px 0", lambda c: _predict(c, "--focal-px", "0"), "focal length 0.0"),
    ("predict --baselines-mm abc", lambda c: _predict(c, "--baselines-mm", "abc"), "--baselines-mm"),
    ("predict --calib a missing rig.json", lambda c: _predict(c, "--calib", str(c.root / "norig.json")), "norig.json"),
    ("predict --calib a rig.json that is not JSON", lambda c: _predict(c, "--calib", _file(c, "rig.json", "{")), "rig.json"),
    ("predict --device tpu", lambda c: _predict(c, "--device", "tpu"), "device 'tpu'"),
    ("predict --graph bogus", lambda c: _predict(c, "--graph", "bogus"), "--graph"),
    # -- export
    ("export --size 0x0", lambda c: ["export", str(c.R), "--torchscript", str(c.root / "m.ts"), "--size", "0x0"], "--size"),
    ("export a missing run", lambda c: ["export", str(c.root / "norun"), "--torchscript", str(c.root / "m.ts")], "norun"),
    ("export --onnx DIR", lambda c: ((c.root / "D").mkdir(), ["export", str(c.R), "--onnx", str(c.root / "D")])[1], "D"),
    ("export --size abc", lambda c: ["export", str(c.R), "--torchscript", str(c.root / "m.ts"), "--size", "abc"], "--size"),
    # -- rectify
    ("rectify a missing session", lambda c: ["rectify", str(c.root / "nosession")], "nosession"),
    ("rectify --calib a missing rig.json", lambda c: ["rectify", str(c.S), "--calib", str(c.root / "norig.json")], "norig.json"),
    ("rectify --check --board a missing spec",
     lambda c: ["rectify", str(c.S), "--check", "--board", str(c.root / "noboard.toml")], "noboard.toml"),
    ("rectify with a rig.json that is not JSON", lambda c: ((c.S / "rig.json").write_text("{"), ["rectify", str(c.S), "--force"])[1],
     "rig.json"),
    ("rectify with no rig.json", lambda c: ((c.S / "rig.json").unlink(), ["rectify", str(c.S), "--force"])[1], "rig.json"),
    ("rig.json K of 2x2", lambda c: (_rig(c, lambda d: d.update(K=[[150.0, 0.0], [0.0, 150.0]])),
                                     ["rectify", str(c.S), "--force"])[1], "K"),
    ("rig.json dist as a string", lambda c: (_rig(c, lambda d: d.update(dist="none")), ["rectify", str(c.S), "--force"])[1],
     "dist"),
    ("rig.json negative baselines", lambda c: (_rig(c, lambda d: d.update(baselines_mm=[-2.0, 10.0])),
                                               ["rectify", str(c.S), "--force"])[1], "baselines_mm"),
    ("rig.json size 0x0", lambda c: (_rig(c, lambda d: d.update(size=[0, 0])), ["rectify", str(c.S), "--force"])[1], "size"),
    ("rectify with a session.json that is not JSON",
     lambda c: ((c.S / "session.json").write_text("{"), ["rectify", str(c.S), "--force"])[1], "session.json"),
    ("rectify with a journal line naming a path outside",
     lambda c: ((c.S / "journal.jsonl").open("a").write(json.dumps(
         {"kind": "scene", "id": 9, "files": [{"path": "../x.png", "sha256": "0"}]}) + "\n"),
                ["rectify", str(c.S), "--force"])[1], "journal.jsonl"),
    ("rectify --workers -2", lambda c: ["rectify", str(c.S), "--workers", "-2"], "--workers"),
    # -- calibrate
    ("calibrate intrinsics a missing folder", lambda c: ["calibrate", "intrinsics", str(c.root / "nophotos")], "nophotos"),
    ("calibrate intrinsics --board a missing spec",
     lambda c: ["calibrate", "intrinsics", str(c.S), "--board", str(c.root / "noboard.toml")], "noboard.toml"),
    ("calibrate intrinsics --board not TOML",
     lambda c: ["calibrate", "intrinsics", str(c.S), "--board", _file(c, "b.toml", "square_mm = = 3")], "b.toml"),
    ("calibrate intrinsics --workers 0",
     lambda c: ["calibrate", "intrinsics", str(c.S), "--board", _file(c, "b.toml", BOARD), "--workers", "0"], "--workers"),
    ("calibrate intrinsics --model bogus", lambda c: ["calibrate", "intrinsics", str(c.S), "--model", "bogus"], "--model"),
    ("calibrate stage --positions abc", lambda c: ["calibrate", "stage", str(c.S), "--positions", "abc"], "--positions"),
    ("calibrate stage --positions 0", lambda c: ["calibrate", "stage", str(c.S), "--positions", "0"], "--positions"),
    ("calibrate stage --rig a missing rig.json", lambda c: ["calibrate", "stage", str(c.S), "--rig", str(c.root / "norig.json")],
     "norig.json"),
    ("calibrate stage --alpha -1", lambda c: ["calibrate", "stage", str(c.S), "--alpha", "-1"], "--alpha"),
    ("calibrate stage --workers 0", lambda c: ["calibrate", "stage", str(c.S), "--workers", "0"], "--workers"),
    ("calibrate stage --rotations bogus", lambda c: ["calibrate", "stage", str(c.S), "--rotations", "bogus"], "--rotations"),
    # -- board
    ("board spec --squares-x 1", lambda c: _spec(c, "--squares-x", "1"), "squares_x"),
    ("board spec --squares-y 0", lambda c: _spec(c, "--squares-y", "0"), "squares_y"),
    ("board spec --marker-mm above --square-mm", lambda c: _spec(c, "--square-mm", "20", "--marker-mm", "25"), "marker_mm"),
    ("board spec --dictionary BOGUS", lambda c: _spec(c, "--dictionary", "BOGUS"), "BOGUS"),
    ("board spec --out board.txt", lambda c: ["board", "spec", "--out", str(c.root / "board.txt")], "board.txt"),
    ("board spec --square-mm -20", lambda c: _spec(c, "--square-mm", "-20"), "square_mm"),
    ("board make --spec a missing file", lambda c: ["board", "make", "--spec", str(c.root / "nob.toml"), "--out",
                                                    str(c.root / "b.pdf")], "nob.toml"),
    ("board make --out board.txt", lambda c: ["board", "make", "--spec", _file(c, "b.toml", BOARD), "--out",
                                              str(c.root / "board.txt")], "board.txt"),
    ("board make --dpi 0", lambda c: ["board", "make", "--spec", _file(c, "b.toml", BOARD), "--out", str(c.root / "b.pdf"),
                                      "--dpi", "0"], "--dpi"),
    ("board make --spec with an unknown key",
     lambda c: ["board", "make", "--spec", _file(c, "b.toml", BOARD + "squares = 5\n"), "--out", str(c.root / "b.pdf")],
     "squares"),
    ("board make --spec with a string for a number",
     lambda c: ["board", "make", "--spec", _file(c, "b.toml", 'square_mm = "twenty"\nmarker_mm = 15\n'), "--out",
                str(c.root / "b.pdf")], "square_mm"),
    ("board detect --spec a missing file", lambda c: ["board", "detect", str(c.S / "rectified" / "0000" / "L.png"), "--spec",
                                                      str(c.root / "nob.toml")], "nob.toml"),
    # -- stage
    ("stage info on a port where nothing listens", lambda c: _port(c), "127.0.0.1:9"),
    ("stage info --port a missing device", lambda c: ["stage", "info", "--port", str(c.root / "ttyNOPE")], "ttyNOPE"),
    ("stage info --soft-limits 5,1", lambda c: _port(c, "--soft-limits", "5,1"), "soft limits (5.0, 1.0)"),
    ("stage info --soft-limits abc", lambda c: _port(c, "--soft-limits", "abc"), "--soft-limits"),
    ("stage info --rig-config a missing file", lambda c: _port(c, "--rig-config", str(c.root / "norig.toml")), "norig.toml"),
    ("stage info --profile BOGUS", lambda c: _port(c, "--profile", "BOGUS"), "BOGUS"),
    ("stage info --reply-timeout 0", lambda c: _port(c, "--reply-timeout", "0"), "--reply-timeout"),
    ("stage info --microstep-mm 0", lambda c: _port(c, "--microstep-mm", "0"), "--microstep-mm"),
    ("stage info --device 0", lambda c: _port(c, "--device", "0"), "device address 0"),
    ("stage info --axis -1", lambda c: _port(c, "--axis", "-1"), "axis -1"),
    ("stage move abc", lambda c: ["stage", "move", "abc", "--port", "socket://127.0.0.1:9"], "abc"),
    ("stage move nan", lambda c: ["stage", "move", "nan", "--port", "socket://127.0.0.1:9"], "nan"),
    ("stage simulate --tcp nohost", lambda c: ["stage", "simulate", "--tcp", "nohost"], "--tcp"),
    ("stage simulate --faults bogus", lambda c: ["stage", "simulate", "--pty", "--faults", "bogus"], "bogus"),
    ("stage simulate --time-scale 0", lambda c: ["stage", "simulate", "--pty", "--time-scale", "0"], "time_scale 0.0"),
    ("stage simulate --lead-mm 0", lambda c: ["stage", "simulate", "--pty", "--lead-mm", "0"], "lead 0.0 mm"),
    ("stage simulate --start-mm -5", lambda c: ["stage", "simulate", "--pty", "--start-mm", "-5"], "initial_position_mm -5.0"),
    ("stage simulate --delay-s -1", lambda c: ["stage", "simulate", "--pty", "--delay-s", "-1"], "delay_s -1.0"),
    # -- sim
    ("sim scene --width 0", lambda c: ["sim", "scene", "--preset", "small-objects", "--out", str(c.root / "s.json"), "--width", "0"], "--width"),
    ("sim scene --preset bogus", lambda c: ["sim", "scene", "--out", str(c.root / "s.json"), "--preset", "bogus"], "--preset"),
    ("sim scene --board a missing spec",
     lambda c: ["sim", "scene", "--preset", "charuco", "--out", str(c.root / "s.json"), "--board", str(c.root / "nob.toml")],
     "nob.toml"),
    ("sim render a missing scene", lambda c: ["sim", "render", str(c.root / "noscene.json"), "--out", str(c.root / "r")],
     "noscene.json"),
    ("sim render a scene that is not JSON",
     lambda c: ["sim", "render", _file(c, "scene.json", "{"), "--out", str(c.root / "r")], "scene.json"),
    ("sim render a scene with an unknown object kind",
     lambda c: ["sim", "render", _file(c, "scene.json", json.dumps({"objects": [{"kind": "torus"}]})), "--out",
                str(c.root / "r")], "torus"),
    ("sim render --width 0", lambda c: (run_main(["sim", "scene", "--preset", "small-objects", "--out", str(c.root / "s.json")]),
                                        ["sim", "render", str(c.root / "s.json"), "--out", str(c.root / "r"), "--width", "0"])[1],
     "--width"),
    ("sim stats --scenes 0", lambda c: ["sim", "stats", "--scenes", "0"], "--scenes"),
    ("sim stats --preset bogus", lambda c: ["sim", "stats", "--preset", "bogus", "--scenes", "1"], "bogus"),
    ("sim stats --set a missing folder", lambda c: ["sim", "stats", "--set", str(c.root / "noset")], "noset"),
    # -- capture
    ("capture scenes --positions 0,2,2", lambda c: _scenes(c, "--positions", "0,2,2"), "--positions"),
    ("capture scenes --positions abc", lambda c: _scenes(c, "--positions", "abc"), "--positions"),
    ("capture scenes --pause -1", lambda c: _scenes(c, "--pause", "-1"), "--pause"),
    ("capture scenes --count -1", lambda c: ["capture", "scenes", "--rig", "sim", "--count", "-1", "--out", str(c.root / "N")],
     "--count"),
    ("capture scenes --fps 0", lambda c: _scenes(c, "--fps", "0"), "fps must be positive"),
    ("capture scenes --fourcc TOOLONG", lambda c: _scenes(c, "--fourcc", "TOOLONG"), "--fourcc"),
    ("capture scenes --soft-limits 5,1", lambda c: _scenes(c, "--soft-limits", "5,1"), "soft limits (5.0, 1.0)"),
    ("capture scenes --rig-config a missing file", lambda c: _scenes(c, "--rig-config", str(c.root / "norig.toml")),
     "norig.toml"),
    ("capture scenes --out an existing file", lambda c: ["capture", "scenes", *SIM, "--out", _file(c, "afile", "x")], "afile"),
    ("capture stage --poses 0", lambda c: ["capture", "stage", "--rig", "sim", "--poses", "0", "--out", str(c.root / "N")],
     "--poses"),
    ("capture stage --board a missing spec",
     lambda c: ["capture", "stage", "--rig", "sim", "--board", str(c.root / "nob.toml"), "--out", str(c.root / "N")],
     "nob.toml"),
    ("capture intrinsics --board not TOML",
     lambda c: ["capture", "intrinsics", "--rig", "sim", "--board", _file(c, "b.toml", "= ="), "--out", str(c.root / "N")],
     "b.toml"),
    # -- session
    ("session info on a folder without session.json", lambda c: ((c.root / "bare").mkdir(),
                                                                 ["session", "info", str(c.root / "bare")])[1], "session.json"),
    ("session check --json on a missing folder", lambda c: ["session", "check", "--json", str(c.root / "nope")], "nope"),
    # -- import multiview (issue 32): files, layouts, scales, sizes, the set it adds to
    ("import multiview: SOURCE missing", lambda c: ["import", "multiview", str(c.root / "nosrc"), "--layout",
                                                    "middlebury2001", "--out", str(c.root / "V")], "nosrc"),
    ("import multiview --layout bogus", lambda c: _import(c, layout="bogus"), "--layout"),
    ("import with no kind", lambda c: ["import"], "import multiview"),
    ("import multiview --reference 3 (no ground truth)", lambda c: _import(c, "--reference", "3"), "--reference"),
    ("import multiview --wide-step 5: im7 missing", lambda c: _import(c, "--wide-step", "5"), "im7.png"),
    ("import multiview --small-step 1.5", lambda c: _import(c, "--small-step", "1.5"), "--small-step"),
    ("import multiview --small-step 0", lambda c: _import(c, "--small-step", "0"), "--small-step"),
    ("import multiview: disp2.png missing", lambda c: ((_mv(c) / "disp2.png").unlink(), _import(c))[1], "disp2.png"),
    ("import multiview: im3.png not an image", lambda c: ((_mv(c) / "im3.png").write_bytes(b"junk"), _import(c))[1],
     "im3.png"),
    ("import multiview: im6.png of another size", lambda c: (_resized(c, "im6.png"), _import(c))[1], "im6.png"),
    ("import multiview: ground truth of another size", lambda c: (_resized(c, "disp2.png"), _import(c))[1], "disp2.png"),
    ("import multiview --disparity-scale 0", lambda c: _import(c, "--disparity-scale", "0"), "--disparity-scale"),
    ("import multiview --disparity-scale nan", lambda c: _import(c, "--disparity-scale", "nan"), "--disparity-scale"),
    ("import multiview --disparity-scale 0.01 (too large)", lambda c: _import(c, "--disparity-scale", "0.01"),
     "--disparity-scale"),
    ("import multiview --views with a Middlebury layout", lambda c: _import(c, "--views", "a,b,c"), "--views"),
    ("import multiview --crop outside the views", lambda c: _import(c, "--crop", "0,0,500,300"), "--crop"),
    ("import multiview --crop 1,2,3", lambda c: _import(c, "--crop", "1,2,3"), "--crop"),
    ("import multiview --crop -1,0,10,10", lambda c: _import(c, "--crop", "-1,0,10,10"), "--crop"),
    ("import multiview --crop where the ground truth is unknown",
     lambda c: (_unknown_corner(c), _import(c, "--crop", "0,0,40,40"))[1], "--crop"),
    ("import multiview --size 0x10", lambda c: _import(c, "--size", "0x10"), "--size"),
    ("import multiview --out a capture session",
     lambda c: ["import", "multiview", str(_mv(c)), "--layout", "middlebury2001", "--out", str(c.S)], "--out"),
    ("import multiview --out a file", lambda c: (_file(c, "V", "x"), _import(c))[1], "--out"),
    ("import multiview: another ratio into the set",
     lambda c: (run_main(_import(c)), _generic(c, "--disparity-scale", "8", "--disparity-steps", "4", "--wide-step", "5"))[1],
     "one baseline ratio"),
    ("import multiview --scene of a scene there", lambda c: (run_main(_import(c)), _import(c, "--scene", "0"))[1],
     "--scene"),
    ("import multiview generic: a view file missing", lambda c: _generic(c, "--disparity-scale", "8",
                                                                         views="im2.png,im3.png,zzz.png"), "zzz.png"),
    ("import multiview generic: two views only", lambda c: _generic(c, "--disparity-scale", "8", views="im2.png,im3.png"),
     "--views"),
    ("import multiview generic: no --disparity-scale", lambda c: _generic(c), "--disparity-scale"),
    ("import multiview generic: no --wide-step", lambda c: _import(c, "--views", "im2.png,im3.png,im6.png",
                                                                  layout="generic"), "--wide-step"),
    ("import multiview generic --wide-step 1 (not wider)", lambda c: _import(c, "--views", "im2.png,im3.png,im6.png",
                                                                            "--wide-step", "1", layout="generic"),
     "--wide-step"),
    ("import multiview generic --disparity-steps 0", lambda c: _generic(c, "--disparity-scale", "8",
                                                                        "--disparity-steps", "0"), "--disparity-steps"),
    ("import multiview generic --disparity-scale without --disparity",
     lambda c: _import(c, "--views", "im2.png,im3.png,im6.png", "--wide-step", "4", "--disparity-scale", "8",
                       layout="generic"), "--disparity"),
    # -- bench
    ("bench depth --scenes 0", lambda c: ["bench", "depth", "--tiny", "--scenes", "0", "--out", str(c.root / "B")], "--scenes"),
    ("bench depth --test-scenes 0", lambda c: ["bench", "depth", "--tiny", "--test-scenes", "0", "--out", str(c.root / "B")],
     "--test-scenes"),
    ("bench depth --train-seeds a,b", lambda c: ["bench", "depth", "--tiny", "--train-seeds", "a,b", "--out", str(c.root / "B")],
     "--train-seeds"),
    ("bench depth --jobs 0", lambda c: ["bench", "depth", "--tiny", "--jobs", "0", "--out", str(c.root / "B")], "--jobs"),
    ("bench depth --resume a missing folder", lambda c: ["bench", "depth", "--resume", str(c.root / "nobench")], "nobench"),
    ("bench depth --size 0x0", lambda c: ["bench", "depth", "--tiny", "--size", "0x0", "--out", str(c.root / "B")], "--size"),
    ("bench verdict a missing file", lambda c: ["bench", "verdict", str(c.root / "noscenes.csv")], "noscenes.csv"),
    ("bench verdict a CSV without the columns",
     lambda c: ["bench", "verdict", _file(c, "scenes.csv", "a,b\n1,2\n")], "scenes.csv"),
    ("bench bogus", lambda c: ["bench", "bogus"], "bogus"),
]


@pytest.mark.timeout(120)
@pytest.mark.parametrize("name, setup, needle", CASES, ids=[c[0] for c in CASES])
def test_a_bad_input_holds(base, tmp_path, capsys, name, setup, needle):  # noqa: F811 (base is the fixture)
    check_case(base, tmp_path, capsys, name, setup, needle)


def test_the_sweep_covers_more_than_the_issue_s_164_cases():
    from test_bad_input_sweep import CASES as FIRST

    names = [c[0] for c in FIRST] + [c[0] for c in CASES]
    assert len(set(names)) == len(names) and len(names) >= 164

