"""The sweep of bad inputs of issue 31, as one table (docs/bad-inputs.md lists it).

Each case runs one ``mbrig`` command line on a bad input and must *hold*: a non-zero exit, at
most two lines on stderr (a note and the error), no traceback, the error naming what is wrong
(the file, field or flag), and nothing written or changed in the case's folder. The cases are
those the issue reported as falling short (writes through symbolic links, a finished run
overwritten, a refused ``--force`` that destroyed outputs, a journal ``session check`` calls
NOT OK, absurd values accepted) and the neighbours of each; issue 14's cases are in
tests/test_bad_inputs.py.
"""

from __future__ import annotations

import json
import shutil
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from mbrig.calibrate.rectify import compute_rectification
from mbrig.fileio import sha256_file
from mbrig.formats.board import BoardSpec
from mbrig.formats.rigfile import Rig
from mbrig.tools.cli import main
from mbrig.train.checkpoint import save_checkpoint
from mbrig.train.config import ModelConfig
from mbrig.train.models import build_model
from mbrig.train.train_config import DataConfig, TrainConfig

W, H = 160, 120
K = [[150.0, 0.0, 79.5], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]]
CENTRES = [[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [10.0, 0.0, 0.0]]
N_SCENES = 4


def _tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): (b"->" + str(p.readlink()).encode() if p.is_symlink() else p.read_bytes())
            for p in sorted(root.rglob("*")) if p.is_file() or p.is_symlink()}


def rig_dict() -> dict:
    rect = compute_rectification(Rig.from_camera(np.array(K), np.zeros(5), (W, H)), CENTRES)
    rig = Rig(size=(W, H), K=K, dist=[0.0] * 5, stage_axis=[1.0, 0.0, 0.0], stage_scale=1.0,
              positions_mm=[0.0, 2.0, 10.0], camera_centres_mm=CENTRES, baselines_mm=[2.0, 10.0],
              view_rotations=[np.eye(3).tolist()] * 3, R_rect=rect.R_rect, K_rect=rect.K_rect,
              rect_size=tuple(rect.rect_size), mirrored=rect.mirrored, alpha=0.0)
    return rig.to_dict()


