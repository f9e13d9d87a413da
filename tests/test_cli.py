"""Tests of cli.py: a reader that closes `mldt`'s stdout early (`mldt ... | head`) ends the command
quietly with SIGPIPE's exit status, while a broken pipe that is not stdout keeps its traceback."""
from __future__ import annotations

import argparse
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
