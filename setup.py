"""The package layout, derived in one place: the design card keeps capture/, calibrate/, train/,
tools/ and sim/ at the top of the repository, and they install as subpackages of one ``mbrig``
package. Every folder with an ``__init__.py`` under a root is a package, so a new subfolder is
never left out of a non-editable install (tests/test_packaging.py builds a wheel and checks it).
Everything else is in pyproject.toml."""

from pathlib import Path

from setuptools import setup

#: installed package -> folder of the repository
ROOTS = {"mbrig": "mbrig", "mbrig.calibrate": "calibrate", "mbrig.capture": "capture", "mbrig.sim": "sim",
         "mbrig.train": "train", "mbrig.tools": "tools"}


def packages() -> list[str]:
    here = Path(__file__).resolve().parent
    found = []
    for pkg, folder in ROOTS.items():
        for init in sorted((here / folder).rglob("__init__.py")):
            rel = init.parent.relative_to(here / folder)
            found.append(".".join((pkg, *rel.parts)))
    return found


setup(package_dir=ROOTS, packages=packages())
