"""Tests of remote.py: a real llama_cpp.server on 127.0.0.1 gives the local backend's completions byte
for byte with default settings (three methods, the runaway stop and `until` included), closing a stream
frees the server, and a small stub server plays the error paths a real server cannot produce on demand."""
from __future__ import annotations

import http.server
import json
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import backends  # noqa: E402
import evaluate  # noqa: E402
import fetch  # noqa: E402
from backends import llm  # noqa: E402
from backends import remote  # noqa: E402
import mldt  # noqa: E402
from backends import runaway  # noqa: E402
import runs  # noqa: E402
from conftest import MODEL, SETTINGS, TASKS  # noqa: E402

LINE = "grab plate(id:1) in cabinet(id:2)\n"           # eight of them: SmolLM2 goes on repeating it


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture(scope="module")
def server_url():
    """llama-cpp-python's server with the default model and the local backend's n_ctx, started as
    docs/serving.md starts it, once for the module."""
    try:
        import llama_cpp.server.app  # noqa: F401
    except ImportError as err:
        pytest.skip(f"llama_cpp.server cannot be imported ({err}): install llama-cpp-python[server]")
    if fetch.verify(MODEL) is not None:
        pytest.skip("default model missing: run `make model`")
    port = _free_port()
    cmd = [sys.executable, "-m", "llama_cpp.server", "--model", str(MODEL.path), "--host", "127.0.0.1",
           "--port", str(port), "--n_ctx", str(llm.DEFAULT_N_CTX), "--n_threads", "1", "--n_threads_batch", "1",
           "--interrupt_requests", "False", "--verbose", "False"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    url = f"http://127.0.0.1:{port}/v1"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                urllib.request.urlopen(f"{url}/models", timeout=2).read()
                break
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    pytest.fail(f"llama_cpp.server did not start: {proc.stderr.read().decode()[-2000:]}")
                time.sleep(0.3)
        yield url
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="module")
def local(server_url):
    return backends.open_backend(fetch.DEFAULT_MODEL)


class _Both:
    """Answers from the server and asks the local backend the same call; every pair is kept."""

    def __init__(self, remote, local):
        self.remote, self.local, self.pairs = remote, local, []

    def identity(self):
        return self.remote.identity()

    def complete(self, prompt, max_tokens, stop=(), grammar=None, until=None):
        answer = self.remote.complete(prompt, max_tokens, stop, grammar, until=until)
        self.pairs.append((answer, self.local.complete(prompt, max_tokens, stop, grammar, until=until)))
        return answer


def test_a_default_http_run_gives_the_local_backends_completions_byte_for_byte(server_url, local):
    both = _Both(backends.open_backend(server_url), local)
    for method, options in (("embodied", {}), ("react", {}), ("mldt", {"stop_when_decided": "mldt"})):
        planner = mldt.make_planner(method, max_tokens=24, **options)
        for task in TASKS[:4]:
            planner.plan(task, both)
    assert len(both.pairs) >= 12
    assert [(a.text, a.finish_reason) for a, _ in both.pairs] == [(b.text, b.finish_reason) for _, b in both.pairs]
    assert "length" in {a.finish_reason for a, _ in both.pairs}
    # without usage in the stream, the pieces are counted: one per token, fewer where stop text is held back
    assert all(0 < a.tokens_out <= b.tokens_out for a, b in both.pairs if a.text)


def test_the_runaway_stop_cuts_over_http_where_it_cuts_locally(server_url, local):
    remote = backends.open_backend(server_url)
    assert remote.identity()["loop_stop"] == local.identity()["loop_stop"] == runaway.RULE
    cut, here = remote.complete(LINE * 8, 300, ["\n\n"]), local.complete(LINE * 8, 300, ["\n\n"])
    assert (cut.text, cut.finish_reason) == (here.text, "loop")
    assert runaway.loop_end(cut.text) == len(cut.text) and cut.tokens_out < 300


def test_closing_a_stream_ends_the_servers_work_on_it(server_url):
    remote = backends.open_backend(server_url, loop_stop=False)
    first_line = llm.Until("first-line", lambda text: True)
    cut = remote.complete(LINE * 8, 2000, until=first_line)       # in full: 2,000 tokens, 30 s or more
    assert (cut.text, cut.finish_reason) == (LINE, "decided")
    start = time.perf_counter()
    remote.complete("# task: grab milk(id:401) in fridge(id:140)\n", 8)
    assert time.perf_counter() - start < 10, "the next request waited for the abandoned one"


