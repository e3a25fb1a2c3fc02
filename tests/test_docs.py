"""The documentation's figures against their sources; the README's results block from the
committed sources; the docs in the present tense, for a user."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

from ecoacc_codegen.report import document
from ecoacc_codegen.report.docs_check import (
    blocks,
    check_docs,
    check_page,
    check_readme,
    headline_repeats,
    headline_rows,
)
from ecoacc_codegen.report.readme import (
    SOURCES_DIR,
    headline_from_sources,
    readme_headline,
    update_readme,
)
from ecoacc_codegen.studies.rl_seeds import summarise, write_seed_summary

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
SHIPPED = ("dqn-hwfet+us06+wltc3b-19f8ba61", "ddpg-hwfet+us06+wltc3b-19f8ba61")


def _page(tmp_path: Path, body: str, spec: str = "results.json") -> Path:
    page = tmp_path / "page.md"
    page.write_text(f"# x\n\n<!-- generated: {spec} -->\n{body}\n<!-- end generated -->\n")
    return page


def test_a_page_citing_a_figure_its_source_lacks_fails(tmp_path: Path) -> None:
    source = {"rows": [{"ratio_vs_front_pct": 132.54, "rom_bytes": 58384, "change_pct": -0.093}]}
    (tmp_path / "results.json").write_text(json.dumps(source), encoding="utf-8")
    good = "| DP-II | 132.5 % | 58,384 B | -0.09 % | `--seeds 5` [link](x1.md) |"
    assert check_page(_page(tmp_path, good), tmp_path) == []
    problems = check_page(_page(tmp_path, "DP-II drives 133.5 % on US06."), tmp_path)
    assert len(problems) == 1 and "133.5 is not in results.json" in problems[0]
    assert check_page(_page(tmp_path, "+0.09 %"), tmp_path)  # the sign is part of the figure
    assert check_page(_page(tmp_path, "132.54"), tmp_path) == []
    assert check_page(_page(tmp_path, "132.540"), tmp_path) == []  # printed at 3 decimals
    keyed = "results.json keys=rom_bytes"
    assert check_page(_page(tmp_path, "58,384 B", keyed), tmp_path) == []
    assert check_page(_page(tmp_path, "132.5", keyed), tmp_path)  # not under rom_bytes
    assert check_page(_page(tmp_path, "-9.3", "results.json scale=100"), tmp_path) == []
    assert "missing" in check_page(_page(tmp_path, "1.0", "nope.json"), tmp_path)[0]


def test_the_docs_and_the_readme_cite_only_figures_their_sources_have() -> None:
    assert check_docs(ROOT) == []


def test_the_readme_block_is_the_headline_of_the_committed_sources() -> None:
    rendered = headline_from_sources(ROOT)
    assert readme_headline(ROOT / "README.md") == rendered
    assert "| *dqn over the seeds: mean ± std* | 112.1 ± 0.2 |" in rendered
    assert "| *ddpg over the seeds: mean ± std* | 111.3 ± 0.7 |" in rendered


def _repository_copy(tmp_path: Path) -> Path:
    root = tmp_path / "repo"
    shutil.copytree(ROOT / SOURCES_DIR, root / SOURCES_DIR)
    shutil.copyfile(ROOT / "README.md", root / "README.md")
    (root / "generated").mkdir()
    shutil.copyfile(ROOT / "generated" / "manifest.json", root / "generated" / "manifest.json")
    return root


def test_a_readme_number_without_a_source_fails(tmp_path: Path) -> None:
    root = _repository_copy(tmp_path)
    readme = root / "README.md"
    assert check_readme(readme, root) == []
    text = readme.read_text(encoding="utf-8")
    readme.write_text(text.replace("| 132.5 (0.76) |", "| 132.6 (0.76) |", 1), encoding="utf-8")
    assert any("results block differs" in p for p in check_readme(readme, root))
    extra = text.replace("## Where to read on", "| dp9 | 101.2 % |\n\n## Where to read on")
    readme.write_text(extra, encoding="utf-8")
    assert any("101.2 has no source block" in p for p in check_readme(readme, root))


def test_the_road_block_is_the_headline_of_its_own_sources(tmp_path: Path) -> None:
    """The README's road block renders from docs/results_files/road/ without the paper's
    figures; a changed figure in it is caught, and ``--readme-block road`` writes it."""
    rendered = headline_from_sources(ROOT, "road")
    assert readme_headline(ROOT / "README.md", "road") == rendered
    assert "Kim & Kim" not in rendered and "| dp2 |" in rendered
    root = _repository_copy(tmp_path)
    readme = root / "README.md"
    text = readme.read_text(encoding="utf-8")
    road = text.split("<!-- road:start -->", 1)[1].split("<!-- road:end -->", 1)[0]
    oracle = next(line for line in road.splitlines() if line.startswith("| oracle |"))
    changed = road.replace(oracle, oracle.replace("(1.00)", "(1.01)", 1))
    assert changed != road
    readme.write_text(text.replace(road, changed), encoding="utf-8")
    assert any("road block differs" in p for p in check_readme(readme, root))
    results = tmp_path / "results-road"
    shutil.copytree(ROOT / SOURCES_DIR / "road", results)
    update_readme(results, readme, "road")
    assert readme_headline(readme, "road") == rendered


def test_report_readme_on_the_main_jobs_results_keeps_the_seed_rows(tmp_path: Path) -> None:
    """``ecoacc report --readme`` on a results folder of the shipped models (the committed
    sources as that folder): the seed rows come from the committed seed summary."""
    results = tmp_path / "results"
    shutil.copytree(ROOT / SOURCES_DIR, results)
    shutil.copyfile(ROOT / "docs" / "results_cycle_us06.png", results / document.HEADLINE_FIGURE)
    readme = tmp_path / "README.md"
    shutil.copyfile(ROOT / "README.md", readme)
    update_readme(results, readme)
    assert readme_headline(readme) == readme_headline(ROOT / "README.md")
    assert "over the seeds" in readme_headline(readme)


def test_a_page_restating_a_headline_row_fails(tmp_path: Path) -> None:
    rows = headline_rows(ROOT)
    assert rows["112.0 / 132.5 / 121.0"] == "dp2 (trip)"
    page = tmp_path / "page.md"
    page.write_text("DP-II drives 112.0 / 132.5 / 121.0 % on the three cycles.\n")
    assert "restates the headline's dp2 (trip) row" in headline_repeats(page, rows)[0]
    page.write_text("- 10 m x 1 m/s (default) DP-II 112.0 / 132.5 / 121.0 %, 5 m x 1 m/s ...\n")
    assert headline_repeats(page, rows) == []  # a sweep's default point
    source = "docs/results_files/results.json keys=ratio_vs_front_pct"
    page.write_text(
        f"<!-- generated: {source} -->\n112.0 / 132.5 / 121.0\n<!-- end generated -->\n"
    )
    assert headline_repeats(page, rows) == [] and check_page(page, ROOT) == []


#: The pages that repeat the main job's, the manifest's or a study's figures.
WITH_BLOCKS = ("README.md", "rl_seeds.md", "adp.md", "rl_protocols.md", "footprint.md")


@pytest.mark.parametrize("page", WITH_BLOCKS)
def test_the_pages_repeating_result_figures_hold_them_in_generated_blocks(page: str) -> None:
    assert blocks(ROOT / page if page == "README.md" else ROOT / "docs" / "studies" / page)


def _study(protocol: str, ratios: tuple[float, float]) -> dict:
    runs = [
        {
            "algo": stem.split("-")[0],
            "seed": seed,
            "cycle": cycle,
            "model": stem if seed == 0 else f"{stem}-seed{seed}",
            "ratio_vs_front_pct": ratio,
            "oracle_gain_share": ratio / 200.0,
            "collisions": 0,
            "rl_beat_dagger": False,
            "toolkit_version": "0.2.0",
        }
        for seed, ratio in enumerate(ratios)
        for stem in SHIPPED
        for cycle in ("hwfet", "us06", "wltc3b")
    ]
    return {
        "protocol": "all-cycles",
        "eval_protocol": protocol,
        "algos": ["dqn", "ddpg"],
        "seeds": [0, 1],
        "episodes": 3,
        "runs": runs,
        "summary": summarise(runs),
    }


def test_the_studys_summary_file_feeds_the_headline(tmp_path: Path, monkeypatch) -> None:
    summary = tmp_path / "rl_seeds.json"
    write_seed_summary(_study("trip", (100.0, 104.0)), summary)
    write_seed_summary(_study("paper", (90.0, 92.0)), summary)
    write_seed_summary(_study("trip", (110.0, 114.0)), summary)  # replaces the first
    studies = json.loads(summary.read_text(encoding="utf-8"))["studies"]
    assert [s["eval_protocol"] for s in studies] == ["paper", "trip"]
    assert studies[1]["first_seed_models"] == sorted(SHIPPED) and "runs" not in studies[1]
    monkeypatch.setattr(document, "seed_summary_path", lambda: summary)
    headline = document.Report(ROOT / SOURCES_DIR).headline()
    assert "| *dqn over the seeds: mean ± std* | 112.0 ± 2.8 | 112.0 ± 2.8 |" in headline
    assert "| 91.0 ± 1.4 |" in headline
    section = document.Report(ROOT / SOURCES_DIR).rl_seeds()
    assert "`rl_seeds.json`, the committed seed summary" in section
    assert (
        "| dqn | us06 | 2 | 112.0 ± 2.8 | 110.0 - 114.0 | 0.560 ± 0.014 | 0 of 2 | - | 0 |"
        in section
    )


#: What a page for a user does not say: issue numbers, sessions, hours of the day.
NOT_FOR_A_USER = re.compile(
    r"\bissues? ?#?\d+|(?<!training )\bsessions?\b|\b(?:[01]?\d|2[0-3]):[0-5]\d ?(?:UTC|am|pm)\b"
    r"|\b(?:this morning|this afternoon|tonight|yesterday|today at|last night)\b",
    re.IGNORECASE,
)


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_the_docs_name_no_issue_session_or_hour(page: Path) -> None:
    found = NOT_FOR_A_USER.findall(page.read_text(encoding="utf-8"))
    assert not found, found


def test_a_page_naming_an_issue_or_an_hour_is_caught() -> None:
    for text in ("fixed in issue 26", "as this session found", "measured at 14:05 UTC"):
        assert NOT_FOR_A_USER.search(text), text
    assert not NOT_FOR_A_USER.search('"5,000 training sessions were conducted"')
