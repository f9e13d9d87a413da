"""Planner plugins: a student's planner, loaded from FILE.py:Class or module:Class and run in a worker
process of its own (`mldt eval --planner`).

The plugin's code never runs in the process that scores it. `PluginPlanner` starts a worker (a fresh
Python, `worker_main`), which imports the plugin and plans each task on a copy of it; model calls go
back over the pipe to the parent's backend (`_BackendProxy`), so transcripts, batching and the
runaway stop work as for the kit's planners. Only the plan and its outputs come back, as JSON, and
the parent executes that plan on its own copy of the task. A plugin that raises, returns something
other than a `PlanResult`, dies or runs past its time limit ends that task alone (`PlannerFault`,
recorded with error type `planner_error` or `timeout`), never the run.

Loading a plugin IMPORTS AND RUNS the named code with the user's rights (docs/grading.md says how to
sandbox it): the worker protects the score, not the machine.
"""
from __future__ import annotations

import hashlib
import importlib
import importlib.util
import json
import math
import os
import re
import select
import subprocess
import sys
import threading
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from backends import llm
import mldt
import sim

PLANNER_ERROR = "planner_error"
TIMEOUT = "timeout"
DEFAULT_TIMEOUT = 600.0          # seconds per task: a fine-tuned ReAct LongTasks task takes up to ~270 s here
MAX_MESSAGE = 64 * 1024 * 1024   # bytes of one message from a worker
OUTPUT_KEYS = ("level", "key", "prompt", "text", "tokens_in", "tokens_out", "seconds", "finish_reason")


class PlannerLoadError(Exception):
    """A planner plugin could not be loaded; the message names the file, module or attribute."""


class PlannerFault(Exception):
    """A plugin's fault on one task (`error_type` PLANNER_ERROR or TIMEOUT): the task fails, the run goes on."""

    def __init__(self, error_type: str, message: str):
        super().__init__(message)
        self.error_type, self.message = error_type, message


# ---- loading (in the worker) -------------------------------------------------------------------

def _import_file(path: Path):
    if not path.is_file():
        raise PlannerLoadError(f"planner file not found: {path}")
    name = "mldt_planner_" + re.sub(r"\W", "_", path.stem)
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise PlannerLoadError(f"cannot import {path} as Python (is it a .py file?)")
    module = importlib.util.module_from_spec(spec)
    folder = str(path.resolve().parent)
    if folder not in sys.path:
        sys.path.append(folder)          # the student's helper modules, never ahead of the kit's
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except SyntaxError as err:
        del sys.modules[name]
        raise PlannerLoadError(f"{path}:{err.lineno}: syntax error: {err.msg}") from err
    except Exception as err:
        del sys.modules[name]
        where = traceback.extract_tb(err.__traceback__)[-1]
        raise PlannerLoadError(f"importing {path} failed: {type(err).__name__}: {err} "
                               f"(at {where.filename}:{where.lineno})") from err
    return module


def _import_module(name: str):
    if os.getcwd() not in sys.path:
        sys.path.append(os.getcwd())
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as err:
        if err.name and name.startswith(err.name):
            raise PlannerLoadError(f"no module named {name!r}: install it, run from the folder that "
                                   f"holds it, or give FILE.py:Class") from err
        raise PlannerLoadError(f"importing module {name!r} failed: {err}") from err
    except Exception as err:
        raise PlannerLoadError(f"importing module {name!r} failed: {type(err).__name__}: {err}") from err


def _the_planner_class(module, source: str) -> str:
    """The one class `source` defines with a `plan` method (a spec that names no class)."""
    found = sorted(name for name, value in vars(module).items() if isinstance(value, type)
                   and value.__module__ == module.__name__ and callable(getattr(value, "plan", None)))
    if len(found) != 1:
        listed = ", ".join(found) or "none has a plan method"
        raise PlannerLoadError(f"{source} defines {len(found)} planner classes ({listed}); name one as {source}:Class")
    return found[0]