def make_session(root: Path) -> Path:
    """A journaled session of N_SCENES scenes at 160x120 on the virtual rig's record, rig.json, rectified/."""
    rng = np.random.default_rng(0)
    lines = []
    for i in range(N_SCENES):
        d = root / "scenes" / f"{i:04d}"
        d.mkdir(parents=True)
        files = []
        for k in range(3):
            cv2.imwrite(str(d / f"pos{k}.png"), rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
            files.append({"path": f"scenes/{i:04d}/pos{k}.png", "sha256": sha256_file(d / f"pos{k}.png"),
                          "width": W, "height": H})
        (d / "meta.json").write_text(json.dumps({"views": [{"view": k, "file": f"pos{k}.png", "commanded_mm": p}
                                                           for k, p in enumerate((0.0, 2.0, 10.0))]}))
        files.append({"path": f"scenes/{i:04d}/meta.json", "sha256": sha256_file(d / "meta.json")})
        lines.append(json.dumps({"kind": "scene", "id": i, "files": files}))
    (root / "session.json").write_text(json.dumps({
        "format": "mbrig-session/1", "positions_mm": [0.0, 2.0, 10.0],
        "rig": {"kind": "sim", "preset": "small-objects", "seed": 0},
        "camera": {"readback": {"width": W, "height": H}}, "board": BoardSpec().to_dict(),
        "plan": {"positions_mm": [0.0, 2.0, 10.0], "count": N_SCENES}}))
    (root / "journal.jsonl").write_text("\n".join(lines) + "\n")
    (root / "rig.json").write_text(json.dumps(rig_dict()))
    assert main(["rectify", str(root), "--workers", "1"]) == 0
    return root


def make_run(run: Path, kind: str = "single") -> Path:
    """A finished run folder as the trainer leaves it (model.pt, summary.json, log.csv, ...)."""
    run.mkdir(parents=True)
    mc = ModelConfig(kind=kind, encoder="resnet18")
    cfg = TrainConfig(model=mc, data=DataConfig(height=64, width=128))
    torch.manual_seed(0)
    save_checkpoint(run / "model.pt", {"kind": "model", "config": cfg.to_dict(), "model": build_model(mc).state_dict(),
                                       "rig": {"baselines_mm": [2.0, 10.0], "K_rect": None, "rect_size": [W, H],
                                               "focal_px": 150.0}})
    (run / "summary.json").write_text(json.dumps({"status": "finished"}))
    (run / "log.csv").write_text("epoch,step\n0,1\n")
    (run / "train_config.json").write_text(json.dumps(cfg.to_dict()))
    return run


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("sweep")
    return {"session": make_session(root / "S"), "run": make_run(root / "R")}


@dataclass
class Ctx:
    """One case's folder: a copy of the session (S) and the run (R), and room for more."""

    root: Path

    @property
    def S(self) -> Path:
        return self.root / "S"

    @property
    def R(self) -> Path:
        return self.root / "R"

    @property
    def out(self) -> Path:  # a folder outside S and R that a symbolic link may lead to
        return self.root / "outside"

    def link_out(self, inside: Path) -> None:
        self.out.mkdir(exist_ok=True)
        (self.out / "L.png").write_bytes(b"foreign")
        if inside.exists():
            shutil.rmtree(inside) if inside.is_dir() else inside.unlink()
        inside.symlink_to(self.out)

    def rig(self, change: Callable[[dict], None]) -> None:
        d = rig_dict()
        change(d)
        (self.S / "rig.json").write_text(json.dumps(d))

    def journal_line(self, text: str) -> None:
        with open(self.S / "journal.jsonl", "a") as f:
            f.write(text + "\n")

    def duplicate(self, i: int, files_of: int) -> None:
        lines = (self.S / "journal.jsonl").read_text().splitlines()
        entry = json.loads(lines[files_of])
        entry["id"] = i
        self.journal_line(json.dumps(entry))

    def image(self, name: str, h: int, w: int) -> Path:
        p = self.root / "in" / name
        p.parent.mkdir(exist_ok=True)
        cv2.imwrite(str(p), np.full((h, w, 3), 90, np.uint8))
        return p


def _torchscript(path: Path) -> None:
    """A TorchScript file as `mbrig export --torchscript` writes one (torch's deprecation notes hushed)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.save(torch.jit.script(torch.nn.Identity()), str(path))


def _set(d: dict, key: str, i: int, j: int, v) -> None:
    d[key][i][j] = v


SIM = ["--rig", "sim", "--time-scale", "100", "--count", "1"]
TRAIN = ["--model", "single", "--encoder", "resnet18", "--size", "64x128", "--epochs", "1", "--batch", "2",
         "--workers", "0", "--no-progress"]

# (case name, setup(ctx) -> argv, what the error must name)
CASES: list[tuple[str, Callable[[Ctx], list[str]], str]] = [
    # -- writes that must stay inside the session or run
    ("rectify: rectified/NNNN links out", lambda c: (c.link_out(c.S / "rectified" / "0002"), ["rectify", str(c.S)])[1],
     "rectified/0002 is a symbolic link"),
    ("rectify --force: rectified/NNNN links out",
     lambda c: (c.link_out(c.S / "rectified" / "0002"), ["rectify", str(c.S), "--force"])[1], "rectified/0002"),
    ("rectify --force: rectified/ links out", lambda c: (c.link_out(c.S / "rectified"), ["rectify", str(c.S), "--force"])[1],
     "rectified is a symbolic link"),
    ("rectify --check: rectified/ links out", lambda c: (c.link_out(c.S / "rectified"), ["rectify", str(c.S), "--check"])[1],
     "symbolic link"),
    ("capture --resume: scenes/ links out",
     lambda c: (c.link_out(c.S / "scenes"), ["capture", "scenes", *SIM, "--resume", "--out", str(c.S)])[1], "scenes is a symbolic link"),
    ("calibrate stage: camera.yaml links out",
     lambda c: ((c.S / "camera.yaml").symlink_to(c.root / "elsewhere.yaml"), ["calibrate", "stage", str(c.S)])[1],
     "camera.yaml is a symbolic link"),
    ("train: RUN/samples links out",
     lambda c: (c.R.mkdir(exist_ok=True), shutil.rmtree(c.R), c.R.mkdir(), c.link_out(c.R / "samples"),
                ["train", "--data", str(c.S), "--out", str(c.R), *TRAIN])[-1], "samples is a symbolic link"),
    ("predict: an output file links out",
     lambda c: (c.image("a.png", H, W), (c.root / "pred").mkdir(), (c.root / "pred" / "a_disp.npy").symlink_to(c.root / "x.npy"),
                ["predict", str(c.R), str(c.root / "in" / "a.png"), "--out", str(c.root / "pred")])[-1], "a_disp.npy"),
    # -- nothing finished is overwritten
    ("train --out on a finished run without last.pt", lambda c: ["train", "--data", str(c.S), "--out", str(c.R), *TRAIN],
     "already holds a finished run"),
    ("train --out on a started run (log.csv)",
     lambda c: ((c.root / "R2").mkdir(), (c.root / "R2" / "log.csv").write_text("epoch,step\n"),
                ["train", "--data", str(c.S), "--out", str(c.root / "R2"), *TRAIN])[-1], "already holds a started run"),
    ("train --resume with --overwrite", lambda c: ["train", "--resume", str(c.R), "--overwrite"], "--overwrite"),
    ("predict over an earlier prediction",
     lambda c: (c.image("a.png", H, W), (c.root / "pred").mkdir(), (c.root / "pred" / "a_disp.npy").write_bytes(b"old"),
                ["predict", str(c.R), str(c.root / "in" / "a.png"), "--out", str(c.root / "pred")])[-1], "--overwrite"),
    ("export over an earlier export",
     lambda c: ((c.root / "m.ts").write_bytes(b"old"), ["export", str(c.R), "--torchscript", str(c.root / "m.ts")])[1],
     "--overwrite"),
    # -- validate first, then change
    ("rectify --force with a zero-byte view", lambda c: ((c.S / "scenes" / "0002" / "pos1.png").write_bytes(b""),
                                                         ["rectify", str(c.S), "--force"])[1], "NOT OK"),
    ("rectify --force with a zero-byte view, no journal",
     lambda c: ((c.S / "scenes" / "0002" / "pos1.png").write_bytes(b""), (c.S / "journal.jsonl").unlink(),
                ["rectify", str(c.S), "--force"])[-1], "pos1.png: not a PNG file"),
    ("rectify --force with a view of another size, no journal",
     lambda c: (cv2.imwrite(str(c.S / "scenes" / "0001" / "pos0.png"), np.zeros((60, 80, 3), np.uint8)),
                (c.S / "journal.jsonl").unlink(), ["rectify", str(c.S), "--force"])[-1], "is 80x60 but rig.json is for 160x120"),
    # -- a journal that `session check` calls NOT OK is not used
    ("rectify --force on a duplicated id", lambda c: (c.duplicate(1, 1), ["rectify", str(c.S), "--force"])[1],
     "mbrig session check"),
    ("rectify on a duplicate id naming another scene's files", lambda c: (c.duplicate(1, 2), ["rectify", str(c.S)])[1],
     "NOT OK"),
    ("capture --resume on a duplicated id",
     lambda c: (c.duplicate(1, 1), ["capture", "scenes", *SIM, "--count", "5", "--resume", "--out", str(c.S)])[1],
     "mbrig session check"),
    ("train on a duplicated id", lambda c: (c.duplicate(0, 3), ["train", "--data", str(c.S), "--out", str(c.root / "R3"), *TRAIN])[1],
     "mbrig session check"),
    ("train on a view whose hash differs",
     lambda c: ((c.S / "scenes" / "0003" / "pos2.png").write_bytes(b"x"),
                ["train", "--data", str(c.S), "--out", str(c.root / "R3"), *TRAIN])[1], "hash"),
    # -- plausible bounds before allocation: rig.json
    ("rig.json K fx 1e308", lambda c: (c.rig(lambda d: _set(d, "K", 0, 0, 1e308)), ["rectify", str(c.S), "--force"])[1],
     "K: fx"),
    ("rig.json K as a string", lambda c: (c.rig(lambda d: _set(d, "K", 0, 0, "738")), ["rectify", str(c.S), "--force"])[1],
     "K: expected numbers, got '738'"),
    ("rig.json K_rect fx 1e300 (train)",
     lambda c: (c.rig(lambda d: _set(d, "K_rect", 0, 0, 1e300)), ["train", "--data", str(c.S), "--out", str(c.root / "R3"), *TRAIN])[1],
     "K_rect: fx"),
    ("rig.json rect_size 100000x100000",
     lambda c: (c.rig(lambda d: d.update(rect_size=[100000, 100000])), ["rectify", str(c.S), "--force"])[1], "rect_size"),
    ("rig.json principal point far outside",
     lambda c: (c.rig(lambda d: _set(d, "K", 0, 2, 5000.0)), ["rectify", str(c.S)])[1], "principal point"),
    ("rig.json fy 0.5 px", lambda c: (c.rig(lambda d: _set(d, "K", 1, 1, 0.5)), ["rectify", str(c.S)])[1], "fy"),
    ("rig.json baselines as strings",
     lambda c: (c.rig(lambda d: d.update(baselines_mm=["2", "10"])), ["rectify", str(c.S)])[1], "baselines_mm"),
    # -- board.toml
    ("board square_mm 100000", lambda c: ((c.root / "b.toml").write_text("square_mm = 100000\nmarker_mm = 15\n"),
                                          ["board", "make", "--spec", str(c.root / "b.toml"), "--out", str(c.root / "b.pdf")])[1],
     "square_mm"),
    ("board square_mm 0.01", lambda c: ((c.root / "b.toml").write_text("square_mm = 0.01\nmarker_mm = 0.005\n"),
                                        ["board", "make", "--spec", str(c.root / "b.toml"), "--out", str(c.root / "b.pdf")])[1],
     "square_mm"),
    ("board page beyond the raster bound",
     lambda c: ((c.root / "b.toml").write_text("squares_x = 20\nsquares_y = 15\nsquare_mm = 50\nmarker_mm = 30\n"),
                ["board", "make", "--spec", str(c.root / "b.toml"), "--out", str(c.root / "b.png"), "--dpi", "1200"])[1],
     "--dpi 1200"),
    ("board page wider than 2 m",
     lambda c: ((c.root / "b.toml").write_text("squares_x = 30\nsquares_y = 4\nsquare_mm = 100\nmarker_mm = 70\n"),
                ["board", "make", "--spec", str(c.root / "b.toml"), "--out", str(c.root / "b.pdf"), "--dpi", "72"])[1],
     "page"),
    ("board spec --square-mm 5000",
     lambda c: ["board", "spec", "--out", str(c.root / "b.toml"), "--square-mm", "5000", "--marker-mm", "15"], "square_mm"),
    # -- ports, sizes, kinds
    ("stage simulate --tcp 127.0.0.1:99999", lambda c: ["stage", "simulate", "--tcp", "127.0.0.1:99999"], "99999"),
    ("stage info --port socket://127.0.0.1:99999", lambda c: ["stage", "info", "--port", "socket://127.0.0.1:99999"], "--port"),
    ("capture --port socket://127.0.0.1:0", lambda c: ["capture", "scenes", "--port", "socket://127.0.0.1:0", "--count", "1",
                                                      "--out", str(c.root / "N")], "--port"),
    ("train --resume on another model's last.pt",
     lambda c: (save_checkpoint(c.R / "last.pt", {"kind": "train", "model": {}, "config": TrainConfig(
         model=ModelConfig(kind="multi", encoder="resnet18")).to_dict()}), (c.R / "split.json").write_text("{}"),
                ["train", "--resume", str(c.R)])[-1], "model.kind"),
    ("capture scenes --rig sim --width 0", lambda c: ["capture", "scenes", *SIM, "--width", "0", "--out", str(c.root / "N")],
     "--width 0"),
    ("capture scenes --rig sim --height -5", lambda c: ["capture", "scenes", *SIM, "--height", "-5", "--out", str(c.root / "N")],
     "--height -5"),
    ("capture scenes --rig sim --width 100000",
     lambda c: ["capture", "scenes", *SIM, "--width", "100000", "--out", str(c.root / "N")], "--width 100000"),
    ("predict a 1x1 image", lambda c: ["predict", str(c.R), str(c.image("t.png", 1, 1)), "--out", str(c.root / "p")], "1x1 px"),
    ("predict with a TorchScript export as the checkpoint",
     lambda c: (_torchscript(c.root / "m.ts"),
                ["predict", str(c.root / "m.ts"), str(c.image("a.png", H, W)), "--out", str(c.root / "p")])[1],
     "TorchScript export"),
    ("export --torchscript DIR", lambda c: ((c.root / "D").mkdir(), ["export", str(c.R), "--torchscript", str(c.root / "D")])[1],
     "a folder"),
    ("session check on a regular file", lambda c: ["session", "check", str(c.S / "rig.json")], "a file, not a session folder"),
    ("session info on a regular file", lambda c: ["session", "info", str(c.S / "rig.json")], "a file, not a session folder"),
    ("rectify on a regular file", lambda c: ["rectify", str(c.S / "rig.json")], "a file, not a session folder"),
    ("rectify --check on a regular file", lambda c: ["rectify", str(c.S / "rig.json"), "--check"], "a file, not a session folder"),
    ("calibrate stage on a regular file", lambda c: ["calibrate", "stage", str(c.S / "rig.json")],
     "a file, not a session folder"),
    # -- neighbours: flags out of range, missing inputs
    ("rectify --workers 0", lambda c: ["rectify", str(c.S), "--workers", "0"], "--workers"),
    ("capture intrinsics --count 0", lambda c: ["capture", "intrinsics", "--rig", "sim", "--count", "0", "--out", str(c.root / "N")],
     "--count"),
    ("capture --time-scale 0", lambda c: ["capture", "scenes", "--rig", "sim", "--time-scale", "0", "--count", "1",
                                          "--out", str(c.root / "N")], "--time-scale"),
    ("capture --approach-mm 99", lambda c: ["capture", "scenes", *SIM, "--approach-mm", "99", "--out", str(c.root / "N")],
     "--approach-mm"),
    ("capture --positions 0,2,700", lambda c: ["capture", "scenes", *SIM, "--positions", "0,2,700", "--out", str(c.root / "N")],
     "700"),
    ("board make --dpi 5000", lambda c: ((c.root / "b.toml").write_text("square_mm = 20\nmarker_mm = 15\n"),
                                         ["board", "make", "--spec", str(c.root / "b.toml"), "--out", str(c.root / "b.pdf"),
                                          "--dpi", "5000"])[1], "--dpi 5000"),
    ("predict --frames 0", lambda c: ["predict", str(c.R), "--camera", "0", "--frames", "0"], "--frames"),
    ("export without a format", lambda c: ["export", str(c.R)], "--onnx"),
    ("calibrate stage --alpha 2", lambda c: ["calibrate", "stage", str(c.S), "--alpha", "2"], "--alpha"),
    ("train --data a missing folder", lambda c: ["train", "--data", str(c.root / "nope"), "--out", str(c.root / "R3"), *TRAIN],
     "nope"),
    ("predict a missing checkpoint", lambda c: ["predict", str(c.root / "nope"), str(c.image("a.png", H, W))], "nope"),
    ("session check on a missing folder", lambda c: ["session", "check", str(c.root / "nope")], "nope"),
    ("calibrate intrinsics with no board anywhere",
     lambda c: ((c.root / "imgs").mkdir(), cv2.imwrite(str(c.root / "imgs" / "a.png"), np.zeros((H, W, 3), np.uint8)),
                ["calibrate", "intrinsics", str(c.root / "imgs")])[-1], "--board"),
]


def run_main(argv: list[str]) -> int:
    """``mbrig ARGV``'s exit status (an argument mistake exits through argparse)."""
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)


