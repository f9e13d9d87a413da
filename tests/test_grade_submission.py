"""Reading untrusted submission files (submission.py): limits, encodings, malformed and hostile lines.

Every case checks the exact line number of the problem and that the lines after it are still read."""
from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from submission import Limits, SubmissionError, read_submission

GOOD = {"task_id": "t1", "plan": ["[walk] <kitchen> (1)"]}


def line(obj) -> bytes:
    return json.dumps(obj).encode("utf-8") + b"\n"


def good(task_id: str) -> bytes:
    return line({"task_id": task_id, "plan": ["[walk] <kitchen> (1)"]})


def write(tmp_path: Path, data: bytes, name: str = "sub.jsonl") -> Path:
    path = tmp_path / name
    path.write_bytes(data)
    return path


def problems(sub) -> list[tuple]:
    return [(p.line, p.code) for p in sub.problems]


def ids(sub) -> list[str]:
    return [e.task_id for e in sub.entries]


def test_valid_lines_become_entries_in_file_order(tmp_path):
    data = good("b") + b"\n   \n" + line({"task_id": "a", "output": "walk('x(id:1)')"}) \
        + line({"task_id": "c", "output": ["one", "two"]})
    sub = read_submission(write(tmp_path, data))
    assert ids(sub) == ["b", "a", "c"] and sub.problems == ()
    assert [e.line for e in sub.entries] == [1, 4, 5]          # blank lines count, are not problems
    assert sub.entries[0].plan == ("[walk] <kitchen> (1)",) and sub.entries[0].output is None
    assert sub.entries[1].output == ("walk('x(id:1)')",) and not sub.entries[1].output_is_list
    assert sub.entries[2].output == ("one", "two") and sub.entries[2].output_is_list
    assert sub.name == "sub.jsonl" and sub.bytes_read == len(data)


def test_sha256_is_of_the_file_bytes(tmp_path):
    import hashlib
    data = good("a") + good("b")
    assert read_submission(write(tmp_path, data)).sha256 == hashlib.sha256(data).hexdigest()


def test_malformed_json_is_reported_with_line_and_rest_still_read(tmp_path):
    data = good("a") + b'{"task_id": "b", "plan": ["[walk] <x> (1)"\n' + b"not json at all\n" + good("c")
    sub = read_submission(write(tmp_path, data))
    assert ids(sub) == ["a", "c"]
    assert problems(sub) == [(2, "json"), (3, "json")]
    assert sub.problems[0].task_id == "b"          # told from the line, for the task's feedback
    assert "column" in sub.problems[0].message


def test_a_malformed_line_names_its_task_even_when_the_id_comes_after_a_long_output(tmp_path):
    long_first = b'{"output": "' + b"walk('kitchen(id:1)')\\n" * 500 + b'", "task_id": "b", }\n'
    sub = read_submission(write(tmp_path, good("a") + long_first))
    assert problems(sub) == [(2, "json")] and sub.problems[0].task_id == "b"


@pytest.mark.parametrize("obj, fragment", [
    ([1, 2], "is a list"),
    ("just a string", "is a string"),
    ({"plan": []}, '"task_id" is missing'),
    ({"task_id": 7, "plan": []}, '"task_id" is a number'),
    ({"task_id": "", "plan": []}, "non-empty string"),
    ({"task_id": "a"}, 'exactly one of "plan" or "output"'),
    ({"task_id": "a", "plan": [], "output": ""}, 'exactly one of "plan" or "output"'),
    ({"task_id": "a", "plan": "[walk] <x> (1)"}, "expected a list of script lines"),
    ({"task_id": "a", "plan": ["[walk] <x> (1)", 5]}, "plan step 2 is a number"),
    ({"task_id": "a", "plan": [["nested"]]}, "plan step 1 is a list"),
    ({"task_id": "a", "plan": ["[walk] <x> (1)\n[grab] <y> (2)"]}, "line break"),
    ({"task_id": "a", "output": {"text": "x"}}, '"output" is an object'),
    ({"task_id": "a", "output": ["ok", None]}, "output part 2 is null"),
])
def test_schema_errors_name_the_field(tmp_path, obj, fragment):
    sub = read_submission(write(tmp_path, good("first") + line(obj) + good("last")))
    assert ids(sub) == ["first", "last"]
    assert problems(sub) == [(2, "schema")]
    assert fragment in sub.problems[0].message