def load_planner(spec: str):
    """The planner named by `spec`: `path/to/file.py:Class` or `package.module:Class`, in THIS process
    (`path/to/file.py` alone: the one class of the file with a `plan` method).

    This IMPORTS AND RUNS the named code with the user's rights; `mldt eval` calls it only in a
    worker (`PluginPlanner`). A class is instantiated with no arguments; an object (a module-level
    instance) is used as it is. The result must have a `name` string and a `plan(task, backend)`
    method, and may set `uses_model = False` (it then gets no backend and no model is opened)."""
    source, sep, attr = spec.rpartition(":")
    if not sep and spec.endswith(".py"):
        source, attr = spec, None
    elif not sep or not source or not attr:
        raise PlannerLoadError(f"planner {spec!r}: expected FILE.py:Class or module:Class")
    is_file = source.endswith(".py") or "/" in source or os.sep in source
    module = _import_file(Path(source)) if is_file else _import_module(source)
    attr = attr or _the_planner_class(module, source)
    obj: Any = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            classes = sorted(k for k, v in vars(module).items()
                             if isinstance(v, type) and v.__module__ == module.__name__)
            raise PlannerLoadError(f"{source} has no {attr!r}; it defines: {', '.join(classes) or 'no classes'}")
        obj = getattr(obj, part)
    if isinstance(obj, type):
        try:
            obj = obj()
        except Exception as err:
            raise PlannerLoadError(f"could not create {attr}() from {source}: {type(err).__name__}: {err} "
                                   f"(a planner class must be constructible with no arguments)") from err
    name = getattr(obj, "name", None)
    if not isinstance(name, str) or not name.strip():
        raise PlannerLoadError(f"{spec}: the planner lacks a `name` (a non-empty string attribute)")
    if not callable(getattr(obj, "plan", None)):
        raise PlannerLoadError(f"{spec}: the planner lacks a `plan(task, backend)` method")
    if not isinstance(getattr(obj, "uses_model", True), bool):
        raise PlannerLoadError(f"{spec}: `uses_model` must be True or False")
    return obj


def plugin_identity(planner) -> dict:
    """What a run's manifest should record of a plugin planner: its name, class and the sha256 of
    its source file (so that resuming a run with changed student code can be refused)."""
    cls = type(planner)
    path = getattr(sys.modules.get(cls.__module__), "__file__", None)
    digest = hashlib.sha256(Path(path).read_bytes()).hexdigest() if path and Path(path).is_file() else None
    return {"name": planner.name, "class": cls.__qualname__, "source": Path(path).name if path else None,
            "source_sha256": digest}


# ---- the pipe ----------------------------------------------------------------------------------

class _Channel:
    """JSON messages, one per line, over a pair of pipe file descriptors. `receive` reads the raw fd
    with a deadline, so a worker that writes half a line or nothing cannot block the parent."""

    def __init__(self, read_fd: int, write_fd: int):
        self.read_fd, self.write_fd, self._buffer = read_fd, write_fd, b""

    def send(self, message: dict, deadline: float | None = None) -> bool:
        """Write one message; False once `deadline` has passed with the pipe still full (a worker that
        does not read), so that the parent never blocks on a write."""
        data = (json.dumps(message, ensure_ascii=False, separators=(",", ":")) + "\n").encode("utf-8")
        view = memoryview(data)
        while view:
            if deadline is not None:
                left = deadline - time.monotonic()
                if left <= 0 or not select.select([], [self.write_fd], [], left)[1]:
                    return False
            view = view[os.write(self.write_fd, view[:select.PIPE_BUF] if deadline is not None else view):]
        return True

    def receive(self, deadline: float | None = None) -> dict | None:
        """The next message; None once `deadline` (time.monotonic) has passed; EOFError when the
        other side closed its end; ValueError for a message that is not a JSON object."""
        if deadline is not None and deadline <= time.monotonic():
            return None
        while b"\n" not in self._buffer:
            if len(self._buffer) > MAX_MESSAGE:
                raise ValueError(f"a message longer than {MAX_MESSAGE} bytes")
            if deadline is not None:
                left = deadline - time.monotonic()
                if left <= 0 or not select.select([self.read_fd], [], [], left)[0]:
                    return None
            chunk = os.read(self.read_fd, 1 << 16)
            if not chunk:
                raise EOFError("the other side closed the pipe")
            self._buffer += chunk
        line, _, self._buffer = self._buffer.partition(b"\n")
        message = json.loads(line.decode("utf-8"))
        if not isinstance(message, dict):
            raise ValueError("a message that is not a JSON object")
        return message

    def close(self) -> None:
        for fd in (self.read_fd, self.write_fd):
            try:
                os.close(fd)
            except OSError:
                pass