def check_case(base: dict[str, Path], tmp_path: Path, capsys, name: str, setup: Callable[[Ctx], list[str]],
               needle: str) -> None:
    """Run one case on copies of the session and run: it must hold (see the module docstring)."""
    ctx = Ctx(tmp_path)
    shutil.copytree(base["session"], ctx.S, symlinks=True)
    shutil.copytree(base["run"], ctx.R, symlinks=True)
    argv = setup(ctx)
    capsys.readouterr()
    before = _tree(tmp_path)
    rc = run_main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0, (name, argv)
    assert 1 <= len(err) <= 2 and not any("Traceback" in e for e in err), err
    assert "unrecognized arguments" not in err[-1], err  # a case must reach the flag it names
    assert needle in err[-1], (needle, err)
    assert _tree(tmp_path) == before, "a refused command wrote or changed something"
    if ctx.out.is_dir():
        assert [p.name for p in ctx.out.iterdir()] == ["L.png"] and (ctx.out / "L.png").read_bytes() == b"foreign"


@pytest.mark.timeout(120)
@pytest.mark.parametrize("name, setup, needle", CASES, ids=[c[0] for c in CASES])
def test_a_bad_input_holds(base, tmp_path, capsys, name, setup, needle):
    check_case(base, tmp_path, capsys, name, setup, needle)
