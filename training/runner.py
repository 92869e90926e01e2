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
        # model selection (:class:`Selection`), with cfg.selection.eval_every > 0:
        def deterministic_eval(self, weights=None, slots=None, seed=EVAL_SEED) -> float
        def policy_weights(self) -> dict             # a copy of the weights that act

Its constructor does the set-up, including any start phase (the expert start of
``training.expert``, then ``run.selection.mark_start(algo)``), and loads ``state_dict`` from a
checkpoint on resume.
"""

from __future__ import annotations

import math
import time
from typing import Protocol

from training.common import FORMAT_VERSION, open_run, save_checkpoint

EVAL_SEED = 987_654  # periodic deterministic evaluation (model selection), fixed: CRN
CONFIRM_SEED = 555_555  # the final check of the selected actor against the start


class Algorithm(Protocol):
    name: str
    num_updates: int

    def update(self, update: int) -> dict: ...

    def state_dict(self) -> dict: ...

    def postfix(self, record: dict) -> dict: ...

    def finish(self) -> dict | None: ...

    def describe(self) -> str: ...


class Selection:
    """Model selection as a callback of :meth:`Run.learn` (SB3's ``EvalCallback``), the same for
    every algorithm.

    Every ``cfg.selection.eval_every`` updates (and after the last) the algorithm's
    deterministic policy is evaluated (``algo.deterministic_eval()``: fixed seeds, CRN); the
    best weights so far are kept as ``best = {"mse", "update", "actor"}`` (``"actor"``:
    ``algo.policy_weights()``), which is what the checkpoint's ``"best"`` holds and export
    ships. ``eval_every = 0``: off (ship the last). After a start phase (:meth:`mark_start`)
    the start is the best at update 0, and when the run ends the selected weights must also
    beat the start for ``cfg.selection.confirm_slots`` slots on another seed, or the start is
    kept (a selection on eval_slots can be noise).
    """

    def __init__(self, cfg, ckpt: dict | None = None):
        self.every, self.confirm_slots = cfg.selection.eval_every, cfg.selection.confirm_slots
        self.best = (ckpt or {}).get("best") or {"mse": math.inf, "update": 0, "actor": None}
        self.start = (ckpt or {}).get("start")  # the start phase's weights, for the final check
        self.start_mse = (ckpt or {}).get("start_mse", math.nan)  # their evaluation

    def state_dict(self) -> dict:
        return {"best": self.best, "start": self.start, "start_mse": self.start_mse}

    def postfix(self) -> dict:
        return {"det": f"{self.best['mse']:.2f}"} if self.every else {}

    def mark_start(self, algo) -> float:
        """The start phase's policy is the best so far: selection never ships worse."""
        mse = algo.deterministic_eval()
        self.best = {"mse": mse, "update": 0, "actor": algo.policy_weights()}
        self.start, self.start_mse = algo.policy_weights(), mse
        return mse

    def on_update(self, algo, record: dict) -> None:
        """After update ``record["update"]``: evaluate at the cadence, add the eval fields."""
        done = record["update"]
        if not self.every or (done % self.every and done != algo.num_updates):
            return
        det = algo.deterministic_eval()
        record["eval_det_mse"] = det
        if det < self.best["mse"]:
            self.best = {"mse": det, "update": done, "actor": algo.policy_weights()}
        record["eval_best_mse"] = self.best["mse"]
        record["eval_best_update"] = self.best["update"]

    def finish(self, algo) -> dict | None:
        """Keep the start unless the selected weights also beat it on a fresh seed."""
        if self.start is None or self.best["update"] == 0:
            return None
        start, chosen = (algo.deterministic_eval(w, self.confirm_slots, CONFIRM_SEED)
                         for w in (self.start, self.best["actor"]))
        record = {"confirm_start_mse": start, "confirm_best_mse": chosen,
                  "confirm_best_update": self.best["update"], "kept": "best"}
        if not chosen < start:  # the start, with its own evaluation (the card shows it)
            self.best = {"mse": self.start_mse, "update": 0, "actor": self.start}
            record["kept"] = "start"
        return record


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
    ``cfg``, ``spec``, ``start`` (first update to run), ``deadline`` (perf_counter seconds),
    ``selection`` (the :class:`Selection` callback, its state in every checkpoint).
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
        self.selection = Selection(self.cfg, self.ckpt)

    def checkpoint(self, algo: Algorithm, next_update: int, done: bool) -> None:
        save_checkpoint(self.ckpt_path, {
            "format": FORMAT_VERSION, "algo": algo.name, "config": self.cfg.to_dict(),
            "system": self.spec.to_json(), "update": next_update, "done": done,
            "log_offset": self.log.offset(), **self.selection.state_dict(),
            **algo.state_dict()})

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
            self.selection.on_update(algo, record)
            self.log.write(record)
            done_updates = update + 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix(**algo.postfix(record), **self.selection.postfix())
            last = done_updates == algo.num_updates
            if stop_after is not None and done_updates >= stop_after:
                stopped = "stop_after"
            elif time.perf_counter() > self.deadline:
                stopped = "time budget"
            if last or stopped == "time budget":
                for final in (algo.finish(), self.selection.finish(algo)):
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