# ---- the worker process ------------------------------------------------------------------------

def task_payload(task) -> dict:
    """A task as JSON for a worker: everything `sim.Task` holds."""
    return {"task_id": task.task_id, "dataset": task.dataset, "goal": dict(task.goal),
            "min_steps": task.min_steps, "meta": dict(task.meta), "graph": task.scene.to_graph()}


def task_from_payload(payload: dict):
    return sim.Task(payload["task_id"], payload["dataset"], sim.Scene.from_graph(payload["graph"], validate=False),
                    dict(payload["goal"]), payload["min_steps"], dict(payload["meta"]))


class _BackendProxy:
    """The backend a plugin gets in its worker: `complete()` is answered by the parent's backend,
    `identity()` is the parent's backend's identity."""

    def __init__(self, channel: _Channel, identity: dict):
        self._channel, self._identity = channel, identity

    def identity(self) -> dict:
        return json.loads(json.dumps(self._identity))

    def complete(self, prompt: str, max_tokens: int, stop=(), grammar: str | None = None, until=None):
        if until is not None:
            raise TypeError("complete(until=...) is not available to plugins: stop strings and max_tokens are")
        if not isinstance(prompt, str) or not isinstance(max_tokens, int) or isinstance(max_tokens, bool):
            raise TypeError("complete(prompt, max_tokens, stop=(), grammar=None): prompt must be a str and "
                            "max_tokens an int")
        stop = [stop] if isinstance(stop, str) else list(stop)
        if not all(isinstance(s, str) for s in stop) or not (grammar is None or isinstance(grammar, str)):
            raise TypeError("complete(): stop must be a list of str, and grammar a str or None")
        self._channel.send({"op": "complete", "prompt": prompt, "max_tokens": max_tokens, "stop": stop,
                            "grammar": grammar})
        reply = self._channel.receive()
        if "completion" in reply:
            return llm.Completion(**reply["completion"])
        if reply.get("error") == "prompt_too_long":
            raise llm.PromptTooLong(reply["tokens"], reply["n_ctx"], reply["message"])
        raise llm.LLMError(reply.get("message", "the model call failed"))


def _where(err: BaseException, roots: tuple[str, ...]) -> str:
    """`file.py:LINE, in FUNC: CODE` of the innermost frame in the plugin's own files (else the innermost)."""
    frames = traceback.extract_tb(err.__traceback__)
    own = [f for f in frames if any(os.path.abspath(f.filename).startswith(root) for root in roots)]
    frame = (own or frames or [None])[-1]
    if frame is None:
        return ""
    code = f": {frame.line.strip()}" if frame.line else ""
    return f" (at {Path(frame.filename).name}:{frame.lineno}, in {frame.name}{code})"


def one_line(text: str, limit: int = 400) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _result_message(result, roots) -> dict:
    """The worker's answer for what `plan()` returned: the plan and outputs as JSON, or a fault."""
    if not isinstance(result, mldt.PlanResult):
        shown = "None (did plan() forget its `return`?)" if result is None else \
            f"a {type(result).__name__} ({one_line(repr(result), 80)})"
        return {"fault": f"plan() returned {shown}; it must return a PlanResult: "
                         "`from mldt import PlanResult` ... `return PlanResult(plan=[...])`"}
    try:
        plan = [sim.format_step(line) if isinstance(line, sim.Step) else line for line in result.plan]
    except TypeError:
        plan = None
    if plan is None or not all(isinstance(line, str) for line in plan):
        return {"fault": "PlanResult.plan must be a list of script lines (str), such as "
                         "'[walk] <kitchen> (11)'"}
    outputs = []
    for output in result.outputs:
        if not isinstance(output, dict):
            return {"fault": "PlanResult.outputs must be a list of dicts (PlanResult.from_completion builds them)"}
        outputs.append({k: output.get(k) for k in OUTPUT_KEYS})
    dropped = [str(line) for line in result.dropped]
    message = {"result": {"plan": plan, "outputs": outputs, "dropped": dropped}}
    try:
        json.dumps(message)
    except (TypeError, ValueError) as err:
        return {"fault": f"PlanResult.outputs hold something that is not JSON data ({one_line(err, 120)})"}
    return message


