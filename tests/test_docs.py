"""The documentation's links: every relative link and image in README.md, CHANGELOG.md and
docs/*.md names an existing file, and a `#anchor` into a Markdown file names one of its
headings (GitHub's slugs). Web and mail links are not followed. The README stays a front
door: at most 200 lines."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README_MAX_LINES = 200

FENCE = re.compile(r"^\s*(```|~~~)")
INLINE_CODE = re.compile(r"(`+).+?\1")
#: [text](target) and ![alt](target); the target may be <bracketed> and carry a "title".
INLINE_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*(<[^>]*>|[^)\s]+)(?:\s+(?:\"[^\"]*\"|'[^']*'))?\s*\)")
REFERENCE_DEF = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*(<[^>]*>|\S+)")
HTML_REF = re.compile(r"<(?:a|img)\b[^>]*?\b(?:href|src)\s*=\s*[\"']([^\"']+)[\"']", re.IGNORECASE)
HEADING = re.compile(r"^\s{0,3}(#{1,6})\s+(.*?)\s*#*\s*$")
EXTERNAL = ("http://", "https://", "mailto:")


def prose_lines(text: str):
    """(line number, line) of the text outside fenced code blocks."""
    fenced = None
    for n, line in enumerate(text.splitlines(), 1):
        m = FENCE.match(line)
        if m:
            if fenced is None:
                fenced = m.group(1)
            elif m.group(1) == fenced:
                fenced = None
            continue
        if fenced is None:
            yield n, line


def links(text: str) -> list[tuple[int, str]]:
    """(line number, target) of every link and image outside code."""
    found = []
    for n, line in prose_lines(text):
        bare = INLINE_CODE.sub("", line)
        for pattern in (INLINE_LINK, HTML_REF):
            found += [(n, m.group(1).strip("<>")) for m in pattern.finditer(bare)]
        m = REFERENCE_DEF.match(bare)
        if m:
            found.append((n, m.group(1).strip("<>")))
    return found


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: its text (code spans, links and emphasis markers
    removed), lower-cased, punctuation dropped, spaces made hyphens."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)
    text = text.replace("`", "").replace("*", "")
    text = re.sub(r"<[^>]+>", "", text).strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(text: str) -> set[str]:
    """The anchors of a Markdown text's headings; a repeated slug gets -1, -2, ..."""
    seen: dict[str, int] = {}
    out = set()
    for _, line in prose_lines(text):
        m = HEADING.match(line)
        if not m:
            continue
        s = slug(m.group(2))
        if s in seen:
            seen[s] += 1
            s = f"{s}-{seen[s]}"
        else:
            seen[s] = 0
        out.add(s)
    return out


def broken_links(path: Path, text: str | None = None) -> list[str]:
    """What is wrong with the links of the Markdown file `path` (its text given, or read),
    one line each: a target that does not exist, or an anchor that is no heading of it."""
    text = path.read_text(encoding="utf-8") if text is None else text
    bad = []
    for n, target in links(text):
        if target.lower().startswith(EXTERNAL):
            continue
        file_part, _, anchor = target.partition("#")
        where = f"{path.name}:{n}: {target}"
        dest = (path.parent / file_part).resolve() if file_part else path
        if not dest.exists():
            bad.append(f"{where}: no such file {file_part}")
            continue
        if anchor and dest.suffix == ".md":
            own = anchors(text if dest == path else dest.read_text(encoding="utf-8"))
            if anchor not in own:
                bad.append(f"{where}: no heading #{anchor} in {dest.name}")
    return bad


def doc_files() -> list[Path]:
    return [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").glob("*.md"))]


def test_every_relative_link_and_image_resolves():
    files = doc_files()
    assert len(files) > 4 and all(f.is_file() for f in files)
    assert sum(len(links(f.read_text(encoding="utf-8"))) for f in files) > 50
    bad = [b for f in files for b in broken_links(f)]
    assert bad == []


def test_the_checker_reports_a_broken_link_and_a_broken_anchor(tmp_path):
    (tmp_path / "other.md").write_text("# Other page\n\n## The `up` flags: all of them\n", encoding="utf-8")
    (tmp_path / "pic.png").write_bytes(b"")
    page = tmp_path / "page.md"
    text = "\n".join(
        [
            "# A page",
            "[fine](other.md) [fine too](other.md#the-up-flags-all-of-them) ![ok](pic.png)",
            "[here](#a-page) [web](https://example.org/missing) [mail](mailto:x@example.org)",
            "`[not a link](nowhere.md)`",
            "```",
            "[in a code block](nowhere.md)",
            "```",
            "[gone](missing.md) and ![gone too](img/missing.png)",
            "[bad anchor](other.md#no-such-heading) [bad here](#nothing)",
            "[ref]: absent.md",
        ]
    )
    page.write_text(text, encoding="utf-8")
    bad = broken_links(page)
    assert bad == [
        "page.md:8: missing.md: no such file missing.md",
        "page.md:8: img/missing.png: no such file img/missing.png",
        "page.md:9: other.md#no-such-heading: no heading #no-such-heading in other.md",
        "page.md:9: #nothing: no heading #nothing in page.md",
        "page.md:10: absent.md: no such file absent.md",
    ]


def test_github_slugs():
    assert slug("The master service's faults") == "the-master-services-faults"
    assert slug("`dsarsa up`") == "dsarsa-up"
    assert slug("bench_stall") == "bench_stall"
    assert slug("A slow slave: `--on-slave-loss wait|skip`") == "a-slow-slave---on-slave-loss-waitskip"
    assert anchors("# Tests\n## Tests\n") == {"tests", "tests-1"}


def test_the_readme_is_a_front_door():
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines, at most {README_MAX_LINES}"
