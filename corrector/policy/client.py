"""Client for a policy served over openpi's websocket protocol (our `server` or openpi's `serve_policy.py`).

    policy = WebsocketPolicy("127.0.0.1", 8000, connections=8)   # or WebsocketPolicy.from_uri("ws://host:8000")
    reply = policy.infer(obs)                  # openpi's call: {"actions": (H, 7) float32, ...}
    actions = policy.infer_batch(obs_list)     # (B, H, 7) float32; failed rows NaN, see last_errors

`infer_batch` keeps up to `connections` requests in flight, one websocket connection per worker
thread. A server answers each connection's requests in order, so several connections are what let B
requests overlap (openpi's server still runs them one at a time, but the transfers and the client-side
packing overlap its inference).
"""

from __future__ import annotations

import concurrent.futures
import http
import queue
import time
import urllib.parse

import numpy as np
import websockets
import websockets.sync.client
from websockets.exceptions import InvalidHandshake, InvalidStatus
from websockets.frames import CloseCode

from corrector.policy import PolicyError, stack_replies, validate_reply, wire

PRIVILEGED_PREFIX = "privileged/"  # simulator-only observation keys; a real openpi server never sees them
FIRST_RETRY_S, MAX_RETRY_S = 0.05, 2.0  # backoff between refused connection attempts, doubling
CONNECT_TIMEOUT_S = 30.0  # s to keep retrying a refused first connection (a server may still be starting)
RECHECK_S = 2.0  # s to retry a server already found unreachable (it costs its connect_timeout once)
CLOSE_TIMEOUT_S = 1.0  # a broken connection is dropped; don't wait long for the server's close frame


