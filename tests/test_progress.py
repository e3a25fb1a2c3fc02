"""Progress: a bar on a terminal, a log line per tenth anywhere else (no carriage returns)."""

from __future__ import annotations

import io
import logging
import os
import pty
import select
import subprocess
import sys
from pathlib import Path

import pytest

from ecoacc_codegen.progress import LogProgress, progress_bar

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def lines():
    """The progress log's messages (a handler of its own: the CLI's logging set-up, run
    in-process by other tests, stops records from reaching pytest's)."""
    logger = logging.getLogger("ecoacc_codegen.progress")
    messages: list[str] = []
    handler = logging.Handler()
    handler.emit = lambda record: messages.append(record.getMessage())
    level = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    yield messages
    logger.removeHandler(handler)
    logger.setLevel(level)


def test_off_a_terminal_a_line_per_tenth_with_the_postfix(lines):
    stream = io.StringIO()
    bar = progress_bar(total=40, desc="evaluate", unit="run", file=stream)
    assert isinstance(bar, LogProgress)
    for k in range(40):
        bar.set_postfix_str(f"run {k}")
        bar.update(1)
    bar.close()
    assert stream.getvalue() == ""
    assert len(lines) == 10, lines
    assert lines[0].startswith("evaluate: 4/40 runs (10 %), 00:00 elapsed, about 00:00 left")
    assert lines[0].endswith(", run 3")
    assert lines[-1] == "evaluate: 40/40 runs (100 %), 00:00 elapsed, run 39"
    assert not any("\r" in line for line in lines)


def test_off_a_terminal_the_residual_bar_and_an_early_end(lines):
    with progress_bar(total=100, desc="DP", unit="%", file=io.StringIO()) as bar:
        bar.set_postfix(residual_J="1.2e+03", refresh=False)
        bar.update(25)  # 25 %: the 10 % and 20 % marks passed, one line
        bar.update(12)
    assert lines == [
        "DP: 25 %, 00:00 elapsed, about 00:00 left, residual_J=1.2e+03",
        "DP: 37 %, 00:00 elapsed, about 00:00 left, residual_J=1.2e+03",  # closed early
    ]


def test_off_a_terminal_an_iterable_and_a_disabled_bar(lines):
    assert list(progress_bar(range(3), desc="DAgger", unit="round", file=io.StringIO())) == [
        0,
        1,
        2,
    ]
    assert list(progress_bar(range(3), desc="quiet", disable=True, file=io.StringIO())) == [0, 1, 2]
    assert [line.split(",")[0] for line in lines] == [
        "DAgger: 1/3 rounds (33 %)",
        "DAgger: 2/3 rounds (67 %)",
        "DAgger: 3/3 rounds (100 %)",
    ]


def test_on_a_terminal_a_bar_redrawn_in_place(lines):
    master, slave = pty.openpty()
    try:
        with os.fdopen(slave, "w", closefd=False) as terminal:
            bar = progress_bar(total=3, desc="solving", unit="task", file=terminal)
            for _ in range(3):
                bar.update(1)
            bar.close()
            terminal.flush()
        drawn = b""
        while select.select([master], [], [], 0.5)[0]:
            drawn += os.read(master, 65536)
    finally:
        os.close(master)
        os.close(slave)
    assert drawn.startswith(b"\rsolving:   0%|") and b"0/3 [" in drawn
    assert lines == []


def test_a_cli_run_into_a_pipe_writes_log_lines_not_carriage_returns(tmp_path):
    config = tmp_path / "coarse.toml"
    config.write_text(
        "[dp]\ngap_step_m = 40.0\nspeed_step_mps = 2.0\ntolerance_J = 50.0\ndiscount = 0.99\n"
    )
    argv = ["dp", "solve", "--config", str(config), "--out", str(tmp_path / "dp")]
    done = subprocess.run(
        [sys.executable, "-m", "ecoacc_codegen", *argv, "--train-cycles", "us06"],
        capture_output=True,
        timeout=300,
        check=False,
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert done.returncode == 0, done.stderr.decode()[-2000:]
    assert b"\r" not in done.stdout and b"\r" not in done.stderr
    assert b"dp solve: 1/1 task (100 %), " in done.stdout
    assert done.stderr == b""
