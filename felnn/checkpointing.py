"""Checkpoints of a run: the snapshot taken at every repetition boundary, resuming
from it, and Ctrl-C made safe (never inside a checkpoint write)."""

from __future__ import annotations

import copy
import signal
import threading
from pathlib import Path

import torch

from felnn import storage
from felnn.config import ConfigMismatchError, ExperimentConfig
from felnn.learning import History, RunCallback
from felnn.storage import CorruptFileError

__all__ = ["Checkpoints", "Interrupts", "RunInterrupted", "resume_from", "snapshot"]


class RunInterrupted(KeyboardInterrupt):
    """Ctrl-C (SIGINT) ended a run.

    Attributes:
        checkpoint: The checkpoint the run resumes from, or None if nothing was written.
        next_repetition: The repetition a resumed run starts with.
    """

    def __init__(self, checkpoint: Path | None, next_repetition: int) -> None:
        super().__init__()
        self.checkpoint = checkpoint
        self.next_repetition = next_repetition


class Interrupts:
    """SIGINT during a run, made safe.

    The first SIGINT asks the loop to stop at the end of the current repetition; a
    second one stops at once. Neither ever lands inside a checkpoint write
    (:meth:`critical`). Only the main thread can own signals; elsewhere nothing changes.
    """

    def __init__(self) -> None:
        self.requested = 0
        self._critical = 0
        self._installed = False
        self._old = None

    def __enter__(self) -> Interrupts:
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, self._handle)
            self._installed = True
        return self

    def _handle(self, signum, frame) -> None:
        self.requested += 1
        if self.requested >= 2 and not self._critical:
            raise KeyboardInterrupt

    def begin(self) -> None:
        """Enter a section that no SIGINT may interrupt (a checkpoint write)."""
        self._critical += 1

    def end(self) -> None:
        self._critical -= 1

    def __exit__(self, *exc) -> None:
        if self._installed:
            signal.signal(signal.SIGINT, self._old)
            self._installed = False


def snapshot(rep: int, model, optimizer, plant, ctrl, history: History, fixed: dict) -> dict:
    """Everything a checkpoint holds, taken in one step at a repetition boundary.

    The history is part of it, so that the history and the state always belong to the
    same repetition; ``fixed`` carries what does not change (config, test baseline).
    """
    return {
        "next_repetition": rep,
        "model": copy.deepcopy(model.state_dict()),
        "optimizer": copy.deepcopy(optimizer.state_dict()),
        "plant": plant.get_state(),
        "controller": ctrl.state_dict(),
        "rng": torch.get_rng_state(),
        "history": history.state_dict(),
        **fixed,
    }


def resume_from(ckpt_path: Path, config: ExperimentConfig) -> dict | None:
    try:
        found = storage.load_checkpoint(ckpt_path)
    except CorruptFileError as e:
        raise CorruptFileError(f"{e}; start over with --no-resume (resume=False in Python)") from e
    if found is None:
        return None
    ck, _ = found
    if not isinstance(ck.get("config"), dict):
        raise CorruptFileError(f"{ckpt_path} holds no config")
    differences = config.differences(ck["config"])
    if differences:
        raise ConfigMismatchError(ckpt_path, differences)
    return ck


class Checkpoints(RunCallback):
    """Snapshot at every repetition boundary, written every ``checkpoint_every``
    repetitions and at the end; a requested stop (the first Ctrl-C) ends the run at
    the boundary, after the snapshot."""

    def __init__(self, config, parts: tuple, fixed: dict, path: Path, writer, interrupts: Interrupts, start: int,
                 history: History) -> None:  # fmt: skip
        self.config, self.parts, self.fixed, self.path = config, parts, fixed, path
        self.writer, self.interrupts = writer, interrupts
        self.snapshot = snapshot(start, *parts, history, fixed)

    def write(self, snapshot: dict) -> None:
        self.interrupts.begin()
        try:
            storage.save_checkpoint(self.path, snapshot)
            self.writer.flush()
        finally:
            self.interrupts.end()

    def on_repetition_end(self, repetition: int, history: History) -> None:
        done = repetition + 1
        self.snapshot = snapshot(done, *self.parts, history, self.fixed)
        if done % self.config.checkpoint_every == 0 or done == self.config.repetitions:
            self.write(self.snapshot)
        if self.interrupts.requested and done < self.config.repetitions:
            # After the last repetition there is nothing to stop: the run writes its outputs.
            raise KeyboardInterrupt
