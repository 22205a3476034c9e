"""The README's results table and docs/results.md, written from the committed CSVs so their numbers cannot go stale.

    python -m ucap.experiments.docs            # rewrite the generated blocks of README.md and docs/results.md
    python -m ucap.experiments.docs --check    # exit 1, naming the files, if a block differs from what the CSVs give

A generated block sits between ``<!-- generated: NAME -->`` and ``<!-- end generated -->``; the prose
around it is written by hand. ``docs/files/current.toml`` says which CSV each block reads and where it came
from (command, commit, test episodes). Tables render whatever columns a CSV has: ``X_se`` is shown beside
``X`` as ``mean (se)``, and a column a CSV lacks (an older run without ``knowledge``) shows ``-``.
Standard library only: no torch import.
"""

from __future__ import annotations

import argparse
import csv
import re
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]
FILES = "docs/files"
PAGES = ("README.md", "docs/results.md")
BLOCK = re.compile(r"(<!-- generated: (\S+) -->\n).*?(<!-- end generated -->)", re.DOTALL)

#: Column headers; a column not named here is shown under its CSV name.
LABELS = {"method": "method", "knowledge": "knowledge", "seeds": "seeds", "id": "agents 0-5",
          "ood": "agents 6-7", "paper_id": "paper 0-5", "paper_ood": "paper 6-7", "cpu_minutes": "CPU-min",
          "steps": "steps", "samples": "samples", "best_step": "best step", "ivd_cpu_minutes": "IVD CPU-min",
          "ivd": "IVD"}
#: Columns that hold success rates (or their standard errors, ``X_se``, read as ``X``).
RATES = {"id", "ood", "paper_id", "paper_ood", "success", "val_success"}
README_COLUMNS = ("method", "knowledge", "id", "ood", "paper_id", "paper_ood")


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def number(value: str, column: str = "") -> str:
    """A CSV cell as the tables print it: rates to 3 decimals, counts with thousands separators, samples in
    millions, CPU-minutes to one decimal; anything else as it is."""
    if value in ("", None):
        return "-"
    try:
        x = float(value)
    except ValueError:
        return value
    if column == "samples":
        return f"{x / 1e6:.2f}M"
    if "cpu_minutes" in column:
        return f"{x:.1f}"
    if column in RATES:  # 1.0 is a success rate of 1.000, not a count of 1
        return f"{x:.3f}"
    if x == int(x) and abs(x) >= 1:
        return f"{int(x):,}"
    return f"{x:.3f}"


def cell(row: dict, column: str) -> str:
    """``column`` of ``row``, with its standard error beside it when the CSV has one; ``-`` where absent."""
    value = number(row.get(column, ""), column)
    se = row.get(f"{column}_se", "")
    return f"{value} ({number(se, column)})" if se and value != "-" else value


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def seeds_of(rows: list[dict]) -> str:
    """``1 seed``, ``2 seeds``, or ``1-2 seeds`` where rows differ."""
    seeds = sorted({int(float(r["seeds"])) for r in rows if r.get("seeds")})
    if not seeds:
        return "seeds not recorded"
    span = str(seeds[0]) if len(seeds) == 1 else f"{seeds[0]}-{seeds[-1]}"
    return f"{span} seed{'s' if seeds[-1] > 1 else ''}"


def provenance(meta: dict, rows: list[dict]) -> str:
    """The line under a table's title: seeds, episodes, commit and command."""
    text = (f"{seeds_of(rows)}, {meta['episodes']} test episodes per agent, commit `{meta['commit']}`: "
            f"`{meta['command']}`")
    return text + (f" ({meta['history']})" if meta.get("history") else "") + "."


def readme_table1(meta: dict, rows: list[dict]) -> str:
    """The README's summary: method, knowledge, success on agents 0-5 and 6-7, and the paper's."""
    header = [LABELS[c] for c in README_COLUMNS]
    body = [[cell(r, c) for c in README_COLUMNS] for r in rows]
    return (f"{meta['title']}: {provenance(meta, rows)} Every column and row: "
            f"[docs/results.md](docs/results.md#table-1).\n\n" + markdown_table(header, body))


def full_table(rows: list[dict]) -> str:
    """Every column of a CSV, standard errors folded beside their means, ``seeds`` shown only where rows
    differ in it."""
    columns = [c for c in rows[0] if not c.endswith("_se")]
    if len({r.get("seeds") for r in rows}) == 1:
        columns.remove("seeds")
    return markdown_table([LABELS.get(c, c) for c in columns], [[cell(r, c) for c in columns] for r in rows])


def table1(meta: dict, rows: list[dict]) -> str:
    return f"{provenance(meta, rows)}\n\n" + full_table(rows)