class WebsocketPolicy:
    """`Policy` over openpi's websocket protocol.

    Connects once on construction (retrying refused connections for `connect_timeout` s, so the server
    may still be starting) and reads the server's metadata frame into `.metadata`. Other connections
    open lazily in `infer_batch` and reopen after a failure.

    Args:
        host, port: the server (`from_uri` takes "ws://host:port" instead).
        api_key: sent as the header `Authorization: Api-Key <api_key>`.
        connections: websocket connections (requests in flight) used by `infer_batch`.
        min_horizon: shortest acceptable chunk; the loop replans every `min_horizon` actions. Also the
            horizon of an `infer_batch` result in which every row failed.
        connect_timeout: s to keep retrying a refused connection (default CONNECT_TIMEOUT_S); within one batch, once the server has
            been unreachable this long, the remaining requests fail at once.
        request_timeout: s to wait for one reply; a late reply fails that request and drops its connection.
        max_frame_bytes: largest frame accepted from the server (metadata, replies); a larger one fails
            that request and drops its connection. The default (~2.9 MB) is far above any (H, 7) reply.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8000,
        *,
        api_key: str | None = None,
        connections: int = 8,
        min_horizon: int = 5,
        connect_timeout: float | None = None,
        request_timeout: float = 60.0,
        max_frame_bytes: int = wire.DEFAULT_MAX_FRAME_BYTES,
    ):
        if connections < 1:
            raise ValueError(f"connections must be >= 1, got {connections}")
        if not isinstance(max_frame_bytes, int) or max_frame_bytes < 1:
            raise ValueError(f"max_frame_bytes must be a positive int, got {max_frame_bytes!r}")
        self.host, self.port = host, port
        self.uri = f"ws://[{host}]:{port}" if ":" in host else f"ws://{host}:{port}"
        self.connections, self.min_horizon = connections, min_horizon
        self.connect_timeout = CONNECT_TIMEOUT_S if connect_timeout is None else connect_timeout
        self.request_timeout = request_timeout
        self.max_frame_bytes = max_frame_bytes
        self._headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        self.last_errors: dict[int, str] = {}
        # Why the server was last found unreachable (None: it answered). While set, a connection is
        # tried once, at once, instead of for `connect_timeout`: a dead server costs its wait once.
        self._down: str | None = None
        first, self.metadata = self._connect()
        # Idle connections, None for one not open yet; `connections` tokens in all, so a request that
        # takes one never waits while the pool has a free worker.
        self._idle: queue.SimpleQueue[websockets.sync.client.ClientConnection | None] = queue.SimpleQueue()
        for ws in [first] + [None] * (connections - 1):
            self._idle.put(ws)
        self._workers: concurrent.futures.ThreadPoolExecutor | None = None

    @classmethod
    def from_uri(cls, uri: str, **kwargs) -> WebsocketPolicy:
        """WebsocketPolicy.from_uri("ws://127.0.0.1:8000", connections=4)."""
        parts = urllib.parse.urlsplit(uri)
        if parts.scheme != "ws" or not parts.hostname or parts.path not in ("", "/"):
            raise ValueError(f"expected a policy server URI like ws://127.0.0.1:8000, got {uri!r}")
        return cls(parts.hostname, parts.port or 80, **kwargs)  # 80: the ws:// default port

    @property
    def needs_privileged(self) -> bool:
        """Whether the server declared (metadata "needs_privileged") that it wants "privileged/..." keys."""
        return bool(self.metadata.get("needs_privileged", False))

    def infer(self, obs: dict) -> dict:
        """One observation -> the server's reply with validated "actions" (H, 7) float32. Raises PolicyError
        (a server-side error carries the server's error text in its message)."""
        return self._call(self._pack(obs))

    def infer_batch(self, obs_list: list[dict]) -> np.ndarray:
        """B observations -> (B, H, 7) float32 with up to `connections` requests in flight.

        A failed request (invalid reply, server error, connection lost, timeout) gives an all-NaN row and
        an entry in `last_errors`; the other rows go on. Raises only for observations that cannot be
        packed (ValueError/TypeError, before anything is sent).
        """
        payloads = [self._pack(obs) for obs in obs_list]
        if self._workers is None:
            self._workers = concurrent.futures.ThreadPoolExecutor(self.connections, thread_name_prefix="policy-ws")
        unreachable: list[str] = []  # set by the first request that gives up connecting; the rest fail fast
        futures = [self._workers.submit(self._call, p, unreachable) for p in payloads]
        chunks, errors = [], {}
        for i, future in enumerate(futures):
            try:
                chunks.append(future.result()["actions"])
            except PolicyError as e:
                chunks.append(None)
                errors[i] = str(e)
        self.last_errors = errors
        return stack_replies(chunks, self.min_horizon)

    def close(self) -> None:
        """Wait for requests in flight, then close every connection and the worker threads."""
        if self._workers is not None:
            self._workers.shutdown()
            self._workers = None
        for _ in range(self.connections):
            ws = self._idle.get()
            if ws is not None:
                ws.close()
        for _ in range(self.connections):
            self._idle.put(None)

    def __enter__(self) -> WebsocketPolicy:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _pack(self, obs: dict) -> bytes:
        if not isinstance(obs, dict):
            raise TypeError(f"an observation is a dict, got a {type(obs).__name__}")
        if not self.needs_privileged:
            obs = {k: v for k, v in obs.items() if not (isinstance(k, str) and k.startswith(PRIVILEGED_PREFIX))}
        return wire.packb(obs)

    def _connect(self) -> tuple[websockets.sync.client.ClientConnection, dict]:
        """Open one connection, retrying refused attempts with backoff; -> (connection, metadata)."""
        deadline = time.monotonic() + (min(RECHECK_S, self.connect_timeout) if self._down else self.connect_timeout)
        delay, start = FIRST_RETRY_S, time.monotonic()
        while True:
            try:
                ws = websockets.sync.client.connect(
                    self.uri,
                    compression=None,
                    max_size=self.max_frame_bytes,
                    additional_headers=self._headers,
                    open_timeout=max(deadline - time.monotonic(), FIRST_RETRY_S),
                    close_timeout=CLOSE_TIMEOUT_S,
                    legacy=True,
                )  # websockets >= 17.1: the connection itself, its lifetime managed by the pool
                break
            except InvalidStatus as e:
                code = e.response.status_code
                hint = ": wrong or missing api_key" if code == http.HTTPStatus.UNAUTHORIZED else ""
                raise PolicyError(f"{self.uri} refused the websocket connection with HTTP {code}{hint}") from e
            except InvalidHandshake as e:
                raise PolicyError(f"websocket handshake with {self.uri} failed: {e}; is it a policy server?") from e
            except OSError as e:  # refused (not up yet), reset, or timed out
                if time.monotonic() + delay > deadline:
                    waited = f"within {deadline - start:.3g} s" + (" (again)" if self._down else "")
                    self._down = (
                        f"could not connect to {self.uri} {waited} ({e}); is the server running? start "
                        f"one with python -m corrector.policy.server --policy NAME --port {self.port}"
                    )
                    raise PolicyError(self._down) from e
                time.sleep(delay)
                delay = min(2 * delay, MAX_RETRY_S)
        try:
            frame = ws.recv(timeout=max(deadline - time.monotonic(), FIRST_RETRY_S))
            if isinstance(frame, str):
                raise PolicyError(self._server_error(frame))
            metadata = wire.unpackb(frame)
            if not isinstance(metadata, dict):
                raise PolicyError(f"{self.uri} sent a {type(metadata).__name__} as metadata; expected a dict")
        except (TimeoutError, websockets.ConnectionClosed, ValueError) as e:
            ws.close()
            raise PolicyError(
                self._too_big(e, "metadata frame")
                or f"{self.uri} sent no valid metadata frame ({e!r}); is it an openpi policy server?"
            ) from e
        except PolicyError:
            ws.close()
            raise
        self._down = None
        return ws, metadata

    def _call(self, payload: bytes, unreachable: list[str] | None = None) -> dict:
        """One request on an idle connection (opened if needed) -> validated reply. Raises PolicyError.

        `unreachable` is shared by the requests of one batch: the first that fails to connect records
        why, and the others then fail at once instead of each waiting `connect_timeout`.
        """
        ws = self._idle.get()
        try:
            if ws is None:
                if unreachable:
                    raise PolicyError(unreachable[0])
                try:
                    ws, _ = self._connect()
                except PolicyError as e:
                    if unreachable is not None:
                        unreachable.append(str(e))
                    raise
            frame = self._exchange(ws, payload)
        except BaseException:
            # The connection is out of step with its replies (or gone): drop it, reopen on next use.
            if ws is not None:
                ws.close()
                ws = None
            raise
        finally:
            self._idle.put(ws)
        # A bad reply leaves the connection in step, so it stays in the pool.
        try:
            reply = wire.unpackb(frame)
        except ValueError as e:
            raise PolicyError(f"policy reply could not be decoded: {e}") from e
        actions = validate_reply(reply, self.min_horizon)
        return {**reply, "actions": actions}

    def _exchange(self, ws: websockets.sync.client.ClientConnection, payload: bytes) -> bytes:
        try:
            ws.send(payload)
            frame = ws.recv(timeout=self.request_timeout)
        except TimeoutError as e:
            raise PolicyError(f"no reply from {self.uri} within request_timeout={self.request_timeout:g} s") from e
        except (websockets.ConnectionClosed, OSError) as e:
            raise PolicyError(
                self._too_big(e, "reply") or f"connection to {self.uri} lost before the reply: {e}"
            ) from e
        if isinstance(frame, str):  # a server's error (ours: one line; openpi's: a traceback), then it closes
            raise PolicyError(self._server_error(frame))
        return frame

    def _server_error(self, text: str) -> str:
        return f"error in policy server {self.uri}: {text}"

    def _too_big(self, error: Exception, what: str) -> str | None:
        """If this client closed the connection because a frame exceeded max_frame_bytes, the message
        saying so; else None."""
        sent = error.sent if isinstance(error, websockets.ConnectionClosed) else None
        if sent is None or sent.code != CloseCode.MESSAGE_TOO_BIG:
            return None
        return (
            f"{self.uri} sent a {what} over this client's limit ({sent.reason}); a valid reply (H, 7) "
            f"is a few KB: raise max_frame_bytes only if this server's frames are legitimately larger"
        )
