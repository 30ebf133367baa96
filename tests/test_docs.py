"""The README stays a short front page and the MkDocs site it points to is whole.

`.ci/run` builds the site with `mkdocs build --strict` (broken links and anchors fail there); these
checks are the cheap ones that need no mkdocs: the README's length, and that the pages the nav and the
README name exist.
"""

import re
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent
README_MAX_LINES = 150  # issue 20: the front page, everything else in docs/


def nav_pages(nav) -> list[str]:
    """Every page path in an mkdocs nav (nested lists and one-key mappings)."""
    pages = []
    for item in nav:
        value = next(iter(item.values())) if isinstance(item, dict) else item
        pages.extend(nav_pages(value) if isinstance(value, list) else [value])
    return pages


def test_readme_is_under_150_lines():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) < README_MAX_LINES, f"README.md has {len(lines)} lines: move detail to docs/"


def test_every_page_in_the_nav_exists():
    config = yaml.safe_load((ROOT / "mkdocs.yml").read_text())
    assert config["theme"]["name"] == "material"
    docs = ROOT / config.get("docs_dir", "docs")
    pages = nav_pages(config["nav"])
    assert "index.md" in pages
    missing = [p for p in pages if not (docs / p).is_file()]
    assert not missing, f"pages in mkdocs.yml's nav without a file: {missing}"
    unlisted = sorted(str(p.relative_to(docs)) for p in docs.rglob("*.md") if str(p.relative_to(docs)) not in pages)
    assert not unlisted, f"pages in docs/ that the nav does not list: {unlisted}"


def test_the_readmes_links_to_docs_exist():
    links = re.findall(r"\]\((docs/[^)#]+)", (ROOT / "README.md").read_text())
    assert links, "the README links no docs page"
    missing = [link for link in links if not (ROOT / link).is_file()]
    assert not missing, f"README links to missing pages: {missing}"
