"""A training run's work folder (`mldt tune`): its identity, its checkpoints and its loss log.

`train` in tune.py writes `config.json` (what the run optimizes: settings and a digest of the
encoded data), `loss.jsonl` (one line per step, a dev line at the end) and
`checkpoints/step-NNNNNN/` (LoRA tensors, optimizer and torch RNG state, and `state.json` with the
step, tokens and seconds so far). This module reads and writes them. Every folder is written
beside its final place and renamed, so a run killed at any moment leaves the last good checkpoint;
a started-again run refuses a folder made with other settings or data. It knows nothing of peft:
the LoRA tensors come in and go out as a {name: tensor} dict.
"""
from __future__ import annotations

import json
import pickle
import shutil
from dataclasses import dataclass
from pathlib import Path

from tuning.corpus import TuneError, dump_json
from kit import staged_dir, write_atomic

# Settings a resume may change: they do not change what is optimized (pass_tokens only how the
# micro-batches are split for memory), so a run that ran out of memory can go on with a lower cap.
BOOKKEEPING = ("checkpoint_every", "keep_checkpoints", "pass_tokens")


def check_or_write_identity(work_dir: Path, identity: dict) -> None:
    """Write `config.json`, or refuse (naming what differs) one that another run wrote."""
    path = work_dir / "config.json"
    if path.exists():
        def weights_part(run: dict) -> dict:
            return {**run, "config": {k: v for k, v in run["config"].items() if k not in BOOKKEEPING}}
        old, identity = weights_part(json.loads(path.read_text(encoding="utf-8"))), weights_part(identity)
        if old != identity:
            differ = sorted(k for k in set(old) | set(identity) if old.get(k) != identity.get(k))
            if "config" in differ:
                differ.remove("config")
                differ += sorted(f"config.{k}" for k in set(old["config"]) | set(identity["config"])
                                 if old["config"].get(k) != identity["config"].get(k))
            raise TuneError(f"{work_dir} holds a run with other settings or data ({', '.join(differ)}); "
                            "use --fresh (make finetune FRESH=1) to start over, or another work directory")
        return
    write_atomic(path, dump_json(identity))


@dataclass(frozen=True)
class Checkpoint:
    """The training state after `step` steps, as saved and as resumed (`seconds` to 0.01 s; `rng`
    is the CPU generator's state)."""
    step: int
    tokens: int
    seconds: float
    lora: dict          # {name: tensor}, as tune.lora_state gives
    optimizer: dict     # the optimizer's state_dict
    rng: object         # torch.get_rng_state()


def _checkpoint_dir(work_dir: Path, step: int) -> Path:
    return work_dir / "checkpoints" / f"step-{step:06d}"


def _checkpoint_steps(work_dir: Path) -> list[int]:
    folder = work_dir / "checkpoints"
    if not folder.is_dir():
        return []
    return sorted(int(entry.name[5:]) for entry in folder.iterdir()
                  if entry.name.startswith("step-") and (entry / "state.json").exists())


def save_checkpoint(work_dir: Path, checkpoint: Checkpoint, keep: int) -> None:
    """Write `checkpoint` as a new checkpoint folder and drop all but the last `keep`."""
    import torch
    from safetensors.torch import save_file

    step = checkpoint.step
    with staged_dir(_checkpoint_dir(work_dir, step), prefix=f".step-{step:06d}.") as tmp:
        save_file(checkpoint.lora, str(tmp / "adapter.safetensors"))
        torch.save({"optimizer": checkpoint.optimizer, "rng": checkpoint.rng}, tmp / "optimizer.pt")
        (tmp / "state.json").write_text(dump_json({"step": step, "tokens": checkpoint.tokens,
                                                   "seconds": round(checkpoint.seconds, 2)}))
    for old in _checkpoint_steps(work_dir)[:-keep]:
        shutil.rmtree(_checkpoint_dir(work_dir, old))


def latest_checkpoint(work_dir: Path) -> Checkpoint | None:
    """The last complete checkpoint in `work_dir`, or None when there is none."""
    import torch
    from safetensors.torch import load_file

    steps = _checkpoint_steps(work_dir)
    if not steps:
        return None
    folder = _checkpoint_dir(work_dir, steps[-1])
    try:
        counts = json.loads((folder / "state.json").read_text(encoding="utf-8"))
        # weights_only: tensors and plain containers only, so a checkpoint copied in from elsewhere
        # (another machine, a commit) cannot run code when it is loaded
        saved = torch.load(folder / "optimizer.pt", weights_only=True)
        return Checkpoint(counts["step"], counts["tokens"], counts["seconds"],
                          load_file(str(folder / "adapter.safetensors")), saved["optimizer"], saved["rng"])
    except Exception as err:            # json, pickle, safetensors and torch each raise their own
        first_line = str(err).partition("\n")[0][:160]
        why = ("it holds objects other than tensors and plain data, and loading them could run code"
               if isinstance(err, pickle.UnpicklingError) else f"{type(err).__name__}: {first_line}")
        raise TuneError(f"checkpoint {folder} cannot be read ({why}); delete that folder to resume from "
                        "the one before it, or start over with --fresh") from err


def _log_lines(path: Path):
    """(line, entry) for each whole line of a loss log; a line cut short by a kill is skipped."""
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            continue
        yield line, entry


def truncate_log(path: Path, step: int) -> None:
    """Drop loss lines past `step` (written after the checkpoint a resumed run restarts from)."""
    if not path.exists():
        return
    write_atomic(path, "".join(line + "\n" for line, entry in _log_lines(path)
                               if entry.get("step", 0) <= step and entry.get("split") != "dev"))


def read_loss_log(path: Path) -> list[dict]:
    """The loss curve's entries, skipping a line cut short by a kill."""
    return [entry for _, entry in _log_lines(path)]


def final_train_loss(path: Path, steps_per_epoch: int) -> float | None:
    """Mean step loss over the last epoch's worth of steps."""
    train_steps = [e for e in read_loss_log(path) if "split" not in e]
    tail = train_steps[-max(1, steps_per_epoch):]
    return sum(e["loss"] for e in tail) / len(tail) if tail else None
