"""Every relative link of the README and docs/ names a file of the repository (the clone stands alone)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\]\(([^)\s]+)\)")


@pytest.mark.parametrize("page", PAGES, ids=[str(p.relative_to(ROOT)) for p in PAGES])
def test_every_relative_link_resolves(page):
    missing = []
    for target in LINK.findall(page.read_text()):
        if re.match(r"^[a-z]+:", target) or target.startswith("#"):
            continue  # web addresses and anchors on the same page
        path = (page.parent / target.split("#")[0]).resolve()
        if not path.exists():
            missing.append(target)
    assert not missing, f"{page.relative_to(ROOT)} links to files that are not in the repository: {missing}"


def test_docs_stay_a_reference_of_at_most_110k_characters():
    """docs/ says what the code computes (issue 33's bound): a page that grows past it is narrative, not reference."""
    sizes = {page.name: len(page.read_text(encoding="utf-8")) for page in (ROOT / "docs").glob("*.md")}
    assert sum(sizes.values()) <= 110_000, sorted(sizes.items(), key=lambda item: -item[1])[:4]