def test_limits_on_plans_and_outputs(tmp_path):
    limits = Limits(plan_steps=3, step_chars=20, output_chars=10, output_parts=2)
    data = (line({"task_id": "a", "plan": ["[walk] <x> (1)"] * 4})
            + line({"task_id": "b", "plan": ["[walk] <" + "x" * 30 + "> (1)"]})
            + line({"task_id": "c", "output": "y" * 11})
            + line({"task_id": "d", "output": ["a", "b", "c"]})
            + line({"task_id": "e", "output": ["12345", "67890"]})
            + line({"task_id": "f", "plan": ["[walk] <x> (1)"] * 3}))
    sub = read_submission(write(tmp_path, data), limits)
    assert ids(sub) == ["e", "f"]
    assert problems(sub) == [(1, "limit"), (2, "schema"), (3, "limit"), (4, "limit")]
    assert "4 steps (the limit is 3)" in sub.problems[0].message
    assert [p.task_id for p in sub.problems] == ["a", "b", "c", "d"]


def test_utf8_bom_is_skipped_with_a_note(tmp_path):
    sub = read_submission(write(tmp_path, b"\xef\xbb\xbf" + good("a") + good("b")))
    assert ids(sub) == ["a", "b"]
    assert problems(sub) == [(1, "encoding")] and "byte-order mark" in sub.problems[0].message


def test_a_bom_inside_the_file_is_ignored(tmp_path):     # files joined with `cat`
    sub = read_submission(write(tmp_path, good("a") + b"\xef\xbb\xbf" + good("b")))
    assert ids(sub) == ["a", "b"] and sub.problems == ()


@pytest.mark.parametrize("codec", ["utf-16", "utf-16-be"])
def test_utf16_with_bom_is_decoded_and_graded(tmp_path, codec):
    text = (good("a") + good("é") + b"oops\r\n" + good("c")).decode("utf-8")
    data = text.encode(codec) if codec == "utf-16" else b"\xfe\xff" + text.encode(codec)
    sub = read_submission(write(tmp_path, data))
    assert ids(sub) == ["a", "é", "c"]
    assert problems(sub) == [(1, "encoding"), (3, "json")]
    assert "UTF-16" in sub.problems[0].message


def test_nul_bytes_and_invalid_utf8_are_per_line(tmp_path):
    data = (good("a") + b'{"task_id": "b", "plan": []}\x00\n'
            + b'{"task_id": "c", "plan": ["[walk] <caf\xe9> (1)"]}\n' + good("d"))
    sub = read_submission(write(tmp_path, data))
    assert ids(sub) == ["a", "d"]
    assert problems(sub) == [(2, "encoding"), (3, "encoding")]
    assert "NUL" in sub.problems[0].message and sub.problems[0].task_id == "b"
    assert "0xe9" in sub.problems[1].message and sub.problems[1].task_id == "c"


@pytest.mark.parametrize("codec", ["utf-16-le", "utf-16-be"])
def test_utf16_without_bom_is_told_by_its_nul_bytes(tmp_path, codec):
    sub = read_submission(write(tmp_path, (good("a") + good("b")).decode().encode(codec)))
    assert ids(sub) == ["a", "b"]
    assert problems(sub) == [(1, "encoding")] and "without byte-order mark" in sub.problems[0].message


def test_nul_bytes_after_the_start_are_per_line(tmp_path):
    data = good("a") + "\n".join(['{"task_id": "b", "plan": []}'] * 2).encode("utf-16-le") + b"\n" + good("c")
    sub = read_submission(write(tmp_path, data))
    assert ids(sub) == ["a", "c"]
    assert [code for _, code in problems(sub)] == ["encoding"] * 2
    assert all("UTF-16" in p.message for p in sub.problems)


def test_crlf_line_endings_are_fine(tmp_path):
    data = (good("a") + good("b")).replace(b"\n", b"\r\n")
    sub = read_submission(write(tmp_path, data))
    assert ids(sub) == ["a", "b"] and sub.problems == ()


def test_old_mac_line_ends_get_a_hint(tmp_path):
    sub = read_submission(write(tmp_path, (good("a") + good("b")).replace(b"\n", b"\r")))
    assert sub.entries == () and problems(sub) == [(1, "json")]
    assert "carriage returns" in sub.problems[0].message and sub.problems[0].task_id == "a"


def test_last_line_without_newline_is_read(tmp_path):
    sub = read_submission(write(tmp_path, good("a") + good("b").rstrip(b"\n")))
    assert ids(sub) == ["a", "b"] and sub.problems == ()


