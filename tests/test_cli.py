"""The `mbrig` command: help for every subcommand, one-line errors."""

from __future__ import annotations

import subprocess
import sys

import pytest

from mbrig.tools.cli import COMMANDS, _load, main


def test_top_level_help_lists_commands(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "example" in out
    for name in COMMANDS:
        if _load(name) is not None:
            assert name in out


@pytest.mark.parametrize("name", [n for n in COMMANDS if _load(n) is not None])
def test_every_command_has_help_with_example(name, capsys):
    with pytest.raises(SystemExit) as exc:
        main([name, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "example" in out.lower(), f"`mbrig {name} --help` shows no example"


def test_console_script_runs():
    out = subprocess.run([sys.executable, "-m", "mbrig", "--version"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0
    assert out.stdout.startswith("mbrig ")


def test_a_command_loads_only_its_own_module():
    """`mbrig stage ...` imports the stage command's module only (no torch, no training code);
    build_parser("all") registers every command's arguments."""
    code = ("import sys; from mbrig.tools.cli import build_parser; build_parser('stage'); "
            "print(sorted(m for m in sys.modules if m.startswith('mbrig.tools.cmd_')), 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "['mbrig.tools.cmd_stage'] False"
    from mbrig.tools.cli import build_parser, command_of

    assert command_of(["--debug", "-v", "train", "--data", "x"]) == "train" and command_of(["--help"]) is None
    args = build_parser("all").parse_args(["stage", "move", "10", "--port", "socket://127.0.0.1:1"])
    assert args.command == "stage" and callable(args._run)


def test_help_does_not_import_torch():
    """`mbrig --help` stays fast: no subcommand imports torch just to build its parser."""
    code = "import sys; from mbrig.tools.cli import build_parser; build_parser(); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


from mbrig.tools import bench as _bench  # noqa: E402


@pytest.mark.parametrize("name", _bench.available())
def test_every_benchmark_has_help_with_example(name, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["bench", name, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "example" in out.lower(), f"`mbrig bench {name} --help` shows no example"
    assert _bench.summary(name), f"bench_{name}.py has no HELP string"


def test_unknown_benchmark_is_one_line(capsys):
    assert main(["bench", "nosuch"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no benchmark" in err


def test_unwritable_output_is_one_line_not_a_traceback(tmp_path, capsys):
    """An --out below a plain file (as for a read-only or full disk) is one line, exit 1."""
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    out = blocker / "board.toml"
    code = main(["board", "spec", "--out", str(out), "--squares-x", "5", "--squares-y", "4",
                 "--square-mm", "20", "--marker-mm", "15"])
    err = capsys.readouterr().err
    assert code == 1
    assert err.count("\n") == 1 and err.startswith("mbrig: error: ") and "Traceback" not in err
    assert str(blocker) in err


def test_opencv_warnings_are_quiet_unless_debug(tmp_path):
    """A camera that does not open prints mbrig's one line, not OpenCV's [ WARN ] lines too."""
    import os

    board = tmp_path / "board.toml"
    assert main(["board", "spec", "--out", str(board), "--squares-x", "5", "--squares-y", "4",
                 "--square-mm", "20", "--marker-mm", "15"]) == 0
    code = ("import sys; from mbrig.tools.cli import main; sys.exit(main(['capture', 'intrinsics', '--out', "
            "sys.argv[1], '--board', sys.argv[2], '--camera', '7']))")
    env = {k: v for k, v in os.environ.items() if k != "OPENCV_LOG_LEVEL"}
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "S"), str(board)],
                         capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 2, out.stderr
    assert out.stderr.count("\n") == 1 and out.stderr.startswith("mbrig: error: camera 7"), out.stderr


@pytest.mark.parametrize("argv", [["train", "--size", "abc"], ["stage", "move", "--port", "x"], ["nosuch"]])
def test_argument_mistakes_are_one_line(argv, capsys):
    """argparse's own errors print one line naming the command's help, not the whole usage."""
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "error: " in err and "--help" in err, err


def test_board_pdf_embeds_the_board_unresampled_and_dpi_is_bounded(tmp_path, capsys):
    """The PDF carries the board raster as rendered (whole pixels per square, no resampling to the
    page's dpi, which cost GBs at high dpi); --dpi above 1200 is refused in one line."""
    import re

    spec = tmp_path / "board.toml"
    assert main(["board", "spec", "--out", str(spec), "--squares-x", "5", "--squares-y", "4",
                 "--square-mm", "20", "--marker-mm", "15"]) == 0
    pdf = tmp_path / "b.pdf"
    assert main(["board", "make", "--spec", str(spec), "--out", str(pdf), "--dpi", "120"]) == 0
    px = round(20 / 25.4 * 120)  # pixels per square at 120 dpi
    sizes = {(int(w), int(h)) for w, h in re.findall(rb"/Subtype /Image /Width (\d+) /Height (\d+)", pdf.read_bytes())}
    assert (5 * px, 4 * px) in sizes, sizes
    capsys.readouterr()
    assert main(["board", "make", "--spec", str(spec), "--out", str(tmp_path / "c.pdf"), "--dpi", "2400"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--dpi 2400" in err


def test_board_detect_takes_a_folder(tmp_path, capsys):
    spec = tmp_path / "board.toml"
    assert main(["board", "spec", "--out", str(spec), "--squares-x", "5", "--squares-y", "4",
                 "--square-mm", "20", "--marker-mm", "15"]) == 0
    pages = tmp_path / "pages"
    assert main(["board", "make", "--spec", str(spec), "--out", str(pages / "b.png"), "--dpi", "120"]) == 0
    capsys.readouterr()
    assert main(["board", "detect", "--spec", str(spec), str(pages)]) == 0
    out = capsys.readouterr().out
    assert "b.png: " in out and "board found in 1 of 1 images" in out
