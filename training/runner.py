"""The one training loop of every learner (SB3's ``learn()``): updates, JSONL log, progress bar,
atomic checkpoints at a cadence, resume, and the stop rules (last update, ``stop_after``,
time budget), written once.

An algorithm supplies its own state and one update::

    class Algorithm(Protocol):
        name: str              # "ppo", "dqn": the checkpoint's "algo"
        num_updates: int
        def update(self, update: int) -> dict        # one collect + learn; the log record
        def state_dict(self) -> dict                 # all it needs to resume bit for bit
        def postfix(self, record: dict) -> dict      # progress-bar fields
        def finish(self) -> dict | None              # once, when the run ends (last update
                                                     # or time budget): a last log record
        def describe(self) -> str                    # the progress bar's label

Its constructor does the set-up, including any start phase (the expert start of
``training.expert``), and loads ``state_dict`` from a checkpoint on resume.
"""

from __future__ import annotations

import math
import time
from typing import Protocol

from training.common import FORMAT_VERSION, open_run, save_checkpoint


class Algorithm(Protocol):
    name: str
    num_updates: int

    def update(self, update: int) -> dict: ...

    def state_dict(self) -> dict: ...

    def postfix(self, record: dict) -> dict: ...

    def finish(self) -> dict | None: ...

    def describe(self) -> str: ...


def train(algorithm, cfg, spec, out_dir, *, resume: bool = False, stop_after: int | None = None,
          progress: bool = True, time_budget_s: float | None = None) -> dict:
    """Train ``algorithm`` (an :class:`Algorithm` class, built as ``algorithm(cfg, spec, run,
    progress)``); write ``config.json``, ``system.json``, ``metrics.jsonl``, ``checkpoint.pt``.

    Parameters
    ----------
    cfg : its config (finalized here); spec : core.spec.SystemSpec (on resume the run
        folder's own config and spec are used); out_dir : the run folder.
    resume : continue from ``out_dir/checkpoint.pt`` exactly where it was written.
    stop_after : stop (as if killed, after a checkpoint) once this many updates are done.
    progress : show a tqdm bar with the algorithm's running figures.
    time_budget_s : stop cleanly (checkpoint, best actor kept) after the first update that
        ends past this many seconds of this call (any start phase included).

    Returns
    -------
    dict with the final update count, the last metrics record and why it stopped
    (:meth:`Run.learn`).
    """
    run = Run(out_dir, algorithm.name, cfg, spec, resume, time_budget_s)
    algo = algorithm(run.cfg, run.spec, run, progress)
    return run.learn(algo, checkpoint_every=run.cfg.checkpoint_every, stop_after=stop_after,
                     progress=progress, desc=algo.describe())


class Run:
    """A run folder opened for ``algo_name`` (``common.open_run``), with its deadline.

    Attributes: ``out``, ``log``, ``ckpt`` (the checkpoint dict on resume, else None),
    ``cfg``, ``spec``, ``start`` (first update to run), ``deadline`` (perf_counter seconds).
    """

    def __init__(self, out_dir, algo_name: str, cfg, spec, resume: bool,
                 time_budget_s: float | None = None):
        self.out, self.ckpt_path, self.log, self.ckpt, self.cfg, self.spec = open_run(
            out_dir, algo_name, cfg, spec, resume)
        self.start = 0 if self.ckpt is None else self.ckpt["update"]
        if self.ckpt is not None:
            self.log.truncate(self.ckpt["log_offset"])  # drop records written after it
        self.t0 = time.perf_counter()
        self.deadline = math.inf if time_budget_s is None else self.t0 + time_budget_s

    def checkpoint(self, algo: Algorithm, next_update: int, done: bool) -> None:
        save_checkpoint(self.ckpt_path, {
            "format": FORMAT_VERSION, "algo": algo.name, "config": self.cfg.to_dict(),
            "system": self.spec.to_json(), "update": next_update, "done": done,
            "log_offset": self.log.offset(), **algo.state_dict()})

    def learn(self, algo: Algorithm, *, checkpoint_every: int, stop_after: int | None = None,
              progress: bool = True, desc: str = "") -> dict:
        """Run updates ``start..num_updates`` (or until a stop rule fires).

        Returns ``{"update", "last" (the last record), "wall_s", "out", "stopped"}``, where
        ``stopped`` is ``"done"``, ``"stop_after"`` or ``"time budget"``.
        """
        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=algo.num_updates, initial=self.start, unit="upd",
                       dynamic_ncols=True, desc=desc)
        record: dict = {}
        stopped = "done"
        for update in range(self.start, algo.num_updates):
            record = algo.update(update)
            self.log.write(record)
            done_updates = update + 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix(**algo.postfix(record))
            last = done_updates == algo.num_updates
            if stop_after is not None and done_updates >= stop_after:
                stopped = "stop_after"
            elif time.perf_counter() > self.deadline:
                stopped = "time budget"
            if last or stopped == "time budget":
                final = algo.finish()
                if final is not None:
                    self.log.write(final)
            if last or stopped != "done" or done_updates % checkpoint_every == 0:
                self.checkpoint(algo, done_updates, last)
            if stopped != "done" and not last:
                break
            stopped = "done"
        if bar is not None:
            bar.close()
        if self.start >= algo.num_updates and self.ckpt is not None:
            record = {"update": self.start, "note": "already complete"}
        return {"update": record.get("update", self.start), "last": record,
                "wall_s": time.perf_counter() - self.t0, "out": str(self.out),
                "stopped": stopped}
