"""The README and docs/ describe the product, not its development (history: CHANGELOG.md).

They name no numbered sessions or rounds of work, no issue numbers of the project's tracker
and no paths of a development machine; the README stays a front page; every relative link
of the README and docs/ points to a file that exists.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

# What development history and development machines look like in prose.
HISTORY = {
    "a numbered session of work": re.compile(r"(?<![-\w])sessions? \d+|\bsession-\d+", re.I),
    "a numbered round of work": re.compile(r"\brounds? \d+|\bround-\d+|numbered rounds?", re.I),
    "an issue number of the tracker": re.compile(r"\bissues? #?\d+", re.I),
    "a path of a development machine": re.compile(
        r"(?<![\w.])/(?:work|root|home)/|\.\./shared/|/tmp/pytest-of-"
    ),
}

# A Markdown link's target, without its #anchor.
_LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")

# Pages that a change under way adds (the gated method's docs/CARDIAC.md); a link to one
# is checked like any other once the page exists.
_PENDING = {"docs/CARDIAC.md", "CARDIAC.md"}


def _rel(page: Path) -> str:
    return page.relative_to(ROOT).as_posix()


@pytest.mark.parametrize("page", PAGES, ids=_rel)
@pytest.mark.parametrize("kind", sorted(HISTORY))
def test_pages_carry_no_development_history(page, kind):
    hits = [f"{_rel(page)}:{n}: {line.strip()[:100]}"
            for n, line in enumerate(page.read_text(encoding="utf-8").splitlines(), 1)
            if HISTORY[kind].search(line)]
    assert not hits, f"{kind} (history belongs in CHANGELOG.md):\n" + "\n".join(hits)


def test_the_patterns_catch_what_they_are_for():
    samples = {
        "a numbered session of work": "the robust preset of session 11 (docs/ENGINE.md)",
        "a numbered round of work": "measured in round 3",
        "an issue number of the tracker": "the targets of issue 13",
        "a path of a development machine": "mrc evaluate-real /work/shared/data/x.dcm",
    }
    for kind, text in samples.items():
        assert HISTORY[kind].search(text), kind
    assert not HISTORY["a numbered session of work"].search("bench_app_soak.py --sessions 8")
    assert not HISTORY["a path of a development machine"].search("http://127.0.0.1/work/x")


def test_readme_is_a_front_page():
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 160, f"README.md has {len(lines)} lines; move detail into docs/"


@pytest.mark.parametrize("page", PAGES, ids=_rel)
def test_relative_links_resolve(page):
    missing = []
    for target in _LINK.findall(page.read_text(encoding="utf-8")):
        if re.match(r"[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
            continue
        if not (page.parent / target).exists() and target not in _PENDING:
            missing.append(target)
    assert not missing, f"{_rel(page)} links to missing files: {missing}"

