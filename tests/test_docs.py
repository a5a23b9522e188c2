"""What the repository tells its users: the decisions document ships with it and is the one cited,
and the documentation site builds from its pages."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_code_readme_and_site_cite_the_shipped_decisions_document():
    decisions = (ROOT / "docs" / "decisions.md").read_text()
    pages = [p for p in sorted((ROOT / "docs").glob("*.md")) if p.name != "decisions.md"]
    sources = [ROOT / "README.md", *pages, *sorted((ROOT / "src" / "ergodic_sddp").rglob("*.py"))]
    for path in sources:
        assert "paper-notes" not in path.read_text(), f"{path.name} cites a file users do not have"
    headings = {h.strip().lower() for h in re.findall(r"^#{2,3} (.+)$", decisions, flags=re.M)}
    cited = set()
    for path in sources:
        cited |= {" ".join(m.lower().split()) for m in re.findall(r'decisions\.md, "([^"]+)"', path.read_text())}
    assert cited, "no section of docs/decisions.md is cited by name"
    for name in cited:
        assert any(h.startswith(name) for h in headings), f'docs/decisions.md has no section "{name}"'
