"""Tests of cli.py: a reader that closes `mldt`'s stdout early (`mldt ... | head`) ends the command
quietly with SIGPIPE's exit status, while a broken pipe that is not stdout keeps its traceback."""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import cli  # noqa: E402

PRINT_PROMPTS = [sys.executable, "-m", "cli", "prompts", "--method", "react", "--demos", "3"]


def test_closed_stdout_ends_quietly_with_sigpipe_status():
    read_end, write_end = os.pipe()
    os.close(read_end)              # the reader is gone before the first line is printed
    try:
        proc = subprocess.run(PRINT_PROMPTS, cwd=ROOT, stdout=write_end, stderr=subprocess.PIPE,
                              text=True, timeout=300)
    finally:
        os.close(write_end)
    assert proc.returncode == 141, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "BrokenPipeError" not in proc.stderr


def test_open_stdout_prints_in_full():
    proc = subprocess.run(PRINT_PROMPTS, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("===== react prompt =====")


def test_broken_pipe_elsewhere_is_not_hidden(monkeypatch):
    # A fake command: the real parts cannot break a socket on demand while stdout stays open.
    def broken_socket(_args):
        raise BrokenPipeError("the model server closed the connection")

    def parser_with_fake_command():
        parser = argparse.ArgumentParser(prog="mldt")
        parser.add_subparsers().add_parser("fake").set_defaults(run=broken_socket)
        return parser

    monkeypatch.setattr(cli, "build_parser", parser_with_fake_command)
    with pytest.raises(BrokenPipeError, match="model server"):
        cli.main(["fake"])


def test_a_warning_prints_as_warning_colon_not_pythons_file_and_line(tmp_path):
    """A store with a cut-off last record warns; the command line shows it as `warning: ...`."""
    from conftest import transcript_store
    store = transcript_store(tmp_path, {"kind": "scripted"}, [("p", "an answer", "stop", None),
                                                              ("q", "another", "stop", None)])
    store.path.write_bytes(store.path.read_bytes()[:-10])          # the last record cut off
    done = subprocess.run([sys.executable, "-m", "cli", "complete", "--backend", f"replay:{store.path}",
                           "--max-tokens", "64", "p"],
                          capture_output=True, text=True, timeout=120, cwd=Path(__file__).resolve().parent.parent)
    lines = [line for line in done.stderr.splitlines() if "cut-off last record" in line]
    assert len(lines) == 1 and lines[0].startswith("warning: ") and "UserWarning" not in done.stderr


def test_the_mldt_command_works_from_a_folder_holding_folders_named_like_the_kits_modules(tmp_path):
    """A course folder with `report/` and `transcripts/` in it: `python -m cli` there would import those
    folders in place of the kit's modules; the installed `mldt` command does not look there."""
    for name in ("report", "transcripts", "grade", "sim"):
        (tmp_path / name).mkdir()
    mldt = Path(sys.executable).parent / "mldt"
    done = subprocess.run([str(mldt), "assignment", "--dataset", "indistribution", "--sample", "2", "--seed", "1",
                           "--out", "a.json"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert json.loads((tmp_path / "a.json").read_text())["kind"] == "mldt-assignment"
