"""Specification: every tool checks every value before it starts anything (issue #10).

For each bad value the tool must exit 2 with exactly one line (stdout and stderr together) that
names the option, print no traceback, and start and write nothing (the working folder, where
the outputs would go, is unchanged). The table is the issue's own reproductions plus, for every
option each tool declares (firmware_py.rt.params), the bad values its kind admits: a
non-number, NaN, inf, a negative or zero value where the range excludes it, a huge one, a
fraction for a whole number, an unwritable or wrong output path, a missing input file or
folder, a wrong choice. The whole table (about 600 rows) runs through each tool's entry point
in-process; the issue's rows and one row per tool and category run as real processes.
"""
from __future__ import annotations

import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from firmware_py.config import NodeConfig
from firmware_py.rt.params import flag_of, specs
from plant_sim.drive_config import DriveConfig
from tools import hil
from tools.bench import BenchOptions
from tools.campaign.cli import CampaignOptions
from tools.faults.cmd import FaultsOptions
from tools.gains_cmd import GainsOptions
from tools.inject import AttackerOptions
from tools.report import ReportOptions
from tools.study import StudyOptions

ROOT = Path(__file__).resolve().parent.parent
GAIN = str(ROOT / "gains" / "paper-aem-dsmc-1000hz.json")
UNWRITABLE_DIR = "/proc/dsmc-nowhere/out"
"""procfs: no file can be made there, not even by root (os.access would say yes to root)"""
MISSING_FILE = "/nonexistent/dsmc/input.json"
DSMC = [sys.executable, "-m", "tools.cli"]


def _violates(s, x: float) -> bool:
    return ((s.gt is not None and not x > s.gt) or (s.ge is not None and not x >= s.ge)
            or (s.lt is not None and not x < s.lt) or (s.le is not None and not x <= s.le))


def bad_values(f, s) -> list[tuple[str, str]]:
    """(category, text) of the bad values a declared parameter admits."""
    if s.kind == "bool" or not s.cli:
        return []
    if s.path in ("out",):
        return [("unwritable path", UNWRITABLE_DIR + "/f.json"), ("a folder for a file", "/")]
    if s.path == "outdir":
        return [("unwritable path", UNWRITABLE_DIR), ("a file for a folder", "/etc/passwd")]
    if s.path == "in":
        return [("missing file", MISSING_FILE)]
    if s.path == "indir":
        return [("missing folder", "/nonexistent/dsmc")]
    if s.choices:
        return [("wrong choice", "bogus")]
    if s.kind in ("float", "int"):
        out = [("non-number", "abc"), ("NaN", "nan"), ("inf", "inf")]
        if _violates(s, -1.0):
            out.append(("negative", "-1"))
        if _violates(s, 0.0):
            out.append(("zero", "0"))
        if s.le is not None or s.lt is not None:
            out.append(("huge", "1e300"))
        if s.kind == "int":
            out.append(("fraction", "2.5"))
        return out
    if s.kind == "floats":
        n = s.length or 1
        out = [("non-number", ",".join(["abc"] * n)), ("NaN", ",".join(["nan"] * n))]
        if s.length:
            out.append(("wrong count", ",".join(["1"] * (n + 1))))
        if _violates(s, -1.0):
            out.append(("negative", ",".join(["-1"] * n)))
        if s.le is not None:
            out.append(("huge", ",".join(["1e300"] * n)))
        return out
    if s.kind == "cpus":
        return [("non-number", "abc"), ("a CPU this process may not use", "4095")]
    return []


def _cases(tool: str, argv: list[str], cls, only=None) -> list[tuple]:
    rows = []
    for f, s in specs(cls):
        if only is not None and f.name not in only:
            continue
        flag = f.name if s.positional else flag_of(f, s)
        for cat, text in bad_values(f, s):
            args = [text] if s.positional else [f"{flag}={text}"]
            rows.append((tool, cat, flag, argv + args))
    return rows


NODE = [sys.executable, "-m", "firmware_py", "--bus", "virtual:t", "--gains", GAIN]
DRIVE = [sys.executable, "-m", "plant_sim", "--bus", "virtual:t"]
ATTACKER = [sys.executable, "-m", "tools.inject", "--bus", "virtual:t", "--spec", "flood:rate_hz=10,count=1@bus"]


