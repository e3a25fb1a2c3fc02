"""The export plan: every template is in it, templates/README.md is it, contexts are checked."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ecoacc_codegen.errors import EcoAccError
from ecoacc_codegen.export.plan import (
    EXPORT_PLAN,
    PLAN_BY_TEMPLATE,
    check_output_name,
    render_planned,
)
from ecoacc_codegen.export.render import environment
from ecoacc_codegen.resources import templates_dir

GENERATED = Path(__file__).resolve().parents[1] / "generated"
INCLUDED = {"ecoacc_dp_search.inc.j2", "fmu_core.c.j2"}


def test_every_template_is_in_the_plan_or_included():
    files = {p.name for p in templates_dir().iterdir() if p.is_file() and p.name != "README.md"}
    assert files == set(PLAN_BY_TEMPLATE) | INCLUDED


def test_the_templates_readme_is_the_plan():
    text = (templates_dir() / "README.md").read_text(encoding="utf-8")
    rows = [line for line in text.splitlines() if line.startswith("| `")]
    assert len(rows) == len(EXPORT_PLAN)
    for row, entry in zip(rows, EXPORT_PLAN, strict=True):
        assert row.startswith(f"| `{entry.template}` |") and f"`{entry.context.__name__}`" in row
        for output in entry.outputs:
            assert f"`{output}`" in row


def test_a_context_with_a_missing_or_unknown_key_is_refused():
    env = environment()
    with pytest.raises(EcoAccError, match="missing \\['policy'\\]"):
        render_planned(env, "fuzz_step.c.j2", {"banner": "/* x */"})
    with pytest.raises(EcoAccError, match="unknown \\['extra'\\]"):
        render_planned(env, "fuzz_step.c.j2", {"banner": "/* x */", "policy": "dp1", "extra": 1})
    with pytest.raises(EcoAccError, match="not in the export plan"):
        render_planned(env, "nope.c.j2", {})
    with pytest.raises(EcoAccError, match="not the plan's outputs"):
        check_output_name("ecoacc_dp1.c.j2", "ecoacc_dp2.c")


def test_the_manifest_names_each_files_template():
    manifest = json.loads((GENERATED / "manifest.json").read_text(encoding="utf-8"))
    for name, entry in manifest["files"].items():
        if entry["template"] is None:
            assert name in ("ecoacc_can.c", "ecoacc_can.h")  # cantools' C generator
        else:
            check_output_name(entry["template"], name)
