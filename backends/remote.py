"""The OpenAI-compatible HTTP backend of llm.py, standard library only.

`backends.open_backend("http://host:port/v1", ...)` builds it. It serves any local server speaking the
OpenAI API, llama.cpp's (llama-cpp-python's `llama_cpp.server`, `llama-server`), vLLM, Ollama
(`api="completions"`: the raw prompt, as the paper's open models see it), and GPT-style rows
(`api="chat"`: the prompt as one user message, as the paper's GPT runs).

Every answer-changing setting is sent on every request, with the local backend's defaults, so that a
server's own defaults (llama-cpp-python's `repeat_penalty` 1.1, say) never change an answer: `DIALECTS`
says which settings a request carries and under which names. The identity records the values sent, the
model id the server lists at `/v1/models`, and the model's and adapter's sha256 where the user declares
them. Completions are streamed, so the runaway stop (runaway.py) and `until` end them as the text
arrives: the stream is closed where they cut, which ends the server's work on it (docs/serving.md).
"""
from __future__ import annotations

import http.client
import json
import os
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

import fetch
import kit
from backends import runaway
from backends.llm import Backend, Completion, LLMError, PromptTooLong, checked, cut_when_decided, file_sha256

RETRY_STATUS = {429, 500, 502, 503, 504}
# Server dialects: setting -> (its default, the request fields that carry it). "local": llama.cpp's
# servers, vLLM and Ollama, which ignore a field they do not know, so a setting goes under every name
# one of them takes (vLLM calls the penalty repetition_penalty, llama-server its window repeat_last_n);
# the defaults are llm.LlamaBackend's, so that a default run answers as the local backend does.
# "openai": hosted APIs, which refuse unknown fields, so only what they take, at their own defaults.
DIALECTS = {
    "local": {"temperature": (0.0, ("temperature",)), "top_k": (40, ("top_k",)), "top_p": (0.95, ("top_p",)),
              "min_p": (0.05, ("min_p",)), "repeat_penalty": (1.0, ("repeat_penalty", "repetition_penalty")),
              "penalty_last_n": (-1, ("repeat_last_n",)), "seed": (0, ("seed",))},
    "openai": {"temperature": (0.0, ("temperature",)), "top_p": (1.0, ("top_p",)), "seed": (0, ("seed",))},
}
DEFAULT_DIALECT = {"completions": "local", "chat": "openai"}
NO_FINISH = ("the server ended the stream without a finish reason, so the answer may be cut short; "
             "llama-cpp-python's server does this to a streamed answer when another request arrives: "
             "start it with --interrupt_requests False (docs/serving.md)")


