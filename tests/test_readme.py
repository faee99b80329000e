"""The README's Python examples run, and say what the document path says.

Each ```python block of README.md runs in a fresh directory; what it prints and the files it
writes are checked against ``solve_task`` of the shipped example task it describes.
"""

from __future__ import annotations

import contextlib
import csv
import io
import re
from pathlib import Path

import numpy as np
import pytest

import flexinv

README = Path(__file__).resolve().parents[1] / "README.md"


def python_blocks() -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", README.read_text(encoding="utf-8"),
                      flags=re.M | re.S)


def test_the_readme_has_a_python_section():
    text = README.read_text(encoding="utf-8")
    assert text.index("## Two commands") < text.index("## From Python") < text.index(
        "## Using it")
    assert len(python_blocks()) == 1


def test_the_readme_python_example(example_doc, tmp_path, monkeypatch):
    pytest.importorskip("matplotlib")
    (block,) = python_blocks()
    monkeypatch.chdir(tmp_path)
    out = io.StringIO()
    namespace: dict = {}
    with contextlib.redirect_stdout(out):
        exec(compile(block, str(README), "exec"), namespace)  # noqa: S102
    printed = out.getvalue().splitlines()

    expected = flexinv.solve_task(example_doc("line_exact"))
    res = namespace["res"]
    assert res.id == expected.id
    assert np.max(np.abs(res.u - expected.result.u)) <= 1e-12
    assert np.max(np.abs(res.q - expected.result.q)) <= 1e-12

    assert printed[0] == repr(res)
    assert printed[1] == f"True {expected.result.u.shape}"
    assert expected.result.u.shape == (4001, 2)
    # the exact end-effector's internal dynamics is unstable (one eigenvalue with a positive
    # real part, one negative): the printed pair says so
    eig = np.array(eval(printed[2].rsplit(" ", 1)[0]))  # noqa: S307
    assert printed[2].endswith(" False")
    assert (eig[:, 0] > 0).sum() == 1 and (eig[:, 0] < 0).sum() == 1

    rows = list(csv.reader((tmp_path / "signals.csv").open(encoding="utf-8")))
    header, table = rows[0], np.array(rows[1:], dtype=float)
    for k, name in enumerate(expected.result.names["u"]):
        assert np.max(np.abs(table[:, header.index(f"u_{name}")]
                             - expected.result.u[:, k])) <= 1e-12
    assert (tmp_path / "result.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # the simulated rig: the printed error is the report's, and the exact feedforward
    # tracks far better than the rigid one on the same plant and seed
    run = namespace["run"]
    assert printed[3] == f"e_max {run['e_max'] * 1e3:.2f} mm" and run["complete"]
    rigid = flexinv.simulate(flexinv.solve_task(example_doc("line_rigid")).result)
    assert run["e_max"] < rigid["e_max"] / 2
