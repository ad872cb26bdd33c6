"""The README and the experiment pages link to result files by relative path; a result directory
renamed or a page moved must not leave a newcomer with a dead link."""

from __future__ import annotations

import pathlib
import re
import urllib.parse

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md"] + sorted((ROOT / "experiments").rglob("*.md"))
LINK = re.compile(r"\]\(([^)\s]+)\)")  # [text](target): markdown links and images


def github_slug(heading: str) -> str:
    """The anchor GitHub gives a heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(page: pathlib.Path) -> set[str]:
    return {github_slug(m.group(1)) for m in re.finditer(r"^#+ (.+)$", page.read_text(), re.M)}


def test_slug_of_a_heading():
    assert github_slug("What blocks the target, and what is untried") == "what-blocks-the-target-and-what-is-untried"
    assert github_slug("Stage 1: pre-training (`--stage pretrain`)") == "stage-1-pre-training---stage-pretrain"


@pytest.mark.parametrize("page", PAGES, ids=[str(p.relative_to(ROOT)) for p in PAGES])
def test_relative_links_resolve(page):
    dead = []
    for m in LINK.finditer(page.read_text()):
        target = m.group(1)
        if re.match(r"[a-z]+:", target):  # http(s):, mailto:
            continue
        path, _, anchor = target.partition("#")
        dest = (page.parent / urllib.parse.unquote(path)) if path else page
        if not dest.exists():
            dead.append(target)
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            dead.append(target + " (no such heading)")
    assert not dead, f"{page.relative_to(ROOT)}: dead links {dead}"