class HTTPBackend(Backend):
    """An OpenAI-compatible server: `api="completions"` sends the raw prompt, `api="chat"` one user message.

    The API key is read from the environment variable `api_key_env` (never stored). 429 and 5xx answers
    and network errors are retried with exponential backoff (honouring Retry-After). The server URL is
    not part of the identity (a local server's port changes). `model` names the served model (default:
    the first `/v1/models` lists). `dialect` (DIALECTS; default by `api`) picks the settings sent; a
    setting left None takes the dialect's default. `model_sha256` and `adapter_sha256` declare the files
    the server runs (the kit cannot see them), `adapter=FILE` a local copy of the server's adapter, whose
    name and sha256 are recorded. `loop_stop` is the runaway stop, as for llm.LlamaBackend. A grammar is
    sent as `grammar`, which llama.cpp's servers understand; other servers reject it. Tokens come from
    the stream's `usage` where the server sends it; else tokens out are the streamed pieces of text
    (one per token on llama-cpp-python's server, a lower bound where it joins some) and tokens in 0.
    """

    @checked
    def __init__(self, url: str, model: str | None = None, api: str = "completions", dialect: str | None = None,
                 api_key_env: str = "OPENAI_API_KEY", timeout: float = 300.0, retries: int = 4,
                 backoff: float = 1.0, max_backoff: float = 30.0, temperature: float | None = None,
                 top_k: int | None = None, top_p: float | None = None, min_p: float | None = None,
                 repeat_penalty: float | None = None, penalty_last_n: int | None = None, seed: int | None = None,
                 model_sha256: str | None = None, adapter: str | os.PathLike | None = None,
                 adapter_sha256: str | None = None, loop_stop: bool | str = True):
        if api not in ("completions", "chat"):
            raise LLMError(f"api must be 'completions' or 'chat', got {api!r}")
        dialect = dialect or DEFAULT_DIALECT[api]
        if dialect not in DIALECTS:
            raise LLMError(f"dialect must be one of {', '.join(sorted(DIALECTS))}, got {dialect!r}")
        parts = urllib.parse.urlsplit(url)
        if parts.scheme not in ("http", "https") or not parts.netloc:
            raise LLMError(f"{url!r} is not an http(s) URL")
        path = parts.path.rstrip("/") or "/v1"
        self.base = urllib.parse.urlunsplit((parts.scheme, parts.netloc, path, "", ""))
        self.api, self.api_key_env, self.timeout = api, api_key_env, float(timeout)
        self.retries, self.backoff, self.max_backoff = int(retries), float(backoff), float(max_backoff)
        self.sleep = time.sleep
        given = {"temperature": temperature, "top_k": top_k, "top_p": top_p, "min_p": min_p,
                 "repeat_penalty": repeat_penalty, "penalty_last_n": penalty_last_n, "seed": seed}
        table = DIALECTS[dialect]
        unsent = sorted(name for name, value in given.items() if value is not None and name not in table)
        if unsent:
            raise LLMError(f"the {dialect} dialect does not send {', '.join(unsent)} (hosted APIs refuse it); "
                           f"pass dialect=local for a server that takes it")
        self.settings = {name: type(default)(default if given[name] is None else given[name])
                         for name, (default, _) in table.items()}
        self.fields = {field: value for name, value in self.settings.items() for field in table[name][1]}
        self.model = model or self._first_model()
        # a server lists a .gguf by the path it loaded: the folder is the machine's, the file names the model
        served = self.model.replace("\\", "/").rsplit("/", 1)[-1] if self.model.endswith(".gguf") else self.model
        adapter_name = None
        if adapter is not None:
            adapter_path = Path(adapter).expanduser()
            if not adapter_path.is_file():
                raise LLMError(f"adapter {adapter_path} not found: give a local copy of the adapter the server "
                               "runs (it is hashed, not sent), or declare adapter_sha256=HEX")
            local = file_sha256(adapter_path)
            if adapter_sha256 and adapter_sha256 != local:
                raise LLMError(f"adapter {adapter_path} has sha256 {local}, not the declared {adapter_sha256}")
            adapter_name, adapter_sha256 = adapter_path.name, local
        for name, value in (("model_sha256", model_sha256), ("adapter_sha256", adapter_sha256)):
            if value is not None and not (len(value) == 64 and all(c in "0123456789abcdef" for c in value)):
                raise LLMError(f"{name}={value!r}: give the file's sha256, 64 lowercase hex digits (sha256sum FILE)")
        registered = next((m for m in fetch.MODELS.values() if m.sha256 == model_sha256), None)
        self.loop_stop = (registered.loop_stop if registered else runaway.RULE) if loop_stop is True \
            else loop_stop or None
        self._identity = {"kind": "openai-http", "api": api, "model": served, "model_sha256": model_sha256,
                          "adapter": adapter_name, "adapter_sha256": adapter_sha256, **self.settings}
        if self.loop_stop:
            self._identity["loop_stop"] = self.loop_stop

    # ------------------------------------------------------------------------------------------ requests

    def _request(self, method: str, endpoint: str, body: dict | None = None, read=None):
        """`read(response)` of the server's answer (default: its JSON), retrying what may pass."""
        url = f"{self.base}/{endpoint}"
        headers = {"Content-Type": "application/json",
                   "Accept": "text/event-stream" if read else "application/json"}
        key = os.environ.get(self.api_key_env)
        if key:
            headers["Authorization"] = f"Bearer {key}"
        data = kit.canonical_json(body).encode("utf-8") if body is not None else None
        for attempt in range(self.retries + 1):
            wait = min(self.max_backoff, self.backoff * 2 ** attempt)
            try:
                request = urllib.request.Request(url, data=data, headers=headers, method=method)
                with urllib.request.urlopen(request, timeout=self.timeout) as response:
                    return read(response) if read else json.loads(response.read().decode("utf-8"))
            except urllib.error.HTTPError as err:
                detail = err.read().decode("utf-8", "replace")[:1000]
                if err.code not in RETRY_STATUS or attempt == self.retries:
                    raise self._http_error(err.code, url, detail) from None
                retry_after = err.headers.get("Retry-After", "") if err.headers else ""
                if retry_after.strip().isdigit():
                    wait = min(self.max_backoff, float(retry_after))
            except (urllib.error.URLError, TimeoutError, ConnectionError, http.client.HTTPException) as err:
                if attempt == self.retries:
                    raise LLMError(f"could not reach {url} after {self.retries + 1} tries: "
                                   f"{getattr(err, 'reason', err)}. Is the server running?") from None
            except (json.JSONDecodeError, UnicodeDecodeError):
                raise LLMError(f"{url} answered with something that is not JSON") from None
            self.sleep(wait)
        raise AssertionError("unreachable")

    def _http_error(self, status: int, url: str, detail: str) -> LLMError:
        if status in (401, 403):
            have = "is set" if os.environ.get(self.api_key_env) else "is not set"
            return LLMError(f"{url} refused the request (HTTP {status}): authentication failed; "
                            f"the environment variable {self.api_key_env} {have}. Set it to a valid API key.")
        if status == 404:
            return LLMError(f"{url} answered HTTP 404: check the server URL (it should be the API root, "
                            f"e.g. http://127.0.0.1:8080/v1) and the model name {getattr(self, 'model', None)!r}. "
                            f"Server said: {detail}")
        lowered = detail.lower()
        if status == 400 and ("context" in lowered and ("exceed" in lowered or "length" in lowered)):
            return PromptTooLong(-1, -1, f"the server says the prompt does not fit its context: {detail}")
        if status in RETRY_STATUS:
            return LLMError(f"{url} kept failing (HTTP {status}) after {self.retries + 1} tries: {detail}")
        return LLMError(f"{url} answered HTTP {status}: {detail}")

    def _first_model(self) -> str:
        listing = self._request("GET", "models")
        try:
            return str(listing["data"][0]["id"])
        except (KeyError, IndexError, TypeError):
            raise LLMError(f"{self.base}/models lists no model; pass model=NAME") from None

    # ------------------------------------------------------------------------------------------ completions

    def complete(self, prompt, max_tokens, stop=(), grammar=None, until=None):
        """One completion, streamed: it ends where the server ends it, or where the runaway stop or
        `until` cuts it (the stream is then closed), at the cut the local backend makes."""
        start = time.perf_counter()
        body = {"model": self.model, "max_tokens": int(max_tokens), **self.fields, "stream": True,
                "stream_options": {"include_usage": True}}
        if stop:
            body["stop"] = list(stop)
        if grammar:
            body["grammar"] = grammar
        if self.api == "chat":
            body["messages"] = [{"role": "user", "content": prompt}]
        else:
            body["prompt"] = prompt
        endpoint = "chat/completions" if self.api == "chat" else "completions"
        try:
            text, reason, tokens_in, tokens_out = self._request(
                "POST", endpoint, body, read=lambda response: self._read_stream(response, stop, until))
        except _Unfinished as err:
            if not err.pieces:   # llama-cpp-python's server ends a stream so on a prompt too long: ask plainly
                plain = {name: value for name, value in body.items() if name != "stream_options"}
                self._request("POST", endpoint, {**plain, "stream": False, "max_tokens": 1})
            raise LLMError(f"{self.base}: {NO_FINISH}") from None
        return Completion(text, tokens_in, tokens_out, time.perf_counter() - start, reason,
                          self.key(prompt, max_tokens, stop, grammar, until))

    def _read_stream(self, response, stop, until) -> tuple[str, str, int, int]:
        """(text, finish reason, tokens in, tokens out) from a server-sent event stream, stopping early
        at the first newline where `until` holds or where the runaway rule sees a loop, whichever comes
        first (as llm.LlamaBackend._stream). A loop is cut only once the text runs a stop sequence's
        length past its end with no stop sequence begun (llm.LlamaBackend._loop_seen), so that a server
        that does not hold back what may begin one cuts where the full answer is cut."""
        watch = runaway.LoopWatch(self.loop_stop) if self.loop_stop else None
        margin = max((len(s) for s in stop), default=1) - 1
        text, reason, usage, pieces, checked, loop = "", None, {}, 0, 0, None
        for piece, finish, chunk_usage in _events(response, self.api, self.base):
            usage = chunk_usage or usage
            reason = finish or reason
            if not piece:
                continue
            text, pieces = text + piece, pieces + 1
            decided = cut_when_decided(text, until, checked) if until is not None else None
            loop = watch.feed(piece) if watch is not None else loop
            if decided is not None and (loop is None or len(decided) <= loop):
                return decided, "decided", int(usage.get("prompt_tokens", 0)), pieces
            if loop is not None and loop + margin <= len(text) and not any(s in text[:loop + margin] for s in stop):
                return text[:loop], "loop", int(usage.get("prompt_tokens", 0)), pieces
            checked = text.rfind("\n") + 1
        if reason is None:
            raise _Unfinished(pieces)
        if loop is not None:                      # the stream ended within a stop sequence's length of the loop
            text, reason = text[:loop], "loop"
        return text, reason, int(usage.get("prompt_tokens", 0)), int(usage.get("completion_tokens", pieces))


class _Unfinished(Exception):
    """A stream that ended without a finish reason, after `pieces` pieces of text."""

    def __init__(self, pieces: int):
        super().__init__(pieces)
        self.pieces = pieces


def _events(response, api: str, base: str):
    """(text piece, finish reason or None, usage or None) per event of a server-sent event stream,
    until `data: [DONE]` or its end."""
    for raw in response:
        line = raw.decode("utf-8").strip()
        if not line.startswith("data:"):
            continue                              # blank lines, comments (pings), event names
        data = line[len("data:"):].strip()
        if data == "[DONE]":
            return
        try:
            chunk = json.loads(data)
            choices = chunk.get("choices") or [{}]   # the usage event carries no choice
            choice = choices[0]
            piece = (choice.get("delta") or {}).get("content") if api == "chat" else choice.get("text")
        except (json.JSONDecodeError, AttributeError, IndexError, TypeError):
            raise LLMError(f"unexpected event from {base}: {data[:500]}") from None
        if isinstance(chunk.get("error"), (dict, str)):
            raise LLMError(f"{base} reported an error mid-answer: {json.dumps(chunk['error'])[:500]}")
        yield piece or "", choice.get("finish_reason"), chunk.get("usage") or None