def _plan_one(planner, payload: dict, proxy, roots) -> dict:
    task = task_from_payload(payload)
    try:
        result = planner.plan(task, proxy)
    except llm.PromptTooLong as err:
        return {"prompt_too_long": str(err)}
    except (KeyboardInterrupt, GeneratorExit):
        raise
    except BaseException as err:               # SystemExit too: a plugin's exit() ends its task, not the worker
        return {"fault": f"{type(err).__name__}: {one_line(err) or '(no message)'}{_where(err, roots)}"}
    return _result_message(result, roots)


def _exit_with_parent(parent: int) -> None:
    """Ends this worker when its parent is gone (killed with SIGKILL, say), even mid-plan."""
    while True:
        time.sleep(1.0)
        if os.getppid() != parent:
            os._exit(3)


def worker_main(read_fd: int, write_fd: int) -> None:
    """A worker's loop: load the plugin, then plan each task the parent sends, until the pipe closes."""
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)          # Ctrl-C is the parent's to handle
    threading.Thread(target=_exit_with_parent, args=(os.getppid(),), daemon=True).start()
    channel = _Channel(read_fd, write_fd)
    hello = channel.receive()
    try:
        planner = load_planner(hello["spec"])
    except PlannerLoadError as err:
        channel.send({"load_error": str(err)})
        return
    identity = plugin_identity(planner)
    source = sys.modules.get(type(planner).__module__)
    roots = tuple(str(Path(p).resolve().parent) for p in [getattr(source, "__file__", None)] if p)
    channel.send({"loaded": {**identity, "uses_model": bool(getattr(planner, "uses_model", True))}})
    while True:
        try:
            request = channel.receive()
        except EOFError:
            return
        proxy = None if request.get("backend") is None else _BackendProxy(channel, request["backend"])
        channel.send(_plan_one(planner, request["task"], proxy, roots))


WORKER_BOOT = ("import sys; sys.path[0] = sys.argv[1]; import plugins; "
               "plugins.worker_main(int(sys.argv[2]), int(sys.argv[3]))")


# ---- the parent's side -------------------------------------------------------------------------

@dataclass(frozen=True)
class Limits:
    """Resource limits of a worker process (POSIX rlimits; None: none): its CPU seconds over its whole
    life (RLIMIT_CPU; past it the kernel ends it) and its address space in bytes (RLIMIT_AS)."""
    cpu_seconds: int | None = None
    memory_bytes: int | None = None

    def apply(self) -> None:
        """In the worker, before it runs any Python of its own (Popen's preexec_fn)."""
        import resource
        if self.cpu_seconds:
            resource.setrlimit(resource.RLIMIT_CPU, (self.cpu_seconds, self.cpu_seconds + 5))
        if self.memory_bytes:
            resource.setrlimit(resource.RLIMIT_AS, (self.memory_bytes, self.memory_bytes))


def _ended(code: int) -> str:
    """How a worker's exit code reads: its own exit, or the signal that ended it."""
    if code >= 0:
        return f"exit code {code}"
    names = {9: "killed (SIGKILL)", 24: "out of its CPU time limit (SIGXCPU)", 11: "a segmentation fault (SIGSEGV)"}
    return names.get(-code, f"signal {-code}")