def test_over_long_lines_are_skipped_and_the_limit_is_exact(tmp_path):
    limits = Limits(line_bytes=1000, step_chars=1000)
    long_line = line({"task_id": "big", "plan": ["[walk] <x> (1)"] * 200})
    assert len(long_line) > 2000
    pad = 1000 - (len(line({"task_id": "edge", "plan": [""]})) - 1)
    edge = line({"task_id": "edge", "plan": ["x" * pad]})   # exactly the limit, then CRLF
    assert len(edge) - 1 == 1000
    over = line({"task_id": "over", "plan": ["x" * (pad + 1)]})
    data = good("a") + long_line + edge.replace(b"\n", b"\r\n") + over + good("b")
    sub = read_submission(write(tmp_path, data), limits)
    assert ids(sub) == ["a", "edge", "b"]
    assert problems(sub) == [(2, "line_too_long"), (4, "line_too_long")]
    assert [p.task_id for p in sub.problems] == ["big", "over"]


def test_too_many_lines_stops_reading_there(tmp_path):
    data = b"".join(good(f"t{i}") for i in range(10))
    sub = read_submission(write(tmp_path, data), Limits(lines=4))
    assert ids(sub) == ["t0", "t1", "t2", "t3"]
    assert problems(sub) == [(5, "too_many_lines")]


def test_file_over_the_byte_limit_grades_the_complete_lines_before_it(tmp_path):
    data = b"".join(good(f"t{i}") for i in range(10))
    cap = len(good("t0")) * 3 + 5                  # three whole lines and a piece of the fourth
    sub = read_submission(write(tmp_path, data), Limits(file_bytes=cap))
    assert ids(sub) == ["t0", "t1", "t2"]
    assert problems(sub) == [(4, "file_too_big")]
    assert sub.bytes_read == cap


def test_file_cut_exactly_at_a_line_end(tmp_path):
    data = b"".join(good(f"t{i}") for i in range(5))
    sub = read_submission(write(tmp_path, data), Limits(file_bytes=len(good("t0")) * 2))
    assert ids(sub) == ["t0", "t1"] and problems(sub) == [(3, "file_too_big")]


def test_hostile_json(tmp_path):
    deep = b"[" * 100_000 + b"]" * 100_000 + b"\n"
    huge_int = b'{"task_id": "h", "plan": [], "n": ' + b"9" * 5000 + b"}\n"
    inf = b'{"task_id": 1e999999, "plan": []}\n'
    surrogate = b'{"task_id": "s", "plan": ["[walk] <\\ud800> (1)"]}\n'
    sur_id = b'{"task_id": "\\udfff", "plan": []}\n'
    data = deep + huge_int + inf + surrogate + sur_id + good("ok")
    sub = read_submission(write(tmp_path, data))
    assert ids(sub) == ["ok"]
    assert problems(sub) == [(1, "json"), (2, "json"), (3, "schema"), (4, "schema"), (5, "schema")]
    assert "nested too deeply" in sub.problems[0].message
    assert "digits" in sub.problems[1].message
    assert "surrogate" in sub.problems[3].message


def test_code_like_strings_are_only_data(tmp_path):
    marker = tmp_path / "pwned"
    payload = f"__import__('os').system('touch {marker}')"
    data = line({"task_id": payload, "plan": [payload, "{{7*7}}", "../../etc/passwd"]}) \
        + line({"task_id": "b", "output": f"eval({payload!r})\n<script>alert(1)</script>"})
    sub = read_submission(write(tmp_path, data))
    assert ids(sub) == [payload, "b"] and not marker.exists()


def test_unreadable_paths_are_errors_not_crashes(tmp_path):
    with pytest.raises(SubmissionError, match="cannot read"):
        read_submission(tmp_path / "absent.jsonl")
    with pytest.raises(SubmissionError, match="not a regular file"):
        read_submission(tmp_path)
    if hasattr(os, "mkfifo"):
        fifo = tmp_path / "pipe.jsonl"
        os.mkfifo(fifo)
        with pytest.raises(SubmissionError, match="not a regular file"):
            read_submission(fifo)               # would block forever if opened
    if os.path.exists("/proc/self/mem"):        # a regular file whose first read fails with EIO
        with pytest.raises(SubmissionError, match="cannot read submission 'mem' after 0 bytes: Input/output"):
            read_submission("/proc/self/mem")


def test_documented_limits_hold_a_generous_honest_submission(tmp_path):
    # 400 tasks of 100-step plans in one file (about 2 MB) are read whole, with no problem
    step = "[putin] <cutleryfork> (1234) <dishwasher> (152)"
    path = tmp_path / "generous.jsonl"
    path.write_bytes(b"".join(line({"task_id": f"indistribution-{i:04d}", "plan": [step] * 100})
                              for i in range(400)))
    submission = read_submission(path)
    assert len(submission.entries) == 400 and submission.problems == ()
    assert submission.bytes_read == path.stat().st_size
