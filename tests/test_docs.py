"""The README and docs/: generated tables match the committed CSVs, every relative link resolves, the README stays
short."""

import re
import shutil
from pathlib import Path

import pytest

from ucap.experiments import docs

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", ROOT / "ARCHITECTURE.md", *sorted((ROOT / "docs").rglob("*.md"))]
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces as hyphens."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower().replace("`", ""))
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.DOTALL)
    return {slug(m.group(1)) for m in re.finditer(r"^#+ (.+)$", text, re.MULTILINE)}


def test_committed_pages_equal_what_the_csvs_give():
    for path, text in docs.pages().items():
        assert path.read_text() == text, f"{path.name} is stale: run python -m ucap.experiments.docs"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_and_image_resolves(page):
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.DOTALL)
    for target in LINK.findall(text):
        if re.match(r"[a-z]+:", target):
            continue
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        assert dest.exists(), f"{page.name}: {target} does not exist"
        assert ROOT in dest.parents or dest == ROOT, f"{page.name}: {target} leaves the repository"
        if anchor and dest.suffix == ".md":
            assert anchor in anchors(dest), f"{page.name}: {target} has no heading #{anchor}"


def test_readme_is_short_and_self_contained():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 300
    assert "../shared" not in text
    assert text.index("make demo") < text.index("make test") < text.index("## Results")


def _copy_files(tmp_path: Path) -> Path:
    shutil.copytree(ROOT / "docs" / "files", tmp_path / "docs" / "files",
                    ignore=shutil.ignore_patterns("*.png", "*.gif", "*.json", "*-val", "maze-*"))
    for page in docs.PAGES:
        shutil.copy(ROOT / page, tmp_path / page)
    return tmp_path / "docs" / "files"


def _rewrite(csv_path: Path, add: str | None = None) -> None:
    """Drop ``knowledge`` from the CSV, or add it with value ``add`` and one more row."""
    rows = docs.read_csv(csv_path)
    columns = [c for c in rows[0] if c != "knowledge"] + (["knowledge"] if add else [])
    if add:
        rows.append({**rows[0], "method": "Oracle planner", "knowledge": add})
    lines = [",".join(columns)] + [",".join(f'"{r.get(c) or add}"' if c == "knowledge" else f'"{r.get(c, "")}"'
                                            for c in columns) for r in rows]
    csv_path.write_text("\n".join(lines) + "\n")


def test_tables_without_the_knowledge_column_show_a_dash(tmp_path):
    files = _copy_files(tmp_path)
    _rewrite(files / "table1-quick.csv")
    table = docs.blocks(tmp_path)["readme-table1"]
    assert "| knowledge |" in table
    assert "| IL-SA-Small | - | 0.984 |" in table


def test_tables_render_new_columns_and_rows(tmp_path):
    files = _copy_files(tmp_path)
    _rewrite(files / "table1-quick.csv", add="learned + true dynamics")
    _rewrite(files / "zeroshot-quick.csv", add="oracle")
    generated = docs.blocks(tmp_path)
    assert "| Oracle planner | learned + true dynamics |" in generated["readme-table1"]
    assert "| knowledge |" in generated["table1"] and "Oracle planner" in generated["table1"]
    assert "| method | IVD | knowledge |" in generated["zeroshot"]


def test_means_and_standard_errors_fold_into_one_cell():
    assert docs.cell({"id": "0.9505", "id_se": "0.0071"}, "id") == "0.951 (0.007)"
    assert docs.cell({"id": "0.9505", "id_se": ""}, "id") == "0.951"
    assert docs.cell({}, "knowledge") == "-"
    assert docs.number("512000.0", "samples") == "0.51M" and docs.number("2000.0") == "2,000"


def test_an_unknown_block_is_an_error():
    with pytest.raises(KeyError, match="nope"):
        docs.render("<!-- generated: nope -->\n<!-- end generated -->", {"table1": ""})
