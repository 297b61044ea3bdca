"""Micro-batching of the model's queries across clients (asyncio; the model runs in one worker thread).

The first prompt to arrive opens a batch; prompts arriving within ``wait_s`` join it, up to
``max_batch``; the batch is one call of ``generate(prompts) -> texts`` in a single worker
thread (the model is not shared between threads), while the event loop keeps accepting
requests. A model error fails every request of that batch with the error (the next batch
runs normally).

    batcher = MicroBatcher(generator, max_batch=8, wait_s=0.005)
    text = await batcher.submit(prompt)
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

from pldpo.evaluation.agents import call_generator

__all__ = ["MicroBatcher", "ModelError"]


class ModelError(RuntimeError):
    """The model call of a batch failed (its reason is the message)."""


class MicroBatcher:
    """Collects prompts into batches of at most ``max_batch``, waiting at most ``wait_s`` for a batch to fill."""

    def __init__(self, generate: Callable[[list[str]], list[str]], max_batch: int = 8, wait_s: float = 0.005):
        if max_batch < 1 or wait_s < 0:
            raise ValueError(f"max_batch must be >= 1 and wait_s >= 0, got {max_batch}, {wait_s}")
        self.generate, self.max_batch, self.wait_s = generate, max_batch, wait_s
        self.batches = 0  # model calls so far
        self.prompts = 0  # prompts answered (or failed) so far
        self._queue: asyncio.Queue | None = None
        self._task: asyncio.Task | None = None
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="pldpo-model")

    def start(self) -> None:
        """Start the batching task on the running event loop (idempotent)."""
        if self._task is None:
            self._queue = asyncio.Queue()
            self._task = asyncio.get_running_loop().create_task(self._run())

    async def stop(self) -> None:
        """Stop the batching task and the worker thread."""
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None
        self._pool.shutdown(wait=True)

    async def submit(self, prompt: str) -> str:
        """The model's text for ``prompt`` (raises :class:`ModelError` when its batch failed)."""
        self.start()
        future = asyncio.get_running_loop().create_future()
        await self._queue.put((prompt, future))
        return await future

    async def _collect(self) -> list[tuple[str, asyncio.Future]]:
        loop = asyncio.get_running_loop()
        batch = [await self._queue.get()]
        deadline = loop.time() + self.wait_s
        while len(batch) < self.max_batch:
            if not self._queue.empty():
                batch.append(self._queue.get_nowait())
                continue
            left = deadline - loop.time()
            if left <= 0:
                break
            try:
                batch.append(await asyncio.wait_for(self._queue.get(), left))
            except asyncio.TimeoutError:
                break
        return batch

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            batch = await self._collect()
            prompts = [p for p, _ in batch]
            try:
                texts = await loop.run_in_executor(self._pool, call_generator, self.generate, prompts, [None] * len(prompts))
                error = None
            except Exception as exc:  # the model failed: every request of this batch gets the reason
                texts, error = None, ModelError(f"{type(exc).__name__}: {exc}")
            self.batches += 1
            self.prompts += len(batch)
            for i, (_, future) in enumerate(batch):
                if future.done():  # the client went away
                    continue
                if error is not None:
                    future.set_exception(error)
                else:
                    future.set_result(texts[i])

    @property
    def mean_batch(self) -> float:
        return self.prompts / self.batches if self.batches else 0.0