def zeroshot(meta: dict, rows: list[dict]) -> str:
    """Method (and IVD, and knowledge where the CSV has it) by agent; the rows on validation embodiments
    (where the planner design and the labeller are chosen) in a table of their own."""
    from ucap.experiments.zeroshot import CHOICE_ROWS

    keys = [c for c in ("method", "ivd", "knowledge") if c in rows[0]]

    def by_agent(part: list[dict]) -> str:
        agents = list(dict.fromkeys(r["agent"] for r in part))
        table: dict[tuple, dict] = {}
        for r in part:
            table.setdefault(tuple(r[k] for k in keys), {})[r["agent"]] = cell(r, "success")
        body = [[*key, *(cells.get(a, "-") for a in agents)] for key, cells in table.items()]
        return markdown_table([LABELS.get(k, k) for k in keys] + agents, body)

    test = [r for r in rows if r["method"] not in CHOICE_ROWS]
    chosen_on = [r for r in rows if r["method"] in CHOICE_ROWS]
    out = f"{provenance(meta, rows)}\n\n" + by_agent(test)
    if chosen_on:
        out += ("\n\nWhere the planner design and the labeller of agents without an IVD of their own are chosen: "
                "the validation embodiments, validation layouts (no test agent or layout is read for it):\n\n"
                + by_agent(chosen_on))
    return out


def fewshot(meta: dict, rows: list[dict], ivd_rows: list[dict]) -> str:
    """Success by method against N, the new agent's episodes, and the new IVD's accuracy."""
    grid = list(dict.fromkeys(r["episodes"] for r in rows))
    table: dict[str, dict] = {}
    for r in rows:
        table.setdefault(r["method"], {})[r["episodes"]] = cell(r, "success")
    body = [[m, *(by_n.get(n, "-") for n in grid)] for m, by_n in table.items()]
    accuracy = {r["episodes"]: cell(r, "val_accuracy") for r in ivd_rows}
    body.append(["new IVD: accuracy on `<agent>-val`", *(accuracy.get(n, "-") for n in grid)])
    return (f"{provenance(meta, rows)}\n\n"
            + markdown_table(["method", *(f"N = {number(n)}" for n in grid)], body))


def curves(meta: dict, rows: list[dict], table1_rows: list[dict]) -> str:
    """Which Table 1 rows the learning curves show, their last point, and the plot."""
    methods = list(dict.fromkeys(r["method"] for r in rows))
    last = {r["method"]: r for r in rows}
    body = [[m, number(last[m]["cpu_minutes"], "cpu_minutes"), number(last[m]["val_success"], "val_success")] for m in methods]
    return (f"Success on validation layouts ({meta['episodes']} episodes per agent and snapshot, agents 0-5) "
            f"against training CPU-minutes, from snapshots of each model; commit `{meta['commit']}`, "
            f"`{meta['command']}`. The curves show {len(methods)} of the {len(table1_rows)} Table 1 rows: "
            "each pooled or single-agent model once (finetuned rows and the rows that change only how a model "
            "plans have no curve of their own). The last snapshot of each:\n\n"
            + markdown_table(["method", "CPU-min", "validation success"], body)
            + f"\n![{meta['title']}](files/{meta['image']})\n")


def blocks(root: Path = ROOT) -> dict[str, str]:
    """Every generated block's text, by name."""
    files = root / FILES
    meta = tomllib.loads((files / "current.toml").read_text())
    t1 = read_csv(files / meta["table1"]["csv"])
    return {
        "readme-table1": readme_table1(meta["table1"], t1),
        "table1": table1(meta["table1"], t1),
        "zeroshot": zeroshot(meta["zeroshot"], read_csv(files / meta["zeroshot"]["csv"])),
        "fewshot": fewshot(meta["fewshot"], read_csv(files / meta["fewshot"]["csv"]),
                           read_csv(files / meta["fewshot"]["ivd_csv"])),
        "curves": curves(meta["curves"], read_csv(files / meta["curves"]["csv"]), t1),
    }


def render(text: str, generated: dict[str, str]) -> str:
    """``text`` with every generated block replaced by its current content."""
    def fill(match: re.Match) -> str:
        name = match.group(2)
        if name not in generated:
            raise KeyError(f"unknown generated block {name!r}; known: {', '.join(generated)}")
        return f"{match.group(1)}{generated[name]}{match.group(3)}"

    return BLOCK.sub(fill, text)


def pages(root: Path = ROOT) -> dict[Path, str]:
    """Each page that holds generated blocks, as it should read."""
    generated = blocks(root)
    return {root / p: render((root / p).read_text(), generated) for p in PAGES}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ucap.experiments.docs", description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="only report pages that differ (exit 1)")
    args = parser.parse_args(argv)
    stale = []
    for path, text in pages().items():
        if path.read_text() != text:
            stale.append(path)
            if not args.check:
                path.write_text(text)
    for path in stale:
        print(f"{'stale' if args.check else 'wrote'} {path.relative_to(ROOT)}")
    return 1 if args.check and stale else 0


if __name__ == "__main__":
    sys.exit(main())