def issue_rows(tmp: Path) -> list[tuple]:
    """The issue's reproductions, as they were reported: (tool, category, option, argv)."""
    out = str(tmp / "work" / "out")
    node, drive = NODE, DRIVE
    return [
        ("dsmc study", "negative", "--duration", DSMC + ["study", "--out", out, "--duration", "-1"]),
        ("dsmc study", "zero", "--duration", DSMC + ["study", "--out", out, "--duration", "0"]),
        ("dsmc study", "zero", "--substeps", DSMC + ["study", "--out", out, "--substeps", "0"]),
        ("dsmc study", "non-number", "--sweep-rates", DSMC + ["study", "--out", out, "--sweep-rates", "abc"]),
        ("dsmc study", "missing folder", "--gains-dir", DSMC + ["study", "--out", out, "--gains-dir", "/nonexistent"]),
        ("dsmc study", "too long a run", "--duration", DSMC + ["study", "--out", out, "--duration", "3000"]),
        ("dsmc gains", "zero", "--rate", DSMC + ["gains", "--rate", "0", "--out", out + ".json"]),
        ("dsmc gains", "incomplete", "--alpha", DSMC + ["gains", "--alpha", "0.3", "--out", out + ".json"]),
        ("dsmc hil", "zero", "--rate", DSMC + ["hil", "--out", out, "--rate", "0"]),
        ("dsmc hil", "NaN", "--baseline-s", DSMC + ["hil", "--out", out, "--baseline-s", "nan"]),
        ("dsmc hil", "huge", "--duration", DSMC + ["hil", "--out", out, "--duration", "1e9"]),
        ("dsmc hil", "NaN", "--position-timeout-ms", DSMC + ["hil", "--out", out, "--position-timeout-ms", "nan"]),
        ("dsmc hil", "negative", "--position-timeout-ms", DSMC + ["hil", "--out", out, "--position-timeout-ms", "-5"]),
        ("dsmc hil", "bus not here", "--bus", DSMC + ["hil", "--out", out, "--bus", "socketcan:vcan9"]),
        ("dsmc hil", "unwritable path", "--out", DSMC + ["hil", "--out", UNWRITABLE_DIR]),
        ("dsmc report", "not an MCAP", "logs", DSMC + ["report", str(ROOT / "README.md"), "--out", out]),
        ("dsmc campaign", "bad address", "--scheduler", DSMC + ["campaign", "--spec", GAIN, "--out", out,
                                                                  "--scheduler", "tcp://nowhere"]),
        ("dsmc bench", "unknown suite", "--only", DSMC + ["bench", "--only", "nosuch"]),
        ("dsmc bench", "not with --check", "--loop-keep-turns",
         DSMC + ["bench", "--check", str(ROOT / "tools" / "bench_baseline.json"), "--loop-keep-turns", "--out", out]),
        ("dsmc dbc", "two actions", "--write", DSMC + ["dbc", "--write", "--check"]),
        ("python -m firmware_py", "unwritable path", "--log", node + ["--log", UNWRITABLE_DIR + "/c.mcap"]),
        ("python -m firmware_py", "unwritable path", "--summary", node + ["--summary", UNWRITABLE_DIR + "/c.json"]),
        ("python -m plant_sim", "unwritable path", "--log", drive + ["--log", UNWRITABLE_DIR + "/d.mcap"]),
    ]


def table(tmp: Path) -> list[tuple]:
    """(tool, category, the option the line must name, argv) of every bad value: the issue's
    rows first, then those derived from every tool's declarations."""
    mcap = tmp / "in" / "session.mcap"
    out = str(tmp / "work" / "out")
    node, drive = NODE, DRIVE
    rows = issue_rows(tmp)
    rows += _cases("dsmc study", DSMC + ["study", "--out", out], StudyOptions)
    rows += _cases("dsmc gains", DSMC + ["gains", "--out", out + ".json"], GainsOptions)
    rows += _cases("dsmc report", DSMC + ["report", str(mcap)], ReportOptions)
    rows += _cases("dsmc bench", DSMC + ["bench", "--out", out], BenchOptions)
    rows += _cases("dsmc campaign", DSMC + ["campaign", "--spec", GAIN, "--out", out], CampaignOptions)
    rows += _cases("dsmc hil", DSMC + ["hil", "--out", out], hil.HilOptions)
    rows += _cases("dsmc hil", DSMC + ["hil", "--out", out], NodeConfig, only=set(hil.CONTROLLER_OPTIONS) - {"bus"})
    rows += _cases("dsmc hil", DSMC + ["hil", "--out", out], DriveConfig, only=hil.DRIVE_OPTIONS)
    rows += _cases("python -m firmware_py", node, NodeConfig, only={f.name for f, _ in specs(NodeConfig)} - {"gains"})
    rows += _cases("python -m plant_sim", drive, DriveConfig)
    rows += _cases("dsmc faults", DSMC + ["faults", "--out", out], FaultsOptions)
    rows += _cases("python -m tools.inject", ATTACKER, AttackerOptions, only={"out", "cpu", "start_on"})
    rows += [("dsmc hil", "bad fault spec", "--inject", DSMC + ["hil", "--out", out, "--inject", "drop:rate=2@drive.rx"]),
             ("python -m tools.inject", "bad fault spec", "--spec", ATTACKER[:-2] + ["--spec", "drop:rate=1@drive.rx"])]
    return rows


