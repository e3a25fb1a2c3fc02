"""Result tables: text and Markdown cells."""

from __future__ import annotations

from ecoacc_codegen.tables import EVALUATION_COLUMNS, markdown_table, text_table


def rows():
    base = {"distance_m": 1000.0, "km_per_kWh": 8.0, "collisions": 0}
    return [
        {
            **base,
            "policy": "front",
            "cycle": "us06",
            "protocol": "paper",
            "ratio_vs_front_pct": 100.0,
            "oracle_gain_share": 0.0,
        },
        {
            **base,
            "policy": "dp1",
            "cycle": "us06",
            "protocol": "paper",
            "ratio_vs_front_pct": 120.44,
            "oracle_gain_share": 0.567,
        },
        {
            **base,
            "policy": "dp1",
            "cycle": "us06",
            "protocol": "trip",
            "ratio_vs_front_pct": 95.0,
            "oracle_gain_share": None,
            "trip_completed": False,
        },
    ]


def test_text_and_markdown_tables_format_every_row():
    text = text_table(rows(), EVALUATION_COLUMNS).splitlines()
    assert len(text) == 2 + 3
    assert "120.4" in text[3] and "0.57" in text[3]
    md = markdown_table(rows(), EVALUATION_COLUMNS).splitlines()
    assert md[0].startswith("| policy | cycle |") and len(md) == 2 + 3
    assert "| collisions | gap > max |" in md[0]  # both constraints have a column
    assert "| no |" in md[4]  # trip not completed
    assert "| - |" in md[2]  # missing values
