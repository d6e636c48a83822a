"""A training run's directory: its config, metrics, checkpoints, progress bar and curves.

Both trainings (the reward model and the policies) keep a run in one directory:

    OUT/config.json     the run's configuration (what a resume must match)
    OUT/metrics.jsonl   one JSON row per logged point
    OUT/curves.png      the training curves
    OUT/checkpoints/    orbax checkpoints: named pytrees plus a JSON `meta`

The resume rule, the same for both: a run directory that already holds a checkpoint is resumed
from its newest one when the configuration is the same, and refused, with one line naming the
first field that differs, when it is not. A fresh (or empty) directory starts a new run.
"""

from __future__ import annotations

import contextlib
import json
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import jax
import numpy as np

from halo_jax.errors import InputError
from halo_jax.io import atomic_write_text, write_jsonl

__all__ = ["RunDir", "check_out_dir", "first_difference", "load_checkpoint", "progress_bar",
           "CONFIG_FILE", "METRICS_FILE", "CURVES_FILE", "CHECKPOINT_DIR"]

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
CURVES_FILE = "curves.png"
CHECKPOINT_DIR = "checkpoints"


def _json(d: dict) -> dict:
    """`d` as it reads back from JSON (tuples become lists, unknown types strings)."""
    return json.loads(json.dumps(d, default=str))


def _one_line(err: BaseException, limit: int = 160) -> str:
    text = " ".join(str(err).split())
    return f"{type(err).__name__}: {text[:limit]}{'...' if len(text) > limit else ''}"


def check_out_dir(path, flag: str = "--out") -> Path:
    """`path` as a Path; InputError when it exists and is not a directory."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"{flag}: {path} exists and is not a directory")
    return path


def first_difference(saved, current, prefix: str = "") -> str | None:
    """Dotted name of the first field where two JSON trees differ (None when equal)."""
    if isinstance(saved, dict) and isinstance(current, dict):
        for k in list(saved) + [k for k in current if k not in saved]:
            if k not in saved or k not in current:
                return f"{prefix}{k}"
            d = first_difference(saved[k], current[k], f"{prefix}{k}.")
            if d is not None:
                return d
        return None
    return None if saved == current else prefix.rstrip(".") or "(the whole configuration)"


def _lookup(tree, dotted: str):
    for part in dotted.split("."):
        if not isinstance(tree, dict) or part not in tree:
            return "(absent)"
        tree = tree[part]
    return tree


def _manager(root: Path, keep: int | None, create: bool):
    import orbax.checkpoint as ocp

    return ocp.CheckpointManager(root.absolute(), options=ocp.CheckpointManagerOptions(
        max_to_keep=keep, enable_async_checkpointing=False, create=create))


def _finished_steps(root: Path) -> list[int]:
    return sorted(int(p.name) for p in root.glob("[0-9]*") if p.is_dir() and p.name.isdigit())


class RunDir:
    """One run's directory, opened under the resume rule (see the module docstring).

    Args:
      path: the run directory (created on the first write, not before).
      config: the run's configuration as a JSON-able dict: written to config.json, and what a
        resumed run must match field for field.
      keep: checkpoints orbax keeps.
    Raises:
      InputError (one line) when `path` is a file, or holds a checkpoint of another
      configuration, or a config.json that cannot be read. Nothing is written before these checks.
    """

    def __init__(self, path, config: dict, *, keep: int):
        self.path = check_out_dir(path)
        self.config = _json(config)
        self.keep = keep
        self.checkpoints = self.path / CHECKPOINT_DIR
        self.resuming = self.checkpoints.is_dir() and bool(_finished_steps(self.checkpoints))
        if self.resuming:
            cfg_path = self.path / CONFIG_FILE
            try:
                saved = json.loads(cfg_path.read_text())
            except (OSError, ValueError) as err:
                raise InputError(f"{cfg_path}: cannot read the configuration of the run to resume "
                                 f"({_one_line(err, 80)})") from None
            diff = first_difference(saved, self.config)
            if diff is not None:
                raise InputError(f"{cfg_path}: {diff} is {json.dumps(_lookup(saved, diff))[:60]} in this run, "
                                 f"{json.dumps(_lookup(self.config, diff))[:60]} now; resuming needs the same "
                                 f"configuration (pick another --out)")
        self._mgr = None
        self._written = None  # len(history) of the last checkpoint_state, for finish_state

    @property
    def manager(self):
        if self._mgr is None:
            self._mgr = _manager(self.checkpoints, self.keep, create=True)
        return self._mgr

    def start(self) -> None:
        """Create the directory and write config.json (the same file again on a resume)."""
        self.path.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.path / CONFIG_FILE, json.dumps(self.config, indent=2) + "\n")

    def restore(self, targets: dict[str, Any]) -> tuple[dict, dict] | None:
        """(items, meta) of the newest checkpoint restored onto `targets` (pytrees of the right
        structure; their shapes and dtypes are used), or None when there is none."""
        import orbax.checkpoint as ocp

        if not self.resuming:
            return None
        step = self.manager.latest_step()
        if step is None:
            return None
        args = {k: ocp.args.StandardRestore(jax.tree.map(ocp.utils.to_shape_dtype_struct, v))
                for k, v in targets.items()}
        try:
            out = self.manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore(), **args))
        except Exception as err:  # orbax / TensorStore raise many types for damaged files
            raise InputError(f"{self.checkpoints / str(step)}: unreadable checkpoint ({_one_line(err)})") from None
        meta = out["meta"]
        return {k: out[k] for k in targets}, meta

    def save(self, step: int, items: dict[str, Any], meta: dict) -> None:
        """Checkpoint `items` (named pytrees) and `meta` (JSON) as `step`, synchronously."""
        import orbax.checkpoint as ocp

        args = {k: ocp.args.StandardSave(v) for k, v in items.items()}
        self.manager.save(step, args=ocp.args.Composite(meta=ocp.args.JsonSave(_json(meta)), **args), force=True)
        self.manager.wait_until_finished()

    def resume_state(self, state) -> tuple[Any, list[dict], int]:
        """(state, history, step) of a loop whose checkpoints hold {"state"} and meta {"history",
        "step"}: the newest checkpoint's, or `state`, [] and 0 for a fresh run; then `start()`."""
        history: list[dict] = []
        step = 0
        restored = self.restore({"state": state})
        if restored is not None:
            items, meta = restored
            history, step = list(meta["history"]), int(meta["step"])
            state = jax.tree.map(_placed_like, items["state"], state)
        self.start()
        return state, history, step

    def checkpoint_state(self, step: int, state, history: list[dict], plot: Callable) -> None:
        """metrics.jsonl, the curves (`plot(history, curves_path)`) and a checkpoint of such a loop."""
        self.write_metrics(history)
        plot(history, self.curves_path)
        self.save(step, {"state": state}, {"history": history, "step": step})
        self._written = len(history)

    def finish_state(self, step: int, state, history: list[dict], plot: Callable) -> None:
        """End such a loop: checkpoint `step` unless the newest checkpoint is it; metrics.jsonl and
        the curves rewritten only if no checkpoint of this process wrote the whole `history` (a
        finished run resumed with nothing left to do); then `close()`."""
        if self.latest_step() != step:
            self.checkpoint_state(step, state, history, plot)
        elif self._written != len(history):
            self.write_metrics(history)
            plot(history, self.curves_path)
        self.close()

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def write_metrics(self, rows: list[dict]) -> None:
        write_jsonl(self.path / METRICS_FILE, rows)

    @property
    def curves_path(self) -> Path:
        return self.path / CURVES_FILE

    def close(self) -> None:
        if self._mgr is not None:
            self._mgr.close()
            self._mgr = None


