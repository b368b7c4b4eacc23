"""The README stays short and every link in it and in docs/ leads somewhere: a file that
exists, and a heading of it where the link names one (GitHub's anchors)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from tests.conftest import REPO

pytestmark = pytest.mark.concurrent
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"(?ms)^```.*?^```")


def _anchor(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = heading.strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def _documents() -> list[Path]:
    return [REPO / "README.md", *sorted((REPO / "docs").glob("*.md")),
            *sorted(REPO.glob("*/README.md"))]


def test_the_readme_reads_in_minutes() -> None:
    assert len((REPO / "README.md").read_text().splitlines()) <= 250


@pytest.mark.parametrize("doc", _documents(), ids=lambda p: str(p.relative_to(REPO)))
def test_every_link_resolves(doc: Path) -> None:
    text = FENCE.sub("", doc.read_text())
    checked = 0
    for target in LINK.findall(text):
        if target.startswith(("http://", "https://", "mailto:")):
            continue
        path, _, anchor = target.partition("#")
        dest = (doc.parent / path).resolve() if path else doc
        assert dest.exists(), f"{doc.name}: {target} (no {dest})"
        if anchor:
            headings = re.findall(r"(?m)^#+ (.+)$", FENCE.sub("", dest.read_text()))
            assert anchor in {_anchor(h) for h in headings}, f"{doc.name}: {target}"
        checked += 1
    if doc.name == "README.md" and doc.parent == REPO:
        assert checked >= 13  # the documentation table at least


def test_the_anchor_rule_by_hand() -> None:
    assert _anchor("PX4 v1.15 and later (uXRCE-DDS)") == "px4-v115-and-later-uxrce-dds"
    assert _anchor("Plant and estimation") == "plant-and-estimation"
