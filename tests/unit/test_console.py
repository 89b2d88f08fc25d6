"""The console (zenvio.console, zenvio.lifecycle): tqdm progress off a terminal, -v / -q
before or after the subcommand, one-line errors for Zenoh and MCAP failures, the fleet's
failure summary."""
from __future__ import annotations

import argparse
import io
import json
from pathlib import Path

import pytest

from zenvio.cli import fleet as fleet_cli
from zenvio.cli.main import COMMANDS, _command_of, build_parser
from zenvio.console import Progress, progress_bar, step_printer
from zenvio.lifecycle import dispatch, global_flags_first, one_line


def parse(*argv: str) -> argparse.Namespace:
    argv = global_flags_first(list(argv))
    return build_parser(_command_of(argv)).parse_args(argv)


# ---------------------------------------------------------------- -v / -q anywhere
@pytest.mark.parametrize("argv, quiet, verbose", [
    (("-q", "run", "--report", "r.json"), True, 0),
    (("run", "--report", "r.json", "-q"), True, 0),
    (("run", "--quiet", "--report", "r.json", "-v"), True, 1),
    (("sim", "--out", "x.mcap", "-v"), False, 1),
    (("-vv", "sim", "--out", "x.mcap"), False, 2),
    (("merge", "p", "--report", "r.json", "--quiet"), True, 0),
    (("track", "folder", "--out", "t.mcap", "-q"), True, 0),
    (("agent", "--synthetic", "1", "-q"), True, 0),
    (("fleet", "--report", "r.json", "-q"), True, 0),
    (("hub", "-v"), False, 1),
])
def test_verbose_and_quiet_parse_before_or_after_the_subcommand(argv, quiet, verbose):
    args = parse(*argv)
    assert (args.quiet, args.verbose) == (quiet, verbose)
    assert args.command == next(a for a in argv if not a.startswith("-"))


def test_no_subcommand_defines_quiet_or_verbose_again():
    # a subcommand's own -q default would overwrite the top-level value (argparse copies it over)
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert set(COMMANDS) <= set(sub.choices)
    for name, p in sub.choices.items():
        flags = {s for a in p._actions for s in a.option_strings}
        assert not flags & {"-q", "--quiet", "-v", "--verbose"}, name


# ---------------------------------------------------------------- progress (tqdm)
def test_progress_off_a_terminal_writes_sparse_plain_lines():
    out = io.StringIO()
    calls = []
    bar = Progress("agent 0", stream=out, status=lambda: calls.append(1) or "1.00x real time")
    for k in range(1, 401):
        bar(k, 400)
    text = out.getvalue()
    lines = text.splitlines()
    assert "\r" not in text
    assert 3 <= len(lines) <= 5, lines  # each quarter (the time limit, 5 s, is not reached) and the last
    assert "400/400" in lines[-1] and "1.00x real time" in lines[-1]
    assert len(calls) == len(lines)  # the status is computed only for a line drawn
    bar(400, 400)  # closed: nothing more
    assert out.getvalue() == text


def test_progress_of_unknown_length_ends_on_close_and_quiet_is_silent():
    out = io.StringIO()
    bar = Progress("stream", stream=out)
    for k in range(1, 30):
        bar(k, 0)
    bar.close()
    assert "29" in out.getvalue().splitlines()[-1]
    assert progress_bar("x", quiet=True) is None
    quiet = io.StringIO()
    step_printer("merge", quiet=True, stream=quiet)("hidden")
    step_printer("merge", stream=quiet)("shown")
    assert quiet.getvalue().startswith("[merge") and quiet.getvalue().rstrip().endswith("] shown")


# ---------------------------------------------------------------- one-line errors
def _raising(exc):
    def func(_args):
        raise exc
    return func


def _library_error(module: str, message: str) -> Exception:
    cls = type("ZError" if module == "zenoh" else "InvalidMagic", (Exception,), {"__module__": module})
    return cls(message)


@pytest.mark.parametrize("exc, code, origin", [
    (_library_error("zenoh", "Can not create a new TCP listener\n  bound to tcp/127.0.0.1:7447 at /x/tcp.rs:61."),
     1, "zenoh"),
    (_library_error("mcap.exceptions", "not a valid MCAP file, invalid magic"), 2, "mcap"),
    (ValueError("--speed -1: must be > 0"), 2, None),
])
def test_zenoh_and_mcap_failures_become_one_line(exc, code, origin, capsys):
    args = argparse.Namespace(command="agent", verbose=0, quiet=False, func=_raising(exc))
    assert dispatch(argparse.ArgumentParser(), args) == code
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("zenvio agent: error: ")
    assert ".rs:" not in err and (origin is None or f"error: {origin}: " in err)


def test_other_errors_keep_their_traceback():
    args = argparse.Namespace(command="agent", verbose=0, quiet=False, func=_raising(RuntimeError("bug")))
    with pytest.raises(RuntimeError):
        dispatch(argparse.ArgumentParser(), args)
    assert one_line(RuntimeError("a\n  b")) == "a b"


# ---------------------------------------------------------------- fleet failures
def test_failed_fleet_agents_give_a_summary_not_ate_nan(tmp_path, monkeypatch, capsys):
    work = tmp_path / "work"
    work.mkdir()
    (work / "agent_1.log").write_text("starting\nzenvio agent: error: --speed -1.0: must be > 0\n")
    report = {"variant": "indp-slam", "agents": [], "average": {}}
    monkeypatch.setattr(fleet_cli, "run_fleet", lambda recording, options, stop: {
        "report": report, "exit_codes": {0: 0, 1: 2}, "workdir": work, "pids": []})
    args = parse("fleet", "--synthetic-agents", "2", "--workdir", str(work), "--report", str(tmp_path / "r.json"))
    assert args.func(args) == 1
    out = capsys.readouterr()
    assert "ATE" not in out.out + out.err
    first, *rest = out.err.splitlines()
    assert first.startswith("zenvio fleet: error: 1 agent(s) failed: agent 1 (exit 2); logs: ")
    assert str(work / "agent_1.log") in first
    assert rest == ["  agent 1: zenvio agent: error: --speed -1.0: must be > 0"]
    assert json.loads((tmp_path / "r.json").read_text())["variant"] == "indp-slam"


def test_fleet_children_get_absolute_paths(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    options = fleet_cli.FleetOptions(fleet="abs", workdir="rel/work")
    fleet = fleet_cli.Fleet("rel/rec.mcap", [0, 1], options, "rel/work")
    cmd = fleet.command(1, 1)
    for flag in ("--input", "--events", "--report", "--estimates"):
        value = cmd[cmd.index(flag) + 1]
        assert Path(value).is_absolute() and Path(value).parent.name in ("rel", "work"), (flag, value)
        assert Path(value).is_relative_to(Path.cwd()), (flag, value)
