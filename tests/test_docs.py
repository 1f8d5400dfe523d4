"""The documents: a README that is a manual, no work-session labels outside the changelog, and
links that lead somewhere."""
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SESSION_LABEL = re.compile(r"\bstops? \d+\b|\bstop-\d+\b", re.IGNORECASE)


def _documents() -> list[Path]:
    out = subprocess.run(["git", "ls-files", "*.md"], cwd=ROOT, capture_output=True, text=True)
    files = [ROOT / p for p in out.stdout.split()] if out.returncode == 0 else []
    return files or sorted(p for p in ROOT.rglob("*.md") if "node_modules" not in p.parts and ".venv" not in p.parts)


def _slug(heading: str) -> str:
    """GitHub's anchor for a heading."""
    s = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return s.replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    text, fence, out = path.read_text(), False, set()
    for line in text.splitlines():
        if line.startswith("```"):
            fence = not fence
        elif not fence and (m := re.match(r"#+ (.*)", line)):
            out.add(_slug(m.group(1)))
    return out


def test_the_readme_is_a_manual_of_at_most_300_lines():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 300
    for part in ("## Install", "## The two commands", "## A quick tour", "## Where the paper lives", "## Status"):
        assert part in text


def test_no_document_but_the_changelog_carries_work_session_labels():
    docs = _documents()
    assert ROOT / "README.md" in docs and ROOT / "docs" / "changelog.md" in docs
    found = [f"{p.relative_to(ROOT)}:{i}: {line.strip()}"
             for p in docs if p.name != "changelog.md"
             for i, line in enumerate(p.read_text().splitlines(), 1) if SESSION_LABEL.search(line)]
    assert not found, "\n".join(found)


@pytest.mark.parametrize("label", ["since stop 23", "Stop 21: the graft", "(stop-4)", "stops 23 and 24"])
def test_the_label_pattern_catches_what_it_is_for(label):
    assert SESSION_LABEL.search(label)
    assert not SESSION_LABEL.search("Ctrl+C stops with one line; the rounds stop at T = 4")


def test_every_relative_link_and_anchor_resolves():
    broken, checked = [], 0
    for doc in _documents():
        text = re.sub(r"```.*?```", "", doc.read_text(), flags=re.S)
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+:", target):
                continue
            checked += 1
            file_part, _, anchor = target.partition("#")
            dest = (doc.parent / file_part).resolve() if file_part else doc
            if not dest.exists():
                broken.append(f"{doc.relative_to(ROOT)}: {target}")
            elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
                broken.append(f"{doc.relative_to(ROOT)}: {target} (no such heading)")
    assert checked >= 10 and not broken, "\n".join(broken)
