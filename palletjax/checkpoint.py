"""Orbax checkpoints: a pytree of arrays (params, optimiser state, step, ...) plus a JSON config.

One checkpoint per step, in `<directory>/<step>/` with two items: `state` (orbax StandardSave) and
`config` (orbax JsonSave: what rebuilds the network, the training settings, history). Orbax writes
each step to a temporary folder and renames it once complete, so a kill mid-save leaves the last
finished checkpoint as the latest one. Saves are synchronous (`wait_until_finished`), which keeps a
host loop that saves then exits simple.

This module depends on nothing else in palletjax, so any stage of the data flow may use it.
"""

from __future__ import annotations

import os
from typing import Any

import orbax.checkpoint as ocp


class Checkpointer:
    """Save and restore (state pytree, JSON config) pairs by step in one folder."""

    def __init__(self, directory: str, max_to_keep: int | None = 3, create: bool = True):
        """create: make the folder if missing (False for reading: a mistyped path creates nothing)."""
        self.directory = os.path.abspath(directory)
        options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=create)
        self.manager = ocp.CheckpointManager(self.directory, options=options)

    def latest_step(self) -> int | None:
        """The newest completed step, or None for an empty folder."""
        return self.manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self.manager.all_steps())

    def save(self, step: int, state: Any, config: dict) -> None:
        """Write step `step` and wait until it is on disk. state: pytree of arrays; config: JSON."""
        self.manager.save(
            int(step),
            args=ocp.args.Composite(state=ocp.args.StandardSave(state), config=ocp.args.JsonSave(config)),
            force=True,
        )
        self.manager.wait_until_finished()

    def restore(self, template: Any, step: int | None = None) -> tuple[Any, dict]:
        """-> (state shaped like `template`, config) of `step` (default: the latest).

        template: a pytree with the saved structure (e.g. freshly initialised params and optimiser
        state); it fixes the tree types (optax NamedTuples), shapes and dtypes of the result.
        """
        step = self._step(step)
        restored = self.manager.restore(
            step, args=ocp.args.Composite(state=ocp.args.StandardRestore(template), config=ocp.args.JsonRestore())
        )
        return restored["state"], dict(restored["config"])

    def restore_config(self, step: int | None = None) -> dict:
        """The JSON config of `step` (default: the latest) alone: enough to rebuild a template."""
        restored = self.manager.restore(self._step(step), args=ocp.args.Composite(config=ocp.args.JsonRestore()))
        return dict(restored["config"])

    def _step(self, step: int | None) -> int:
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint in {self.directory}")
        if step not in self.manager.all_steps():
            raise FileNotFoundError(f"no checkpoint for step {step} in {self.directory}; have {self.all_steps()}")
        return step

    def close(self) -> None:
        self.manager.close()

    def __enter__(self) -> "Checkpointer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def save(directory: str, step: int, state: Any, config: dict) -> None:
    """One-shot `Checkpointer(directory).save(...)`."""
    with Checkpointer(directory) as checkpointer:
        checkpointer.save(step, state, config)


def restore(directory: str, template: Any, step: int | None = None) -> tuple[Any, dict]:
    """One-shot `Checkpointer(directory).restore(...)`."""
    with Checkpointer(directory, create=False) as checkpointer:
        return checkpointer.restore(template, step)
