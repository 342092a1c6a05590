"""Tables in the docs that are made from committed result files match them."""

import copy
import re
from pathlib import Path

import pytest

from benchmarks.cosim_acceptance import COSIM, load_results, render

ROOT = Path(__file__).resolve().parents[1]
BEGIN, END = "<!-- cosim-acceptance:begin -->", "<!-- cosim-acceptance:end -->"


def _docs_block(text: str) -> str:
    match = re.search(re.escape(BEGIN) + r"\n(.*?)" + re.escape(END), text, re.S)
    assert match, f"docs/cosim.md has no {BEGIN} … {END} block"
    return match.group(1)


def test_the_cosim_acceptance_table_is_made_from_its_result_files():
    docs = load_results(COSIM)
    assert docs, "benchmarks/results/cosim/ holds no result file"
    text = (ROOT / "docs" / "cosim.md").read_text(encoding="utf-8")
    assert _docs_block(text) == render(docs)
    assert (ROOT / "benchmarks" / "results" / "cosim_acceptance.md").read_text(encoding="utf-8") == render(
        docs
    )


def test_a_number_edited_by_hand_is_caught():
    docs = load_results(COSIM)
    edited = copy.deepcopy(docs)
    edited[0]["runs"][0]["min_ttc_s"]["p10"] = (edited[0]["runs"][0]["min_ttc_s"]["p10"] or 0.0) + 0.5
    assert render(edited) != render(docs)  # the comparison above is not blind to a number


@pytest.mark.parametrize("doc", load_results(COSIM), ids=lambda d: f"{d['config']['network']}_s{d['seed']}")
def test_each_result_file_names_its_commit_and_run(doc):
    assert all(re.fullmatch(r"[0-9a-f]{7,40}", r["commit"]) for r in doc["runs"])
    assert doc["config"]["network"] in ("default", "taper") and doc["minutes"] > 0
    planners = {r["planner"] for r in doc["runs"]}
    assert {"sumo", "idm", "mpc"} <= planners