class _Worker:
    """One worker process and its pipe, started with the plugin loaded."""

    def __init__(self, spec: str, load_timeout: float, limits: Limits | None = None):
        kit_dir = str(Path(__file__).resolve().parent)
        to_worker, from_parent = os.pipe()
        to_parent, from_worker = os.pipe()
        self.process = subprocess.Popen([sys.executable, "-c", WORKER_BOOT, kit_dir, str(to_worker), str(from_worker)],
                                        pass_fds=(to_worker, from_worker), stdin=subprocess.DEVNULL, stdout=2,
                                        preexec_fn=limits.apply if limits else None, start_new_session=True)
        os.close(to_worker)
        os.close(from_worker)
        self.channel = _Channel(to_parent, from_parent)
        self.channel.send({"spec": spec})
        reply = self.reply(time.monotonic() + load_timeout, "loading the plugin")
        if "load_error" in reply:
            self.kill()
            raise PlannerLoadError(reply["load_error"])
        if not isinstance(reply.get("loaded"), dict):
            self.kill()
            raise PlannerLoadError(f"{spec}: the plugin's process answered nonsense while loading")
        self.loaded = reply["loaded"]

    def send(self, message: dict, deadline: float | None, doing: str) -> None:
        if not self.channel.send(message, deadline):
            self.kill()
            raise PlannerFault(TIMEOUT, f"the planner ran past its time limit while {doing} (it stopped reading)")

    def reply(self, deadline: float | None, doing: str) -> dict:
        try:
            reply = self.channel.receive(deadline)
        except EOFError:
            try:
                self.process.wait(timeout=2)          # a process that exits closes its pipe a moment before
            except subprocess.TimeoutExpired:
                pass
            alive = self.process.poll() is None
            code = self.kill()
            how = "closed its pipe" if alive else f"ended ({_ended(code)})"
            raise PlannerFault(PLANNER_ERROR, f"the planner's process {how} while {doing}") from None
        except (ValueError, UnicodeDecodeError, RecursionError):
            self.kill()
            raise PlannerFault(PLANNER_ERROR, f"the planner's process sent unreadable data while {doing}") from None
        if reply is None:
            self.kill()
            raise PlannerFault(TIMEOUT, f"the planner ran past its time limit while {doing} "
                                        "(--task-timeout S sets it; 0: none)")
        return reply

    def kill(self) -> int:
        """End the worker and whatever it started in its session; its exit code."""
        if self.process.poll() is None:
            try:
                os.killpg(self.process.pid, 9)
            except OSError:
                self.process.kill()
        code = self.process.wait()
        self.channel.close()
        return code


