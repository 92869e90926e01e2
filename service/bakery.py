"""The service's bake workers: child processes running :mod:`service.bake_job`, reused.

A child costs an interpreter start and the imports of numpy, scipy, pydantic and onnx; it is
started at the first bake and kept for the next ones. At most ``workers`` bake at once (the
others wait up to the deadline for one); a child past the deadline is killed (the only way to
stop a computation in flight) and a new one starts at the next bake.

Protocol on the child's pipes: a message is 8 bytes of big-endian length, then that many
bytes. The service sends the job line and the request body (``bake_job.job``), the child
answers one JSON object (``bake_job.run``'s result or the error response to send).
"""

from __future__ import annotations

import asyncio
import logging
import os
import sys
from pathlib import Path

import orjson

log = logging.getLogger("service.bakery")

#: The child's environment: one thread per numerical library (it runs beside the service).
_CHILD_ENV = {name: "1" for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                     "MKL_NUM_THREADS")}
_ROOT = Path(__file__).resolve().parents[1]


class BakeTimeout(Exception):
    """The bake did not finish within the deadline (its child was killed)."""


class BakeBusy(Exception):
    """No bake worker freed up within the deadline."""


class Bakery:
    """At most ``workers`` bake children, each reused; ``timeout_s`` bounds one bake."""

    def __init__(self, workers: int, timeout_s: float):
        self.timeout_s = timeout_s
        self._slots = asyncio.Semaphore(workers)
        self._idle: list[asyncio.subprocess.Process] = []

    async def bake(self, payload: bytes) -> dict:
        """The child's answer to ``payload``; :class:`BakeBusy`, :class:`BakeTimeout`, or
        RuntimeError if the child died."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.timeout_s
        try:
            await asyncio.wait_for(self._slots.acquire(), self.timeout_s)
        except TimeoutError:
            raise BakeBusy() from None
        try:
            child, answer = await asyncio.wait_for(
                self._exchange(self._idle.pop() if self._idle else None, payload),
                max(deadline - loop.time(), 0.0))
        except TimeoutError:
            raise BakeTimeout() from None
        finally:
            self._slots.release()
        self._idle.append(child)
        return answer

    @staticmethod
    async def _exchange(child, payload: bytes):
        """(the child, its answer) for ``payload``, on the idle ``child`` or, if there is none
        or it died while idle, on a new one."""
        if child is not None:
            try:
                return child, await _talk(child, payload)
            except _Died:
                log.warning("bake worker %d had died; starting another", child.pid)
        child = await _spawn()
        try:
            return child, await _talk(child, payload)
        except _Died:
            raise RuntimeError(f"the bake's worker process died (exit {child.returncode})") \
                from None

    @property
    def pids(self) -> list[int]:
        """The idle children's process ids."""
        return [child.pid for child in self._idle]

    async def close(self) -> None:
        """End every idle child (each exits when its standard input closes)."""
        while self._idle:
            await _kill(self._idle.pop())


class _Died(Exception):
    pass


async def _talk(child: asyncio.subprocess.Process, payload: bytes) -> dict:
    """Send ``payload``, read the answer; a child that fails, or is cancelled mid-bake (the
    deadline), is killed."""
    try:
        child.stdin.write(len(payload).to_bytes(8, "big") + payload)
        await child.stdin.drain()
        size = int.from_bytes(await child.stdout.readexactly(8), "big")
        return orjson.loads(await child.stdout.readexactly(size))
    except (asyncio.IncompleteReadError, ConnectionError, orjson.JSONDecodeError):
        await _kill(child)
        raise _Died() from None
    except asyncio.CancelledError:
        await _kill(child)
        raise


async def _spawn() -> asyncio.subprocess.Process:
    env = {**os.environ, **_CHILD_ENV, "PYTHONPATH": os.pathsep.join(
        filter(None, [str(_ROOT), os.environ.get("PYTHONPATH")]))}
    return await asyncio.create_subprocess_exec(
        sys.executable, "-m", "service.bake_job", stdin=asyncio.subprocess.PIPE,
        stdout=asyncio.subprocess.PIPE, env=env, cwd=_ROOT)


async def _kill(child: asyncio.subprocess.Process) -> None:
    if child.returncode is None:
        child.kill()
        await child.wait()