def _snapshot(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*")}


def _folders(tmp: Path) -> None:
    (tmp / "in").mkdir()
    (tmp / "work").mkdir()
    from mcap.writer import Writer

    with open(tmp / "in" / "session.mcap", "wb") as fh:
        w = Writer(fh)
        w.start()
        w.finish()


def representatives(rows: list[tuple]) -> list[tuple]:
    """The issue's own rows, then the first row of every (tool, category) pair: what runs as a
    real process (the full table runs in-process, through the same entry points)."""
    n_issue = len(issue_rows(Path("/")))
    seen, out = set(), []
    for i, row in enumerate(rows):
        key = (row[0], row[1])
        if i < n_issue or key not in seen:
            out.append(row)
            seen.add(key)
    return out


def _in_process(argv: list[str], capsys) -> tuple[int, str]:
    """Run one command line through the entry point its process would run; (exit code, output)."""
    if argv[1:3] == ["-m", "tools.cli"]:
        from tools.cli import main
    elif argv[1:3] == ["-m", "firmware_py"]:
        from firmware_py.__main__ import main
    elif argv[1:3] == ["-m", "tools.inject"]:
        from tools.inject import main
    else:
        from plant_sim.__main__ import main
    try:
        code = main(argv[3:])
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    cap = capsys.readouterr()
    return code, cap.out + cap.err


def _verdict(row, code: int, output: str) -> str | None:
    tool, cat, flag, argv = row
    lines = output.strip().splitlines()
    if code == 2 and len(lines) == 1 and flag in lines[0] and "Traceback" not in output:
        return None
    return f"{tool} {cat} {' '.join(argv[3:])}: exit {code}: {output[-300:]!r}"


def test_every_bad_value_of_every_option_exits_2_with_one_line_naming_it(tmp_path, capsys, monkeypatch):
    _folders(tmp_path)
    rows = table(tmp_path)
    monkeypatch.chdir(tmp_path / "work")
    before = _snapshot(tmp_path / "work")
    bad = [v for row in rows if (v := _verdict(row, *_in_process(row[3], capsys)))]
    assert not bad, f"{len(bad)} of {len(rows)}:\n" + "\n".join(bad[:30])
    assert _snapshot(tmp_path / "work") == before  # nothing written
    tools = {row[0] for row in rows}
    assert tools == {"dsmc study", "dsmc gains", "dsmc report", "dsmc bench", "dsmc campaign", "dsmc dbc",
                     "dsmc hil", "python -m firmware_py", "python -m plant_sim", "dsmc faults",
                     "python -m tools.inject"}
    assert {"non-number", "NaN", "inf", "negative", "zero", "huge", "unwritable path", "missing file",
            "wrong choice"} <= {row[1] for row in rows}
    assert len(rows) >= 85


def test_the_wording_is_the_same_for_every_tool(tmp_path, capsys, monkeypatch):
    """NaN gets one message whatever the tool and the option: the declaration's range."""
    _folders(tmp_path)
    monkeypatch.chdir(tmp_path / "work")
    for row in table(tmp_path):
        tool, cat, flag, argv = row
        if cat == "NaN" and "," not in argv[-1]:
            _, out = _in_process(argv, capsys)
            assert f"{flag} nan: " in out and "must be a finite number" in out, (tool, out)


@pytest.fixture(scope="module")
def processes(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("badvalues")
    _folders(tmp)
    rows = representatives(table(tmp))
    before = _snapshot(tmp / "work")
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}

    def run(row):
        r = subprocess.run(row[3], cwd=tmp / "work", capture_output=True, text=True, timeout=120, env=env)
        return row, r

    with ThreadPoolExecutor(max_workers=2) as pool:
        done = list(pool.map(run, rows))
    return done, before, _snapshot(tmp / "work")


@pytest.mark.integration
def test_as_real_processes_every_tool_and_category_exits_2_with_one_line(processes):
    done, _, _ = processes
    bad = [v for row, r in done if (v := _verdict(row, r.returncode, r.stdout + r.stderr))]
    assert not bad, f"{len(bad)} of {len(done)}:\n" + "\n".join(bad[:30])
    assert len(done) >= 60


@pytest.mark.integration
def test_as_real_processes_nothing_is_started_or_written(processes):
    _, before, after = processes
    assert after == before


@pytest.mark.integration
def test_good_values_of_the_same_options_still_run(tmp_path):
    """The checks refuse only what is bad: the same tool with good values does its work."""
    r = subprocess.run(DSMC + ["study", "--out", str(tmp_path / "s"), "--duration", "0.1", "--substeps", "2",
                               "--sweep-rates", "500", "--no-figures", "--quiet"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert (tmp_path / "s" / "study.json").exists()