def test_the_identity_holds_the_served_model_and_every_value_sent(server_url, tmp_path):
    adapter = tmp_path / "served-adapter.gguf"
    adapter.write_bytes(b"GGUF adapter bytes")
    remote = backends.open_backend(server_url, model_sha256=MODEL.sha256, adapter=str(adapter))
    ident = remote.identity()
    assert ident["model"] == MODEL.filename      # llama_cpp.server lists the path it loaded: its file name
    assert ident["adapter"] == adapter.name and ident["adapter_sha256"] == llm.file_sha256(adapter)
    sent = {k: ident[k] for k in ("temperature", "top_k", "top_p", "min_p", "repeat_penalty", "penalty_last_n", "seed")}
    assert sent == {"temperature": 0.0, "top_k": 40, "top_p": 0.95, "min_p": 0.05, "repeat_penalty": 1.0,
                    "penalty_last_n": -1, "seed": 0}
    assert runs.run_name("mldt", ident["model"], None, 3, False, "mldt", http=True) == \
        "mldt-SmolLM2-135M-Instruct.Q4_1-n3-http"
    assert [runs.safe_name(i) for i in ("org/name", "models/X.gguf", "../a b:c")] == ["org_name", "models_X", "_a_b_c"]


def test_parallel_requests_and_shards_over_http_give_the_sequential_records(server_url, tmp_path):
    """Two shards, each with 3 requests in flight, merge into the records of one sequential run."""
    remote = backends.open_backend(server_url)
    planner = mldt.make_planner("embodied", max_tokens=12)
    whole = evaluate.run(TASKS[:4], planner, remote, tmp_path / "whole", SETTINGS, progress=False)
    for part in (1, 2):
        evaluate.run(runs.shard_tasks(TASKS[:4], (part, 2)), planner, remote, tmp_path / f"part{part}",
                     {**SETTINGS, "shard": f"{part}/2"}, progress=False, parallel=3)
    merged = runs.merge(tmp_path / "merged", [tmp_path / "part1", tmp_path / "part2"])
    assert [evaluate.comparable(r) for r in merged] == \
        [evaluate.comparable(r) for r in sorted(whole, key=lambda r: r["task_id"])]
    assert all(r["outputs"] and r["outputs"][0]["tokens_out"] > 0 for r in merged)


def test_http_chat_sends_one_user_message(server_url):
    chat = backends.open_backend(server_url, api="chat", dialect="local")
    answer = chat.complete("Say hello.", 6)
    assert answer.text.strip() and 0 < answer.tokens_out <= 6


def test_http_prompt_too_long_and_a_wrong_path_from_the_real_server(server_url):
    remote = backends.open_backend(server_url, retries=0)
    with pytest.raises(llm.PromptTooLong, match="does not fit"):
        remote.complete("walk to the kitchen and open the fridge. " * 1000, 4)    # over 8,192 tokens
    with pytest.raises(llm.LLMError, match="HTTP 404: check the server URL"):
        backends.open_backend(server_url.rsplit("/", 1)[0] + "/nowhere", retries=0).complete("p", 4)


# ----------------------------------------------------------------------------------------------------
# a stub server for the error paths

class _Stub(http.server.BaseHTTPRequestHandler):
    script: list[tuple[int, object]] = []         # (status, JSON body or a list of stream events), in order
    seen: list[dict] = []

    def do_POST(self):
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        type(self).seen.append({"path": self.path, "auth": self.headers.get("Authorization"), "body": body})
        status, answer = type(self).script.pop(0)
        if isinstance(answer, list):
            raw = "".join(f"data: {e if isinstance(e, str) else json.dumps(e)}\n\n" for e in answer).encode()
        else:
            raw = json.dumps(answer).encode()
        self.send_response(status)
        if status == 429:
            self.send_header("Retry-After", "0")
        self.send_header("Content-Type", "text/event-stream" if isinstance(answer, list) else "application/json")
        self.send_header("Content-Length", str(len(raw)))
        self.end_headers()
        self.wfile.write(raw)

    def log_message(self, *args):
        pass


@pytest.fixture()
def stub():
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Stub)
    # shutdown() waits for the loop's next poll: half a second per test at the default interval
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    _Stub.script, _Stub.seen = [], []
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()


def _events(*pieces, finish="stop", usage=None):
    events = [{"choices": [{"text": p, "finish_reason": None}]} for p in pieces]
    events.append({"choices": [{"text": "", "finish_reason": finish}]})
    if usage:
        events.append({"choices": [], "usage": usage})
    return events + ["[DONE]"]


OK = _events("wa", "lk", usage={"prompt_tokens": 3, "completion_tokens": 1})


def _stub_backend(url, **settings):
    backend = remote.HTTPBackend(url, model="m", backoff=0.001, **settings)
    backend.sleep = lambda seconds: None
    return backend


def test_http_retries_429_and_5xx_then_answers_and_sends_every_setting(stub, monkeypatch):
    monkeypatch.setenv("MLDT_TEST_KEY", "sk-test")
    _Stub.script = [(429, {"error": "slow down"}), (503, {"error": "busy"}), (200, OK)]
    answer = _stub_backend(stub, api_key_env="MLDT_TEST_KEY").complete("p", 4, stop=["\n"])
    assert (answer.text, answer.tokens_in, answer.tokens_out) == ("walk", 3, 1)
    assert len(_Stub.seen) == 3 and _Stub.seen[0]["path"] == "/v1/completions"
    assert _Stub.seen[0]["auth"] == "Bearer sk-test"
    assert _Stub.seen[0]["body"] == {
        "model": "m", "prompt": "p", "max_tokens": 4, "stop": ["\n"], "stream": True,
        "stream_options": {"include_usage": True}, "temperature": 0.0, "top_k": 40, "top_p": 0.95,
        "min_p": 0.05, "repeat_penalty": 1.0, "repetition_penalty": 1.0, "repeat_last_n": -1, "seed": 0}


