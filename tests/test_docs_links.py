"""Every relative link in README.md and docs/**/*.md names a file or folder of the repository.

Markdown links and images (``[text](target)``, ``![alt](target)``) outside code are checked;
web addresses (``http:``, ``https:``, ``mailto:``) and in-page anchors (``#...``) are not. A
target is resolved from the folder of the file that links to it, without its ``#anchor``.
"""

from __future__ import annotations

import re
from pathlib import Path
from urllib.parse import unquote

import pytest

ROOT = Path(__file__).resolve().parents[1]

_FENCE = re.compile(r"^\s*(```|~~~)")
_INLINE_CODE = re.compile(r"(`+)(?:(?!\1).)+?\1")
_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\[\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_EXTERNAL = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")


def _doc_files() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]


def relative_links(text: str) -> list[tuple[int, str]]:
    """(line number, target) of each relative link outside fenced and inline code."""
    found = []
    in_fence = False
    for number, line in enumerate(text.splitlines(), 1):
        if _FENCE.match(line):
            in_fence = not in_fence
            continue
        if in_fence:
            continue
        for match in _LINK.finditer(_INLINE_CODE.sub("", line)):
            target = match.group(1)
            if target.startswith("#") or _EXTERNAL.match(target):
                continue
            found.append((number, target))
    return found


def test_the_link_parser_finds_links_and_images_outside_code():
    text = "\n".join([
        "see [a](docs/a.md#part) and ![pic](img/p.png), not [web](https://x.org) or [here](#top)",
        "`[in code](nope.md)` [b](b.md \"title\")",
        "```",
        "[fenced](nope.md)",
        "```",
    ])
    assert relative_links(text) == [(1, "docs/a.md#part"), (1, "img/p.png"), (2, "b.md")]


@pytest.mark.parametrize("doc", _doc_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves_to_a_file_in_the_repository(doc: Path):
    missing = []
    for number, target in relative_links(doc.read_text(encoding="utf-8")):
        path = unquote(target.split("#", 1)[0])
        if not path:
            continue
        resolved = (doc.parent / path).resolve()
        if not resolved.exists() or ROOT not in (resolved, *resolved.parents):
            missing.append(f"{doc.relative_to(ROOT)}:{number}: {target}")
    assert not missing, "links to nothing in the repository:\n" + "\n".join(missing)


def test_the_readme_stays_a_newcomers_page():
    """The README is for a newcomer (under 12 KB, its walk-through first); figures and logs live in docs/bench."""
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert len(readme.encode("utf-8")) < 12 * 1000, "README.md over 12 KB: move detail into docs/"
    assert readme.index("## Quickstart") < readme.index("## Headline figures")
