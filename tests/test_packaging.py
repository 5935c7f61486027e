"""A wheel built from the tree holds every module of the tree and imports each one from the
installed copy (not from the repository), with the packages derived in one place (setup.py)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

#: several seconds or more in all: left out of `make test-fast`
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {"mbrig": "mbrig", "calibrate": "mbrig.calibrate", "capture": "mbrig.capture", "sim": "mbrig.sim",
           "train": "mbrig.train", "tools": "mbrig.tools"}


def _tree_modules() -> set[str]:
    mods = set()
    for folder, pkg in FOLDERS.items():
        for py in (ROOT / folder).rglob("*.py"):
            rel = py.relative_to(ROOT / folder).with_suffix("")
            parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
            mods.add(".".join((pkg, *parts)))
    return mods



@pytest.mark.timeout(300)
def test_a_built_wheel_holds_and_imports_every_module_of_the_tree(tmp_path):
    src = tmp_path / "src"  # a copy, so that the build leaves nothing in the repository
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".git", ".venv", "tests", "docs", "build", "*.egg-info",
                                                             "__pycache__", "out", "runs", "demo-out"))
    assert "packages = [" not in (src / "pyproject.toml").read_text(encoding="utf-8")  # no hand-kept list
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w",
                    str(tmp_path / "dist"), str(src)], check=True, cwd=tmp_path)
    (wheel,) = (tmp_path / "dist").glob("mbrig-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    in_wheel = {n[:-3].replace("/", ".").removesuffix(".__init__") for n in names if n.endswith(".py")}
    tree = _tree_modules()
    assert tree - in_wheel == set(), "modules of the tree missing from the wheel"
    assert "mbrig/tools/gpu_check.sh" in names and "mbrig/tools/gpu_check_part.sh" in names
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-index", "--target", str(target),
                    str(wheel)], check=True, cwd=tmp_path)
    # import each module from the installed copy only: the repository root off sys.path (-P), the copy first
    code = ("import importlib, sys, mbrig\n"
            f"assert mbrig.__file__.startswith({str(target)!r}), mbrig.__file__\n"
            "bad = []\n"
            "for name in sys.argv[1:]:\n"
            "    try:\n"
            "        m = importlib.import_module(name)\n"
            f"        assert m.__file__.startswith({str(target)!r}), m.__file__\n"
            "    except Exception as exc:\n"
            "        bad.append(f'{name}: {exc!r}')\n"
            "print('\\n'.join(bad)); sys.exit(1 if bad else 0)\n")
    env = {**os.environ, "PYTHONPATH": str(target), "PYTHONSAFEPATH": "1"}
    mods = sorted(m for m in tree if not m.endswith("__main__"))
    out = subprocess.run([sys.executable, "-P", "-c", code, *mods], env=env, cwd=tmp_path, capture_output=True,
                         text=True)
    assert out.returncode == 0, out.stdout + out.stderr