def test_a_stream_without_usage_counts_its_pieces(stub):
    _Stub.script = [(200, _events("wa", "lk", "s"))]
    answer = _stub_backend(stub).complete("p", 4)
    assert (answer.text, answer.tokens_in, answer.tokens_out, answer.finish_reason) == ("walks", 0, 3, "stop")


def test_a_stream_ending_without_a_finish_reason_is_an_error_not_a_short_answer(stub):
    _Stub.script = [(200, [{"choices": [{"text": "wa", "finish_reason": None}]}, "[DONE]"])]
    with pytest.raises(llm.LLMError, match="without a finish reason.*--interrupt_requests False"):
        _stub_backend(stub).complete("p", 4)


def test_a_streamed_loop_is_cut_where_the_rule_cuts_the_whole_text(stub):
    looped = LINE * 20
    end = runaway.loop_end(looped)
    _Stub.script = [(200, _events(*looped, finish="length"))]       # one character per event
    cut = _stub_backend(stub).complete("p", 300, stop=["\n\n"])
    assert (cut.text, cut.finish_reason, cut.tokens_out) == (looped[:end], "loop", end + 1)


def test_the_chat_dialect_sends_only_what_hosted_apis_take(stub):
    _Stub.script = [(200, [{"choices": [{"delta": {"role": "assistant", "content": "walk"}, "finish_reason": None}]},
                           {"choices": [{"delta": {}, "finish_reason": "length"}]},
                           {"choices": [], "usage": {"prompt_tokens": 9, "completion_tokens": 1}}, "[DONE]"])]
    chat = _stub_backend(stub, api="chat")
    answer = chat.complete("the prompt", 1)
    assert (answer.text, answer.finish_reason, answer.tokens_in) == ("walk", "length", 9)
    body = _Stub.seen[0]["body"]
    assert _Stub.seen[0]["path"] == "/v1/chat/completions" and body["messages"] == [{"role": "user", "content": "the prompt"}]
    assert {k for k in body if k not in ("model", "messages", "max_tokens", "stream", "stream_options")} == \
        {"temperature", "top_p", "seed"}
    assert chat.identity()["top_p"] == 1.0 and "top_k" not in chat.identity()
    with pytest.raises(llm.LLMError, match="openai dialect does not send top_k"):
        _stub_backend(stub, api="chat", top_k=40)


def test_http_gives_up_after_retries(stub):
    _Stub.script = [(500, {"error": "down"})] * 3
    with pytest.raises(llm.LLMError, match="kept failing \\(HTTP 500\\) after 3 tries"):
        _stub_backend(stub, retries=2).complete("p", 4)


@pytest.mark.parametrize("status, body, error, match", [
    (401, {"error": "bad key"}, llm.LLMError, "authentication failed; the environment variable MLDT_NO_KEY is not set"),
    (404, {"error": "no such model"}, llm.LLMError, "HTTP 404: check the server URL"),
    (400, {"error": {"message": "This model's maximum context length is 4097 tokens"}}, llm.PromptTooLong, "does not fit"),
    (400, {"error": "bad"}, llm.LLMError, "HTTP 400"),
])
def test_http_errors_are_clear_and_not_retried(stub, status, body, error, match):
    _Stub.script = [(status, body)]
    with pytest.raises(error, match=match):
        _stub_backend(stub, api_key_env="MLDT_NO_KEY").complete("p", 4)
    assert len(_Stub.seen) == 1


def test_http_unreachable_server(stub):
    url = f"http://127.0.0.1:{_free_port()}/v1"
    with pytest.raises(llm.LLMError, match="could not reach .* after 2 tries"):
        _stub_backend(url, retries=1, timeout=2).complete("p", 4)


def test_declared_checksums_must_be_sha256s(stub):
    with pytest.raises(llm.LLMError, match="model_sha256='abc': give the file's sha256"):
        _stub_backend(stub, model_sha256="abc")


def test_a_run_made_by_the_older_http_backend_is_refused_with_what_to_do(tmp_path):
    old = llm.ScriptedBackend({})
    old._identity = {"kind": "openai-http", "api": "completions", "model": "v1", "model_sha256": None,
                     "repeat_penalty": None, "temperature": 0.0, "top_p": 1.0, "seed": 0}
    planner = mldt.make_planner("embodied")
    evaluate.run(TASKS[:1], planner, old, tmp_path / "run", SETTINGS, progress=False)
    new = llm.ScriptedBackend({})
    new._identity = {**old._identity, "model": "m.gguf", "top_k": 40, "repeat_penalty": 1.0}
    with pytest.raises(evaluate.RunError, match="older kit's HTTP backend.*--fresh or choose another --run"):
        evaluate.run(TASKS[:1], planner, new, tmp_path / "run", SETTINGS, progress=False)
