"""The OpenAI-compatible HTTP backend of llm.py, standard library only.

`backends.open_backend("http://host:port/v1", ...)` builds it. It
serves GPT-style rows (`api="chat"`: the prompt as one user message, as the paper's GPT runs) and
any local server speaking the OpenAI API: llama.cpp's, vLLM, Ollama (`api="completions"`: the raw
prompt, as the paper's open models see it).
"""
from __future__ import annotations

import json
import os
import time
import urllib.error
import urllib.parse
import urllib.request

from llm import Backend, Completion, LLMError, PromptTooLong, canonical_json, cut_when_decided

RETRY_STATUS = {429, 500, 502, 503, 504}


class HTTPBackend(Backend):
    """An OpenAI-compatible server: `api="completions"` sends the raw prompt (as the paper's open models
    see it), `api="chat"` sends it as one user message (as the paper's GPT runs). Standard library only.

    The API key is read from the environment variable `api_key_env` (never stored). 429 and 5xx answers
    and network errors are retried with exponential backoff (honouring Retry-After). The server URL is
    not part of the identity (a local server's port changes); pass `model_sha256` to pin the weights.
    A grammar is sent as `grammar`, which llama.cpp's server understands; other servers reject it.
    `repeat_penalty` is sent only when given (llama.cpp's server then applies it to generated tokens).
    """

    def __init__(self, url: str, model: str | None = None, api: str = "completions",
                 api_key_env: str = "OPENAI_API_KEY", timeout: float = 300.0, retries: int = 4,
                 backoff: float = 1.0, max_backoff: float = 30.0, temperature: float = 0.0, top_p: float = 1.0,
                 repeat_penalty: float | None = None, seed: int = 0, model_sha256: str | None = None):
        if api not in ("completions", "chat"):
            raise LLMError(f"api must be 'completions' or 'chat', got {api!r}")
        parts = urllib.parse.urlsplit(url)
        if parts.scheme not in ("http", "https") or not parts.netloc:
            raise LLMError(f"{url!r} is not an http(s) URL")
        path = parts.path.rstrip("/") or "/v1"
        self.base = urllib.parse.urlunsplit((parts.scheme, parts.netloc, path, "", ""))
        self.api, self.api_key_env, self.timeout = api, api_key_env, float(timeout)
        self.retries, self.backoff, self.max_backoff = int(retries), float(backoff), float(max_backoff)
        self.sleep = time.sleep
        self.model = model or self._first_model()
        self.params = {"temperature": float(temperature), "top_p": float(top_p), "seed": int(seed)}
        if repeat_penalty is not None:             # llama.cpp's server defaults to 1.1; OpenAI rejects the field
            self.params["repeat_penalty"] = float(repeat_penalty)
        self._identity = {"kind": "openai-http", "api": api, "model": self.model, "model_sha256": model_sha256,
                          "repeat_penalty": None, **self.params}

    def _request(self, method: str, endpoint: str, body: dict | None = None) -> dict:
        url = f"{self.base}/{endpoint}"
        headers = {"Content-Type": "application/json", "Accept": "application/json"}
        key = os.environ.get(self.api_key_env)
        if key:
            headers["Authorization"] = f"Bearer {key}"
        data = canonical_json(body) if body is not None else None
        for attempt in range(self.retries + 1):
            wait = min(self.max_backoff, self.backoff * 2 ** attempt)
            try:
                request = urllib.request.Request(url, data=data, headers=headers, method=method)
                with urllib.request.urlopen(request, timeout=self.timeout) as response:
                    return json.loads(response.read().decode("utf-8"))
            except urllib.error.HTTPError as err:
                detail = err.read().decode("utf-8", "replace")[:1000]
                if err.code not in RETRY_STATUS or attempt == self.retries:
                    raise self._http_error(err.code, url, detail) from None
                retry_after = err.headers.get("Retry-After", "") if err.headers else ""
                if retry_after.strip().isdigit():
                    wait = min(self.max_backoff, float(retry_after))
            except (urllib.error.URLError, TimeoutError, ConnectionError) as err:
                if attempt == self.retries:
                    raise LLMError(f"could not reach {url} after {self.retries + 1} tries: "
                                   f"{getattr(err, 'reason', err)}. Is the server running?") from None
            except json.JSONDecodeError:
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
            return listing["data"][0]["id"]
        except (KeyError, IndexError, TypeError):
            raise LLMError(f"{self.base}/models lists no model; pass model=NAME") from None

    def complete(self, prompt, max_tokens, stop=(), grammar=None, until=None):
        """One completion; `until` cuts the full answer afterwards (the server is not streamed), so
        the text is the one a streaming backend stops at, though the time is not saved."""
        start = time.perf_counter()
        body = {"model": self.model, "max_tokens": int(max_tokens), **self.params}
        if stop:
            body["stop"] = list(stop)
        if grammar:
            body["grammar"] = grammar
        if self.api == "chat":
            body["messages"] = [{"role": "user", "content": prompt}]
            answer = self._request("POST", "chat/completions", body)
        else:
            body["prompt"] = prompt
            answer = self._request("POST", "completions", body)
        try:
            choice = answer["choices"][0]
            text = choice["message"]["content"] if self.api == "chat" else choice["text"]
            usage = answer.get("usage") or {}
        except (KeyError, IndexError, TypeError):
            raise LLMError(f"unexpected answer from {self.base}: {json.dumps(answer)[:500]}") from None
        text, reason = text or "", choice.get("finish_reason") or "stop"
        if until is not None and (cut := cut_when_decided(text, until)) is not None:
            text, reason = cut, "decided"
        return Completion(text, int(usage.get("prompt_tokens", 0)), int(usage.get("completion_tokens", 0)),
                          time.perf_counter() - start, reason, self.key(prompt, max_tokens, stop, grammar, until))
