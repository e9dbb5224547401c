"""Every relative link and image in README.md, notebooks/README.md and docs/*.md resolves: the
file exists, and an #anchor into a markdown file names one of its headings (GitHub's slugs)."""
import glob
import os
import re

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAGES = sorted([os.path.join(ROOT, "README.md"), os.path.join(ROOT, "notebooks", "README.md")]
               + glob.glob(os.path.join(ROOT, "docs", "*.md")))
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def without_code(text: str) -> str:
    """The text with fenced code blocks and inline code spans removed (links there are not links)."""
    text = re.sub(r"```.*?```", "", text, flags=re.S)
    return re.sub(r"`[^`\n]*`", "", text)


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[`*_]{2,}|`", "", heading.strip()).lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(path: str) -> set[str]:
    seen, out = {}, set()
    with open(path) as f:
        text = re.sub(r"```.*?```", "", f.read(), flags=re.S)
    for line in text.splitlines():
        m = re.match(r"#{1,6} (.+)", line)
        if m:
            s = slug(m.group(1))
            out.add(s if s not in seen else f"{s}-{seen[s]}")
            seen[s] = seen.get(s, 0) + 1
    return out


def links(path: str) -> list[str]:
    with open(path) as f:
        return [t for t in LINK.findall(without_code(f.read())) if not re.match(r"[a-z]+:", t)]


def test_the_slug_is_githubs():
    assert slug("History window K (paper: K = 8 / 16 / 24)") == "history-window-k-paper-k--8--16--24"
    assert slug("q_psi perception error after pretraining") == "q_psi-perception-error-after-pretraining"
    assert slug("The model (`intentvla_mini.py`)") == "the-model-intentvla_minipy"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: os.path.relpath(p, ROOT))
def test_every_relative_link_resolves(page):
    found = links(page)
    assert found or page.endswith("design_notes.md"), "a page with no links at all"
    for target in found:
        file, _, anchor = target.partition("#")
        path = os.path.normpath(os.path.join(os.path.dirname(page), file)) if file else page
        assert os.path.exists(path), (os.path.relpath(page, ROOT), target)
        if anchor and path.endswith(".md"):
            assert anchor in anchors(path), (os.path.relpath(page, ROOT), target, sorted(anchors(path)))


def test_every_docs_page_is_linked_from_the_readme_and_says_what_it_answers():
    readme = open(os.path.join(ROOT, "README.md")).read()
    for page in glob.glob(os.path.join(ROOT, "docs", "*.md")):
        name = os.path.basename(page)
        lines = [line for line in open(page).read().splitlines() if line.strip()]
        assert lines[0].startswith("# "), name
        if name == "results_tables.md":  # generated; results.md links it
            continue
        assert f"docs/{name}" in readme or name == "noise.md", name
        assert lines[1].startswith("*") or lines[1].startswith("Written by"), (name, lines[1])