def _placed_like(restored, template):
    """A restored leaf committed to its device only if the fresh state's leaf is: orbax commits
    every array it restores, while a fresh state (a jit output of uncommitted inputs) is not, and
    jit compiles a second set of programs for committed arguments. Uncommitted like the fresh
    state, a resumed run calls the programs a fresh run in the process compiled."""
    if isinstance(template, jax.Array) and isinstance(restored, jax.Array) and not template.committed \
            and restored.committed:
        return jax.device_put(np.asarray(restored))
    return restored


def load_checkpoint(path, step: int | None = None) -> tuple[dict, dict]:
    """(the 'state' item as nested dicts of NumPy arrays, meta dict) of a run directory's
    checkpoint (or of its checkpoints/ folder), without a template."""
    import orbax.checkpoint as ocp

    path = Path(path)
    root = path / CHECKPOINT_DIR if (path / CHECKPOINT_DIR).is_dir() else path
    if not root.is_dir():
        raise InputError(f"{path}: not a training run or checkpoint directory")
    step = (max(_finished_steps(root), default=None)) if step is None else step
    if step is None:
        raise InputError(f"{root}: holds no finished checkpoint")
    if not (root / str(step)).is_dir():
        raise InputError(f"{root}: holds no checkpoint of step {step}")
    try:
        mgr = _manager(root, None, create=False)
        out = mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(),
                                                        meta=ocp.args.JsonRestore()))
    except Exception as err:  # orbax / TensorStore raise many types for damaged files
        raise InputError(f"{root / str(step)}: unreadable checkpoint ({_one_line(err)})") from None
    return out["state"], out["meta"]


@contextlib.contextmanager
def progress_bar(label: str, total: int, completed: int, unit: str, enabled: bool = True) -> Iterator[Callable]:
    """A progress bar with the rate (units/s, over this process's work) and the ETA.

    Yields `update(completed, info="")`.
    """
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                               TimeRemainingColumn)

    columns = [TextColumn(f"[bold]{label}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[rate]}"),
               TextColumn("{task.fields[info]}"), TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn()]
    t0, start = time.perf_counter(), completed
    with Progress(*columns, disable=not enabled, transient=False) as bar:
        task = bar.add_task(label, total=total, completed=completed, rate="", info="")

        def update(done: int, info: str | None = None) -> None:
            rate = (done - start) / max(time.perf_counter() - t0, 1e-9)
            fields = {"rate": f"{rate:.2f} {unit}/s"}
            if info is not None:
                fields["info"] = info
            bar.update(task, completed=done, **fields)

        yield update
