"""A policy behind a websocket: many robots at once, their requests batched into one forward pass.

Each connection is one robot with its own episode memory (anchor, caches, rng) kept on the device. `act`
requests that arrive together (within `batch_window_s` of the first, up to `max_batch`; a batch waits only while
other robots in an episode have not sent theirs, so a lone robot never waits) are checked and resized one by
one (on a pool of host threads, as they arrive), then stacked, padded to a bucket size (1, 2, 4, ... max_batch:
one compile per bucket) and run as one `Policy.act_prepared` call; every robot gets back its own row. A request
that fails its checks is answered with an error and leaves the others, its own episode and the server untouched.
All policy calls run on one worker thread, so the event loop keeps accepting connections and messages meanwhile.
The protocol is in `client.py`.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import http
import logging
import os
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np

from anchorvla_jax.inference.frames import ObservationError
from anchorvla_jax.inference.policy import Policy, batch_of_one
from anchorvla_jax.serving.client import PROTOCOL_VERSION, ProtocolError, pack, unpack

log = logging.getLogger(__name__)


class RequestError(ValueError):
    """A request that cannot be served as sent (its reply is an error message)."""


@dataclasses.dataclass
class _Session:
    robot: str
    memory: dict | None = None  # one row of the policy's episode memory; None before the first reset


@dataclasses.dataclass
class _ActRequest:
    session: _Session
    inputs: tuple  # (images, state, refresh) of one robot, checked and resized (`Policy.model_inputs`)
    reply: asyncio.Future
    received: float


def _batch_buckets(max_batch: int) -> list[int]:
    sizes, size = [], 1
    while size < max_batch:
        sizes.append(size)
        size *= 2
    return sizes + [max_batch]


class PolicyServer:
    def __init__(self, policy: Policy, host: str = "0.0.0.0", port: int = 8000, max_batch: int = 8,
                 batch_window_s: float = 0.002, buckets: tuple[int, ...] | None = None):
        """`buckets`: the batch sizes compiled (a batch is padded to the next one); default 1, 2, 4, ...
        max_batch. Fewer buckets mean fewer compiles and more padding."""
        if max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}")
        self.policy = policy
        self.host, self.port = host, port
        self.max_batch = max_batch
        self.batch_window_s = batch_window_s
        self.buckets = sorted(buckets) if buckets else _batch_buckets(max_batch)
        if self.buckets[-1] != max_batch or self.buckets[0] < 1:
            raise ValueError(f"buckets {self.buckets} must be positive and end at max_batch {max_batch}")
        self.metadata = {**policy.metadata(), "max_batch": max_batch}
        self.batch_sizes: list[int] = []  # rows of every forward pass served (tests and logs read it)
        self._worker = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy")
        # Checks and resizes (PIL and OpenCV release the GIL) run beside the forward pass, one request each.
        self._prepare = concurrent.futures.ThreadPoolExecutor(max_workers=max(1, min(8, os.cpu_count() or 1)),
                                                              thread_name_prefix="prepare")
        self._queue: asyncio.Queue | None = None
        self._robots = 0
        self._sessions: set[int] = set()  # ids of connected sessions that have an episode (may send `act`)
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None

    # -- running ------------------------------------------------------------------------------------
    async def serve(self) -> None:
        """Serves until `stop()` (or the task is cancelled)."""
        from websockets.asyncio.server import serve

        self._loop = asyncio.get_running_loop()
        self._queue = asyncio.Queue()
        self._stop = asyncio.Event()
        batcher = asyncio.create_task(self._batch_loop())
        async with serve(self._handle, self.host, self.port, max_size=None, compression=None,
                         process_request=self._health) as server:
            self.port = server.sockets[0].getsockname()[1]
            log.info("serving %s on ws://%s:%d (max batch %d)", self.metadata["source"], self.host, self.port,
                     self.max_batch)
            self._ready.set()
            await self._stop.wait()
        batcher.cancel()
        self._worker.shutdown(wait=True)
        self._prepare.shutdown(wait=True)

    def start_in_thread(self) -> "PolicyServer":
        """Runs `serve` on a background thread (its own event loop) and returns once it listens."""
        thread = threading.Thread(target=lambda: asyncio.run(self.serve()), name="policy-server", daemon=True)
        thread.start()
        if not self._ready.wait(timeout=120):
            raise RuntimeError("the policy server did not start listening within 120 s")
        self._thread = thread
        return self

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        thread = getattr(self, "_thread", None)
        if thread is not None:
            thread.join(timeout=60)

    def warm_up(self) -> float:
        """Compiles every bucket's forward pass before the first robot connects; returns the seconds it took."""
        start = time.perf_counter()
        height, width = self.policy.config.image_shape
        for size in self.buckets:
            memory = self.policy.start_episodes(["warm up"] * size, jax.random.split(jax.random.PRNGKey(0), size))
            images = np.zeros((size, len(self.policy.cameras), height, width, 3), np.uint8)
            state = jnp.zeros((size, self.policy.state_dim), jnp.float32)
            out, _ = self.policy.act_prepared(images, state, np.zeros((size,), bool), memory)
            jax.block_until_ready(out)
        return time.perf_counter() - start

    @staticmethod
    def _health(connection, request):
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        return None

    # -- one connection -------------------------------------------------------------------------------
    async def _handle(self, connection) -> None:
        self._robots += 1
        session = _Session(robot=f"robot {self._robots} ({connection.remote_address[0]})")
        log.info("%s connected", session.robot)
        await connection.send(pack({"type": "metadata", "protocol": PROTOCOL_VERSION, "metadata": self.metadata}))
        from websockets.exceptions import ConnectionClosed

        try:
            async for data in connection:
                reply = await self._reply(session, data)
                if session.memory is not None:
                    self._sessions.add(id(session))
                await connection.send(pack(reply))
        except ConnectionClosed:
            pass
        finally:
            self._sessions.discard(id(session))
            log.info("%s disconnected", session.robot)

    async def _reply(self, session: _Session, data) -> dict:
        kind = None
        try:
            message = unpack(data)
            if not isinstance(message, dict) or not isinstance(message.get("type"), str):
                raise RequestError("a request is a map with a 'type' (reset, act, observe or metadata)")
            kind = message["type"]
            if kind == "metadata":
                return {"type": "metadata", "protocol": PROTOCOL_VERSION, "metadata": self.metadata}
            if kind == "reset":
                return await self._run(self._reset, session, message)
            if session.memory is None and kind in ("act", "observe"):
                raise RequestError(f"'{kind}' before 'reset': send {{'type': 'reset', 'instruction': ...}} first")
            if kind == "act":
                received = time.perf_counter()
                loop = asyncio.get_running_loop()
                inputs = await loop.run_in_executor(self._prepare, self._prepare_act, session, message)
                future = loop.create_future()
                await self._queue.put(_ActRequest(session, inputs, future, received))
                return await future
            if kind == "observe":
                return await self._run(self._observe, session, message)
            raise RequestError(f"unknown request type {kind!r}: reset, act, observe or metadata")
        except (RequestError, ProtocolError, ObservationError) as error:
            return {"type": "error", "request": kind, "error": str(error)}
        except Exception as error:  # a bug must not take the server down: the robot learns, the log keeps it
            log.exception("%s: %s request failed", session.robot, kind)
            return {"type": "error", "request": kind, "error": f"internal error: {type(error).__name__}: {error}"}

    async def _run(self, fn, *args):
        return await asyncio.get_running_loop().run_in_executor(self._worker, fn, *args)

    # -- work on the policy thread ---------------------------------------------------------------------
    def _reset(self, session: _Session, message: dict) -> dict:
        instruction = message.get("instruction")
        if not isinstance(instruction, str) or not instruction.strip():
            raise RequestError("'reset' needs a non-empty 'instruction' string")
        seed = message.get("seed", 0)
        if not isinstance(seed, int) or isinstance(seed, bool):
            raise RequestError(f"'seed' must be an integer, got {seed!r}")
        session.memory = self.policy.start_episodes([instruction], jax.random.PRNGKey(seed)[None])
        return {"type": "reset"}

    def _observe(self, session: _Session, message: dict) -> dict:
        session.memory = self.policy.observe_batch(batch_of_one(message.get("observation")), session.memory)
        return {"type": "observed"}

    def _prepare_act(self, session: _Session, message: dict) -> tuple:
        """One robot's checked, resized inputs (raises ObservationError with the reason)."""
        return self.policy.model_inputs(batch_of_one(message.get("observation")), session.memory,
                                        [bool(message.get("refresh_anchor", False))])

    def _act_batch(self, requests: list[_ActRequest]) -> list[dict]:
        """One forward pass for every request of the batch (padded to a bucket by repeating the last)."""
        n = len(requests)
        size = next(b for b in self.buckets if b >= n)
        chosen = requests + [requests[-1]] * (size - n)  # the padding rows' results are dropped
        images = np.concatenate([np.asarray(r.inputs[0]) for r in chosen])
        state = jnp.concatenate([r.inputs[1] for r in chosen])
        refresh = np.concatenate([r.inputs[2] for r in chosen])
        memory = jax.tree_util.tree_map(lambda *leaves: jnp.concatenate(leaves), *[r.session.memory for r in chosen])
        start = time.perf_counter()
        out, memory = self.policy.act_prepared(images, state, refresh, memory)
        actions, chunks = np.asarray(out["actions"]), np.asarray(out["action_chunk"])
        infer_ms = 1000 * (time.perf_counter() - start)
        self.batch_sizes.append(n)
        replies = []
        for row, request in enumerate(requests):
            request.session.memory = jax.tree_util.tree_map(lambda x, r=row: x[r:r + 1], memory)
            replies.append({"type": "actions", "actions": actions[row], "action_chunk": chunks[row],
                            "timing": {"infer_ms": infer_ms, "batch_size": n, "padded_batch_size": size,
                                       "queue_ms": 1000 * (start - request.received)}})
        return replies

    async def _batch_loop(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            batch = [await self._queue.get()]
            deadline = loop.time() + self.batch_window_s
            # Wait for the other robots that are in an episode; a lone robot is served at once.
            while len(batch) < min(self.max_batch, len(self._sessions)):
                if not self._queue.empty():
                    batch.append(self._queue.get_nowait())
                    continue
                timeout = deadline - loop.time()
                if timeout <= 0:
                    break
                try:
                    batch.append(await asyncio.wait_for(self._queue.get(), timeout))
                except asyncio.TimeoutError:
                    break
            try:
                replies = await self._run(self._act_batch, batch)
            except Exception as error:  # noqa: BLE001 - every waiting robot gets the reason, the server goes on
                log.exception("a batch of %d act requests failed", len(batch))
                replies = [{"type": "error", "request": "act", "error": f"internal error: {type(error).__name__}: "
                                                                       f"{error}"}] * len(batch)
            for request, reply in zip(batch, replies):
                if not request.reply.done():
                    request.reply.set_result(reply)
