"""docs/architecture.md stays true: its error-code table is the one of the code, and every
module it names exists."""

from __future__ import annotations

import re
from pathlib import Path

from flexinv.schemas.errors import ERROR_CODES

DOC = Path(__file__).resolve().parents[1] / "docs" / "architecture.md"


def _section(title: str) -> str:
    text = DOC.read_text(encoding="utf-8")
    start = text.index(f"## {title}\n")
    end = text.find("\n## ", start + 1)
    return text[start:end if end > 0 else None]


def test_the_error_table_is_the_code_table():
    rows = re.findall(r"^\| `(\w+)` \| (\d{3}) \| (\d) \| (.+) \|$", _section("Error codes"),
                      flags=re.M)
    assert len(rows) == len(ERROR_CODES)
    for code, http, exit_code, meaning in rows:
        status, exit_expected, text = ERROR_CODES[code]
        assert (int(http), int(exit_code)) == (status, exit_expected), code
        # the doc may mark names up as code; the words are the code's
        assert meaning.replace("`", "").replace(" of ServiceConfig", "").startswith(
            text.split(" (")[0]), code


def test_every_module_the_solvers_table_names_exists():
    layers = _section("Layers")
    table = layers[layers.index("| concept (paper) | module |"):]
    table = table[:table.index("\n\n")]
    cells = re.findall(r"^\| [^|]+ \| (.+) \|$", table, flags=re.M)[2:]  # header, rule
    modules = {m for cell in cells for m in re.findall(r"`(\w+)/?`", cell)}
    solvers = DOC.parents[1] / "solvers"
    missing = [m for m in sorted(modules)
               if not (solvers / f"{m}.py").exists() and not (solvers / m).is_dir()]
    assert len(modules) > 30 and missing == []


#: what a citation of a file outside the repository looks like (the design notes, the
#: reference rig's specification, the paper's text file, the tracker's issue numbers)
OUTSIDE = re.compile(r"DESIGN\.md|NUMERICS\.md|model-spec|paper\.txt|shared/|[Ii]ssue #?\d"
                     r"|style rule \d")


def test_no_file_cites_what_lives_outside_the_repository():
    root = DOC.parents[1]
    folders = ("flexinv", "solvers", "schemas", "service", "client", "plant_sim", "tests",
               "benchmarks", "docs", "config")
    files = [p for d in folders for p in (root / d).rglob("*")
             if p.suffix in (".py", ".md", ".json", ".json5") and p.name != "RESULTS.md"
             and p != Path(__file__)]
    files += [root / name for name in ("README.md", "Makefile", "Dockerfile", "pyproject.toml")]
    cited = [f"{p.relative_to(root)}:{n}" for p in files
             for n, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1)
             if OUTSIDE.search(line)]
    assert len(files) > 100 and cited == []
