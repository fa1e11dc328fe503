"""Episodes in lockstep: K episodes of one worker share every decode (`tokensteer eval --batch K`).

Every live episode has one decode in a shared `BatchDecoder` (each row its own decode: the same
result as alone). As soon as an episode's decode ends it runs its chunk (`Episode.advance`) and its
next decode is queued; queued decodes join the running batch `min_join` at a time (iteration-level
batching, as vLLM's scheduler; by default all K, i.e. rounds, which measured cheapest on CPU: the
shared prefill is worth the wait). A slot whose episode ends takes the next job at once, until the
jobs run out. An episode's row is the one `Runner.episode` gives for it (`tests/test_eval_lockstep.py`).
"""

from __future__ import annotations

import multiprocessing
import queue as queues
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from typing import Any, Callable, Sequence

from tokensteer_policy.batch import BatchDecoder

from .evaluate import EvalConfig, Episode, Runner

Job = tuple  # (cfg, task, seed, instruction, steer), as `evaluate.jobs` makes them


def run_lockstep(runner: Runner, jobs: Sequence[Job], k: int, on_row: Callable[[int, dict[str, Any]], None] | None = None,
                 min_join: int | None = None) -> list[dict[str, Any]]:
    """Run `jobs` at most `k` at a time, every decode in one `BatchDecoder`; rows in the jobs' order
    (`on_row(index, row)` as each episode ends). `min_join`: decodes that join the running batch
    together (they share one prefill; default `default_join(k)`: rounds, every episode's decode starting
    together); 1: each joins as soon as it is asked."""
    if k < 1:
        raise ValueError("k must be at least 1")
    engine = runner.engine
    batch = BatchDecoder(engine.model, min_join=default_join(k) if min_join is None else min_join)
    queue = deque(enumerate(jobs))
    slots: dict[int, tuple[int, Episode]] = {}
    rows: list[dict[str, Any] | None] = [None] * len(jobs)

    def next_decode(s: int, i: int, ep: Episode) -> None:
        """Queue the episode's next decode in its slot, or end it and start the slot's next job."""
        while (req := ep.request()) is None:
            rows[i] = ep.result()
            if on_row is not None:
                on_row(i, rows[i])
            if not queue:
                slots.pop(s, None)
                return
            i, (_, task, seed, instruction, steer) = queue.popleft()
            ep = runner.start(task, seed, instruction, steer, slot=s)
        slots[s] = (i, ep)
        batch.add(req, key=s)

    for s in range(min(k, len(jobs))):
        i, (_, task, seed, instruction, steer) = queue.popleft()
        next_decode(s, i, runner.start(task, seed, instruction, steer, slot=s))
    while len(batch):
        for s, result in batch.step():
            i, ep = slots[s]
            ep.advance(engine.chunk(result))
            next_decode(s, i, ep)
    return rows  # type: ignore[return-value]


def default_join(k: int) -> int:
    """How many decodes join a running batch together, for K episodes: all K (rounds: every
    episode's decode starts in one batched prefill). 16 block_bowl episodes of 100 steps at K = 16
    took 18.7 CPU s with rounds, 19.4-22.8 with 8 joining together, 20.6 with 4 and 25.9 with 1
    (`docs/batching.md`): a shared prefill saves more than a row waiting for the round costs."""
    return max(1, k)


_RUNNER: Runner | None = None


def _worker(cfg: EvalConfig, jobs: list[tuple[int, Job]], done: Any) -> None:
    """A pool worker: its share of the jobs in lockstep, each row put on `done` as `(index, row)`."""
    global _RUNNER
    if _RUNNER is None:
        _RUNNER = Runner(cfg)
    index = [i for i, _ in jobs]
    run_lockstep(_RUNNER, [j for _, j in jobs], cfg.batch, lambda n, row: done.put((index[n], row)))


def evaluate_lockstep(cfg: EvalConfig, jobs: Sequence[Job], on_row: Callable[[int, dict[str, Any]], None]) -> list[dict[str, Any]]:
    """Every job, `cfg.batch` in lockstep per worker (`cfg.workers` processes, the jobs dealt out in
    turn so each gets a mix); rows in the jobs' order, `on_row(index, row)` as each ends."""
    if cfg.workers == 1:
        return run_lockstep(Runner(cfg), jobs, cfg.batch, on_row)
    rows: list[dict[str, Any] | None] = [None] * len(jobs)
    shares = [[(i, j) for i, j in enumerate(jobs)][w :: cfg.workers] for w in range(cfg.workers)]
    with multiprocessing.Manager() as manager, ProcessPoolExecutor(cfg.workers) as pool:
        done = manager.Queue()
        futures = [pool.submit(_worker, cfg, share, done) for share in shares if share]
        for _ in range(len(jobs)):
            while True:
                try:
                    i, row = done.get(timeout=5.0)
                    break
                except queues.Empty:  # a worker that died must not leave us waiting forever
                    failed = [f for f in futures if f.done() and f.exception() is not None]
                    if failed:
                        raise failed[0].exception()
            rows[i] = row
            on_row(i, row)
        for f in futures:
            f.result()
    return rows  # type: ignore[return-value]
