"""The docs as a reader meets them: every relative link resolves, and every flag a
command's --help lists is documented.

Links: each `[text](target)` in README.md and docs/*.md whose target is not a URL
must name an existing file (relative to the page), and a `#anchor` must match a
heading of that file, slugged as GitHub does.  Flags: `--help` of simulate,
analyze, render, sweep and scripts/reproduce.py, run as a user runs them; every
`--flag` it prints must appear somewhere in README.md or docs/.
"""
import os
import re
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAGES = [os.path.join(ROOT, "README.md")] + sorted(
    os.path.join(ROOT, "docs", name) for name in os.listdir(os.path.join(ROOT, "docs"))
    if name.endswith(".md"))

LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^```.*?^```", re.M | re.S)
HEADING = re.compile(r"^#{1,6} +(.+?) *$", re.M)
FLAG = re.compile(r"(?<![\w-])(--[a-z][a-z0-9-]*)")

COMMANDS = {
    "simulate": [sys.executable, "-m", "taichi_slides.simulate", "--help"],
    "analyze": [sys.executable, "-m", "taichi_slides.analyze", "--help"],
    "render": [sys.executable, "-m", "taichi_slides.render", "--help"],
    "sweep": [sys.executable, "-m", "taichi_slides.sweep", "--help"],
    "reproduce": [sys.executable, os.path.join(ROOT, "scripts", "reproduce.py"), "--help"],
}


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[`*_]", "", heading).strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(path: str) -> set[str]:
    with open(path, encoding="utf-8") as f:
        text = FENCE.sub("", f.read())
    return {slug(h) for h in HEADING.findall(text)}


def links(path: str) -> list[str]:
    with open(path, encoding="utf-8") as f:
        text = FENCE.sub("", f.read())
    return [t for t in LINK.findall(text) if not re.match(r"[a-z]+://|mailto:", t)]


def test_pages_exist():
    names = {os.path.basename(p) for p in PAGES}
    for page in ("MODEL.md", "cli.md", "file-format.md", "analysis.md", "reproducing.md",
                 "sweeps.md", "performance.md", "reliability.md", "gpu.md", "api.md"):
        assert page in names, page


@pytest.mark.parametrize("page", PAGES, ids=lambda p: os.path.relpath(p, ROOT))
def test_relative_links_resolve(page):
    broken = []
    for target in links(page):
        path, _, anchor = target.partition("#")
        file = os.path.normpath(os.path.join(os.path.dirname(page), path)) if path else page
        if not os.path.exists(file):
            broken.append(f"{target}: no file {os.path.relpath(file, ROOT)}")
        elif anchor and file.endswith(".md") and anchor not in anchors(file):
            broken.append(f"{target}: no heading #{anchor} in {os.path.relpath(file, ROOT)}")
    assert not broken, broken


def test_slug_rule():
    assert slug("Interruption and resume") == "interruption-and-resume"
    assert slug("The run file (HDF5, format 2)") == "the-run-file-hdf5-format-2"
    assert slug("`analyze --fss`: local exponents") == "analyze---fss-local-exponents"


def test_readme_is_short():
    with open(os.path.join(ROOT, "README.md"), encoding="utf-8") as f:
        assert len(f.read().splitlines()) <= 250


def documented_flags() -> set[str]:
    found = set()
    for page in PAGES:
        with open(page, encoding="utf-8") as f:
            found.update(FLAG.findall(f.read()))
    return found


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_help_flag_is_documented(command):
    out = subprocess.run(COMMANDS[command], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    flags = set(FLAG.findall(out.stdout)) - {"--help"}
    assert len(flags) >= 3, out.stdout  # the parser really printed its options
    missing = sorted(flags - documented_flags())
    assert not missing, f"{command} --help lists flags no page documents: {missing}"
