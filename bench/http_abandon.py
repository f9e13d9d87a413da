"""Does closing a stream stop the server's work? Measured against a real `llama_cpp.server`.

Starts llama-cpp-python's server with the default model on a free 127.0.0.1 port (or uses --url),
then times a short request (1) alone, (2) right after a long streamed answer that the client closes
after its first line (what the runaway stop and `until` do), and (3) right after a client that was
killed mid-answer. Were the server still generating the abandoned answer, (2) and (3) would wait for
it; the long answer's own time is measured too, for scale. Figures to results/bench/http_abandon.json.

    .venv/bin/python bench/http_abandon.py [--url http://127.0.0.1:PORT/v1] [--long-tokens 1500]
"""
from __future__ import annotations

import argparse
import json
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import backends  # noqa: E402
import fetch  # noqa: E402
import kit  # noqa: E402
from backends import llm  # noqa: E402

LONG = "grab plate(id:1) in cabinet(id:2)\n" * 8          # loops until the cap without the runaway stop
SHORT = "# task: grab milk(id:401) in fridge(id:140)\ndef task():\n"


def serve(port: int, n_ctx: int = 8192) -> subprocess.Popen:
    """llama-cpp-python's server with the default model, as docs/serving.md starts it."""
    model = fetch.MODELS[fetch.DEFAULT_MODEL].path
    return subprocess.Popen([sys.executable, "-m", "llama_cpp.server", "--model", str(model), "--host", "127.0.0.1",
                             "--port", str(port), "--n_ctx", str(n_ctx), "--n_threads", "1", "--n_threads_batch", "1",
                             "--interrupt_requests", "False", "--verbose", "False"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def wait_up(url: str, proc: subprocess.Popen | None, seconds: float = 120) -> None:
    deadline = time.monotonic() + seconds
    while True:
        try:
            urllib.request.urlopen(f"{url}/models", timeout=2).read()
            return
        except OSError:
            if (proc is not None and proc.poll() is not None) or time.monotonic() > deadline:
                raise SystemExit("error: llama_cpp.server did not start")
            time.sleep(0.3)


def timed(backend, prompt: str, max_tokens: int, **kw) -> tuple[float, llm.Completion]:
    start = time.perf_counter()
    answer = backend.complete(prompt, max_tokens, **kw)
    return time.perf_counter() - start, answer


def killed_client(url: str, max_tokens: int, after: float) -> None:
    """A client process asking for a long answer, killed `after` seconds in."""
    code = ("import sys; sys.path.insert(0, %r); import backends; "
            "backends.open_backend(%r, loop_stop=False).complete(%r, %d)" % (str(ROOT), url, LONG, max_tokens))
    proc = subprocess.Popen([sys.executable, "-c", code])
    time.sleep(after)
    proc.send_signal(signal.SIGKILL)
    proc.wait()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--url")
    parser.add_argument("--long-tokens", type=int, default=1500)
    args = parser.parse_args()
    proc = None
    if args.url is None:
        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        proc, args.url = serve(port), f"http://127.0.0.1:{port}/v1"
    try:
        wait_up(args.url, proc)
        plain = backends.open_backend(args.url, loop_stop=False)
        timed(plain, SHORT, 16)                                    # warm the server
        alone, _ = timed(plain, SHORT, 16)
        first_line = llm.Until("first-line", lambda text: True)
        cut_s, cut = timed(plain, LONG, args.long_tokens, until=first_line)
        after_close, _ = timed(plain, SHORT, 16)
        killed_client(args.url, args.long_tokens, after=3.0)
        after_kill, _ = timed(plain, SHORT, 16)
        full_s, full = timed(plain, LONG, args.long_tokens)
        figures = {"short_alone_s": alone, "long_closed_after_first_line_s": cut_s,
                   "short_after_closed_stream_s": after_close, "short_after_killed_client_s": after_kill,
                   "long_full_s": full_s, "long_full_tokens": full.tokens_out, "long_cut_text": cut.text}
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(timeout=20)
    print(json.dumps(figures, indent=1))
    kit.write_atomic(kit.RESULTS_DIR / "bench" / "http_abandon.json", json.dumps(figures, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
