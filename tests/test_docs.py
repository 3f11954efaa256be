"""The documentation a user has: every link in README.md and docs/ resolves (files and
#anchors), and nothing points outside the repository."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def _anchors(page: Path) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to hyphens."""
    out = set()
    for line in page.read_text(encoding="utf-8").splitlines():
        m = re.match(r"#+\s+(.*)", line)
        if m:
            text = re.sub(r"[`*]", "", m.group(1)).strip().lower()
            out.add(re.sub(r"[^\w\- ]", "", text).replace(" ", "-"))
    return out


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_links_resolve(page):
    text = page.read_text(encoding="utf-8")
    links = LINK.findall(text)
    assert links or page.name != "README.md"
    for target in links:
        if re.match(r"[a-z]+://", target):
            continue
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        assert dest.is_file(), f"{page.name}: link to {target}: no such file"
        assert ROOT in dest.parents or dest == ROOT, f"{page.name}: link to {target} leaves the repository"
        if anchor and dest.suffix == ".md":
            assert anchor in _anchors(dest), f"{page.name}: link to {target}: no heading with that anchor in {dest.name}"


def test_readme_links_the_docs():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    for name in ("frames.md", "formats.md", "real-cell.md"):
        assert f"(docs/{name})" in text


def test_nothing_points_outside_the_repository():
    files = PAGES + sorted((ROOT / "pbd_robot").rglob("*.py"))
    for f in files:
        text = f.read_text(encoding="utf-8")
        for bad in ("../shared", "DESIGN.md"):
            assert bad not in text, f"{f.relative_to(ROOT)} mentions {bad}: the reader has no such file"
