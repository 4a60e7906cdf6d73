"""The documentation names only what exists, and its generated pages are what the code gives now."""

from __future__ import annotations

import re
from functools import cache
from pathlib import Path

from docs.generate import PAGES, stale_pages

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
README = ROOT / "README.md"
#: The folders a path in the docs may start from (the package folders also as installed: `transports/base.py`).
TOP = ("daemon", "planners", "protocol", "web", "tests", "bench", "examples", "firmware", "systemd", "docs")
PACKAGES = ("daemon", "planners", "protocol", "web")
FILE = re.compile(r"`([\w./-]+\.(?:py|toml|md|cpp|h|ino|sh|txt|conf|service|socket|json|js|html|css|png))`")
PATH = re.compile(r"`((?:" + "|".join(TOP) + r")/[\w./-]*)`")
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


def pages() -> list[Path]:
    return sorted(DOCS.rglob("*.md"))


def exists(name: str) -> bool:
    """A path from the repository's top, or from a package folder; a bare file name anywhere in the tree."""
    if "/" not in name:
        return (ROOT / name).exists() or any(True for top in TOP for _ in (ROOT / top).rglob(name))
    return any((base / name).exists() for base in [ROOT, *(ROOT / p for p in PACKAGES)])


def test_the_generated_pages_are_what_the_code_gives() -> None:
    assert set(PAGES) == {"reference/settings.md", "reference/protocol.md"}
    assert stale_pages() == [], "run `python -m docs.generate` and commit the pages"


def test_the_overview_names_only_files_that_exist() -> None:
    text = (DOCS / "overview.md").read_text(encoding="utf-8")
    named = set(FILE.findall(text)) | set(PATH.findall(text))
    assert len(named) > 100  # the directory layout names every module
    missing = sorted(name for name in named if not exists(name))
    assert missing == []


def _defines(path: Path, name: str) -> bool:
    """``name`` is defined in the file (def or class) or imported into it."""
    source = path.read_text(encoding="utf-8")
    return re.search(rf"^\s*(?:async\s+)?(?:def|class)\s+{re.escape(name)}\b", source, re.M) is not None or \
        re.search(rf"^\s*from\s+\S+\s+import\s+[^\n]*\b{re.escape(name)}\b", source, re.M) is not None


@cache
def _homes(cls: str) -> list[Path]:
    """The modules that define class ``cls``."""
    return [path for package in PACKAGES for path in (ROOT / package).rglob("*.py")
            if re.search(rf"^class\s+{re.escape(cls)}\b", path.read_text(encoding="utf-8"), re.M)]


def _call_exists(current: Path, call: str) -> bool:
    """``f`` is defined in (or imported into) the file on its line; ``Cls.method`` is a method of a class
    defined somewhere in the packages."""
    if "." not in call:
        return _defines(current, call)
    cls, method = call.split(".")
    return any(_defines(home, method) for home in _homes(cls))


def test_every_call_in_the_overviews_chains_exists_where_it_says() -> None:
    text = (DOCS / "overview.md").read_text(encoding="utf-8")
    chains = re.findall(r"^```\n(.*?)^```", text, re.M | re.S)
    assert len(chains) == 3  # a tick, a command, a load
    calls: list[tuple[Path, str]] = []
    for chain in chains:
        current: Path | None = None
        for line in chain.splitlines():
            found = re.search(r"\b((?:daemon|planners|protocol)/[\w/]+\.py)\b", line)
            if found:
                current = ROOT / found.group(1)
                assert current.exists(), found.group(1)
                line = line[found.end():]
            assert current is not None
            calls += [(current, call) for call in re.findall(r"\b([A-Za-z_][\w.]*)\(", line.split(":")[0])]
    assert len(calls) > 40
    missing = [f"{path.relative_to(ROOT)}: {call}" for path, call in calls if not _call_exists(path, call)]
    assert missing == []


def test_every_path_the_docs_name_exists() -> None:
    missing = []
    for page in [README, *pages()]:
        for name in PATH.findall(page.read_text(encoding="utf-8")):
            if not exists(name.rstrip("/")):
                missing.append(f"{page.relative_to(ROOT)}: {name}")
    assert missing == []


def test_the_readme_is_a_landing_page_whose_links_lead_somewhere() -> None:
    text = README.read_text(encoding="utf-8")
    assert len(text.splitlines()) <= 250
    targets = LINK.findall(text)
    assert sum(target.startswith("docs/") for target in targets) >= 10
    missing = [t for t in targets if "://" not in t and not (ROOT / t).exists()]
    assert missing == []