class PluginPlanner:
    """A plugin as the run sees it: `name`, `uses_model`, `identity`, and `plan(task, backend)`, which
    plans in a worker process and raises PlannerFault for the plugin's own faults. `timeout`: seconds
    per task (0 or None: none). Workers are reused across tasks; one runs per concurrent `plan` call."""

    def __init__(self, spec: str, timeout: float | None = DEFAULT_TIMEOUT, limits: Limits | None = None):
        self.spec, self.timeout, self.limits = spec, (timeout or None), limits
        self._idle: list[_Worker] = []
        self._busy: set[_Worker] = set()
        self._lock, self._closed = threading.Lock(), False
        try:
            first = _Worker(spec, self.timeout or DEFAULT_TIMEOUT, limits)
        except PlannerFault as fault:
            raise PlannerLoadError(f"{spec}: {fault.message}") from None
        self.loaded = first.loaded
        self.name, self.uses_model = first.loaded["name"], first.loaded["uses_model"]
        self._idle.append(first)

    @property
    def identity(self) -> dict:
        """What the run's manifest records (settings.plugin): name, class, source file and sha256, timeout."""
        return {k: self.loaded[k] for k in ("name", "class", "source", "source_sha256")} | \
            {"task_timeout": self.timeout or 0}

    def plan(self, task, backend):
        worker = self._take()
        deadline = time.monotonic() + self.timeout if self.timeout else None
        try:
            doing = f"planning {task.task_id}"
            worker.send({"task": task_payload(task), "backend": None if backend is None else backend.identity()},
                        deadline, doing)
            reply = worker.reply(deadline, doing)
            while reply.get("op") == "complete":
                worker.send(self._answer(reply, backend), deadline, doing)
                reply = worker.reply(deadline, doing)
        except BaseException:            # a timeout, a dead worker, Ctrl-C, a failed model call
            self._drop(worker)
            raise
        self._give_back(worker)
        return self._result(reply, task)

    def _answer(self, request: dict, backend) -> dict:
        """The parent's answer to a worker's model call (a fault for a malformed one)."""
        args = {k: request.get(k) for k in ("prompt", "max_tokens", "stop", "grammar")}
        if backend is None or not isinstance(args["prompt"], str) or not isinstance(args["max_tokens"], int) \
                or isinstance(args["max_tokens"], bool) or args["max_tokens"] < 1 \
                or not isinstance(args["stop"], list) or not all(isinstance(s, str) for s in args["stop"]) \
                or not (args["grammar"] is None or isinstance(args["grammar"], str)):
            raise PlannerFault(PLANNER_ERROR, "the planner's process made a malformed model call")
        try:
            done = backend.complete(args["prompt"], args["max_tokens"], args["stop"], args["grammar"])
        except llm.PromptTooLong as err:
            return {"error": "prompt_too_long", "tokens": err.tokens, "n_ctx": err.n_ctx, "message": str(err)}
        except ValueError as err:        # a grammar llama.cpp refuses (GrammarError): the plugin's request
            return {"error": "bad_request", "message": one_line(err, 400)}
        return {"completion": {"text": done.text, "tokens_in": done.tokens_in, "tokens_out": done.tokens_out,
                               "seconds": done.seconds, "finish_reason": done.finish_reason, "key": done.key}}

    @staticmethod
    def _result(reply: dict, task):
        if "fault" in reply:
            raise PlannerFault(PLANNER_ERROR, one_line(reply["fault"], 600))
        if "prompt_too_long" in reply:
            raise llm.PromptTooLong(0, 0, one_line(reply["prompt_too_long"], 600))
        result = reply.get("result")
        ok = isinstance(result, dict) and isinstance(result.get("plan"), list) \
            and all(isinstance(line, str) for line in result["plan"]) \
            and isinstance(result.get("outputs"), list) and all(isinstance(o, dict) for o in result["outputs"]) \
            and isinstance(result.get("dropped"), list) and all(isinstance(d, str) for d in result["dropped"])
        if not ok:
            raise PlannerFault(PLANNER_ERROR, f"the planner's process sent a malformed result for {task.task_id}")
        outputs = [{k: _plain(o.get(k)) for k in OUTPUT_KEYS} for o in result["outputs"]]
        return mldt.PlanResult(plan=list(result["plan"]), outputs=outputs, dropped=list(result["dropped"]))

    def _take(self) -> _Worker:
        with self._lock:
            if self._closed:
                raise PlannerFault(PLANNER_ERROR, "the run is stopping")
            worker = self._idle.pop() if self._idle else None
        if worker is None:
            try:
                worker = _Worker(self.spec, self.timeout or DEFAULT_TIMEOUT, self.limits)
            except PlannerLoadError as err:
                raise PlannerFault(PLANNER_ERROR, f"the planner did not load again: {one_line(err)}") from None
            if worker.loaded.get("source_sha256") != self.loaded.get("source_sha256"):
                worker.kill()
                raise PlannerFault(PLANNER_ERROR, f"{self.spec} changed while the run was going on (run it "
                                                  f"again with --fresh)")
        with self._lock:
            self._busy.add(worker)
        return worker

    def _give_back(self, worker: _Worker) -> None:
        with self._lock:
            self._busy.discard(worker)
            if not self._closed:
                self._idle.append(worker)
                return
        worker.kill()

    def _drop(self, worker: _Worker) -> None:
        with self._lock:
            self._busy.discard(worker)
        worker.kill()

    def _stop_workers(self) -> None:
        with self._lock:
            idle, self._idle = self._idle, []
        for worker in idle:
            worker.kill()

    def abandon(self) -> None:
        """End every worker that is still planning (a run that stops early): their `plan` calls fail."""
        with self._lock:
            busy = list(self._busy)
        for worker in busy:
            if worker.process.poll() is None:
                worker.process.kill()    # its planning thread reads EOF and cleans up

    def close(self) -> None:
        """Stop every worker; the planner can no longer plan."""
        with self._lock:
            self._closed = True
        self.abandon()
        self._stop_workers()


def _plain(value):
    """A value a worker sent, kept only if it is plain JSON text or a number."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value if value is None or isinstance(value, (str, int, float)) and not isinstance(value, bool) else None
