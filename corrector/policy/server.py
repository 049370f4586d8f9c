"""Serve a registered embedded policy over openpi's websocket protocol.

    python -m corrector.policy.server --policy noop|scripted|bc[:RUN] [--host 127.0.0.1] [--port 8000] [--api-key K] \
        [--policy-arg horizon=10 ...] [--max-frame-bytes N]

The protocol is that of openpi's `WebsocketPolicyServer`, so our `client.WebsocketPolicy` and openpi's
`WebsocketClientPolicy` can both talk to it:

- on connect the server sends one binary frame, `packb(policy.metadata)`;
- each request is a binary frame `packb(obs)`; the reply is `packb(policy.infer(obs))` plus
  "server_timing": {"infer_ms": time in infer, "prev_total_ms": server time for the previous request
  on this connection (from the second request on)};
- on any error the server sends one text frame and closes the connection with code 1011 (internal
  error), as openpi does; the text is one line, "ExceptionType: message" (openpi sends the traceback;
  ours goes to the server's log only, so clients never see the server's code paths);
- a frame over `--max-frame-bytes` (default `wire.DEFAULT_MAX_FRAME_BYTES`, ~2.9 MB: 8x the largest
  valid observation) is refused from its header, before its payload is read: the client gets a
  one-line "PayloadTooBig: ..." text frame, then close code 1009 (message too big);
- `GET /healthz` answers 200 "OK\\n".

An error ends only its own connection; the server goes on serving the others.

The default host is 127.0.0.1. `--host 0.0.0.0` (openpi's default) exposes the policy on every network
the machine is on; pair it with `--api-key`, which refuses connections lacking the header
`Authorization: Api-Key K` with HTTP 401.

Concurrency: the asyncio event loop serves every connection, so frames of all connections are
received, decoded and sent concurrently, while `policy.infer` runs on one dedicated worker thread.
Inference calls are therefore serialized (a policy need not be thread-safe, and a GPU policy would
serialize anyway) but never stall the other connections' I/O. openpi's server runs infer on the event
loop itself. Neither batches requests across connections.
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import hmac
import http
import logging
import sys
import threading
import time

import websockets
import websockets.asyncio.server as ws_server
from websockets.frames import CloseCode
from websockets.protocol import State

from corrector.policy import Policy, registry, wire
from envs_mjx import cli

logger = logging.getLogger(__name__)

ERROR_CLOSE_REASON = "Internal server error. Error included in previous frame."  # openpi's wording, minus the traceback


def error_line(e: BaseException) -> str:
    """What a client is told about a failed request: "ExceptionType: message", on one line."""
    message = " ".join(str(e).split())  # a multi-line message folded onto one line
    return f"{type(e).__name__}: {message}" if message else type(e).__name__


class _Connection(ws_server.ServerConnection):
    """A connection that answers an oversize frame as any other error: a one-line text frame first.

    websockets reads a frame's size from its header and, over `max_size`, fails the connection
    (`protocol.fail`: close frame 1009, stop reading) without buffering the payload. Wrapping that
    call queues our text frame just ahead of the close frame, so openpi's clients, which look for a
    text frame, report why instead of a bare close.
    """

    def __init__(self, protocol, *args, **kwargs):
        super().__init__(protocol, *args, **kwargs)
        fail = protocol.fail

        def fail_with_error_frame(code: int, reason: str = "") -> None:
            if code == CloseCode.MESSAGE_TOO_BIG and protocol.state is State.OPEN:
                logger.warning("refused a frame from %s: %s", self.remote_address, reason)
                protocol.send_text(
                    f"PayloadTooBig: {reason}; send smaller frames, or start the server with a larger "
                    "--max-frame-bytes".encode()
                )
            fail(code, reason)

        protocol.fail = fail_with_error_frame


def _timed_infer(policy: Policy, obs: dict) -> tuple[dict, float]:
    """policy.infer(obs) -> (a shallow copy of the reply, ms spent in infer)."""
    t0 = time.monotonic()
    reply = policy.infer(obs)
    infer_ms = (time.monotonic() - t0) * 1000
    if not isinstance(reply, dict):
        raise TypeError(
            f"{type(policy).__name__}.infer returned a {type(reply).__name__}; expected a dict with 'actions'"
        )
    return dict(reply), infer_ms  # copy: the policy may hand out a dict it keeps


class ServerHandle:
    """A policy server running on its own event-loop thread. Use `serve` to start one.

    `.port` is the bound port (useful with port 0); `.close()` stops listening, closes every connection
    (code 1001) and returns once the inference in flight, if any, has finished. Also a context manager.
    """

    def __init__(self, policy: Policy, host: str, port: int, api_key: str | None, max_frame_bytes: int):
        self.policy, self.host, self.port = policy, host, port
        self._api_key, self.max_frame_bytes = api_key, max_frame_bytes
        # One worker: inference calls are serialized, the event loop stays free for I/O.
        self._infer_pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy-infer")
        self._ready = threading.Event()
        self._startup_error: BaseException | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=asyncio.run, args=(self._main(),), name="policy-server", daemon=True)

    @property
    def uri(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def _start(self) -> None:
        self._thread.start()
        self._ready.wait()
        if self._startup_error is not None:
            self._thread.join()
            self._infer_pool.shutdown()
            raise self._startup_error

    async def _main(self) -> None:
        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        try:
            server = await ws_server.serve(
                self._handle,
                self.host,
                self.port,
                compression=None,
                max_size=self.max_frame_bytes,
                create_connection=_Connection,
                process_request=self._process_request,
            )
        except BaseException as e:  # e.g. the port is taken: re-raised in the thread that called serve()
            self._startup_error = e
            self._ready.set()
            return
        async with server:
            self.port = server.sockets[0].getsockname()[1]
            self._ready.set()
            await self._stop.wait()

    def _process_request(self, connection: ws_server.ServerConnection, request: ws_server.Request):
        """Before the websocket handshake: answer /healthz, refuse a missing or wrong API key."""
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self._api_key is not None:
            sent = request.headers.get("Authorization", "")
            if not hmac.compare_digest(sent.encode(), f"Api-Key {self._api_key}".encode()):
                return connection.respond(
                    http.HTTPStatus.UNAUTHORIZED,
                    "missing or wrong API key: send the header 'Authorization: Api-Key <key>'\n",
                )
        return None

    async def _handle(self, ws: ws_server.ServerConnection) -> None:
        logger.info("connection from %s opened", ws.remote_address)
        loop = asyncio.get_running_loop()
        try:
            await ws.send(wire.packb(self.policy.metadata))
            prev_total_ms = None
            async for frame in ws:  # ends when the client closes the connection
                t0 = time.monotonic()
                if isinstance(frame, str):
                    raise TypeError("expected a binary msgpack frame with an observation dict, got a text frame")
                obs = wire.unpackb(frame)
                if not isinstance(obs, dict):
                    raise TypeError(f"expected an observation dict, got a {type(obs).__name__}")
                reply, infer_ms = await loop.run_in_executor(self._infer_pool, _timed_infer, self.policy, obs)
                reply["server_timing"] = {"infer_ms": infer_ms}
                if prev_total_ms is not None:
                    reply["server_timing"]["prev_total_ms"] = prev_total_ms
                await ws.send(wire.packb(reply))
                prev_total_ms = (time.monotonic() - t0) * 1000
        except websockets.ConnectionClosed:
            pass
        except Exception as e:
            logger.exception("request from %s failed", ws.remote_address)  # the traceback stays in our log
            try:
                await ws.send(error_line(e))
                await ws.close(code=CloseCode.INTERNAL_ERROR, reason=ERROR_CLOSE_REASON)
            except websockets.ConnectionClosed:
                pass
        logger.info("connection from %s closed", ws.remote_address)

    def wait(self) -> None:
        """Block until the server stops (Ctrl-C raises KeyboardInterrupt here)."""
        self._thread.join()

    def close(self) -> None:
        if self._loop is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
            self._thread.join()
        self._infer_pool.shutdown(cancel_futures=True)

    def __enter__(self) -> ServerHandle:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def serve(
    policy: Policy,
    host: str = "127.0.0.1",
    port: int = 8000,
    api_key: str | None = None,
    *,
    max_frame_bytes: int = wire.DEFAULT_MAX_FRAME_BYTES,
) -> ServerHandle:
    """Start serving `policy` on ws://host:port in a background thread; returns once it listens.

    port 0 picks a free port (read it from `.port`). With `api_key`, connections must send
    `Authorization: Api-Key <api_key>`. A request frame over `max_frame_bytes` is refused with an
    error frame and closes that connection.
    """
    if not isinstance(max_frame_bytes, int) or max_frame_bytes < 1:
        raise ValueError(
            f"max_frame_bytes must be a positive int, got {max_frame_bytes!r}; the default, "
            f"{wire.DEFAULT_MAX_FRAME_BYTES}, fits two 224 x 224 views with 8x headroom"
        )
    handle = ServerHandle(policy, host, port, api_key, max_frame_bytes)
    handle._start()
    return handle


def _port(text: str) -> int:
    """`--port`: an integer in 0..65535."""
    try:
        port = int(text)
    except ValueError:
        port = -1
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"expected a TCP port 0..65535 (0: any free port), got {text!r}")
    return port


def _parse_policy_arg(item: str) -> tuple[str, int | float | bool | str]:
    try:
        return registry.parse_arg(item)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


@cli.command
def main(argv: list[str] | None = None) -> int:
    ap = cli.parser(__doc__)
    ap.add_argument(
        "--policy",
        default="noop",
        help=f"registered policy ({', '.join(registry.names())}), with factory arguments after a colon "
        "as the other commands take them (bc:RUN_OR_CHECKPOINT, scripted:notice_prob=0.6)",
    )
    ap.add_argument(
        "--policy-arg",
        action="append",
        default=[],
        type=_parse_policy_arg,
        metavar="KEY=VALUE",
        help="keyword argument for the policy factory; repeat for several",
    )
    ap.add_argument("--host", default="127.0.0.1", help="bind address; 0.0.0.0 exposes the server to the network")
    ap.add_argument("--port", type=_port, default=8000, help="0 picks a free port")
    ap.add_argument("--api-key", default=None, help="require the header 'Authorization: Api-Key KEY'")
    ap.add_argument(
        "--max-frame-bytes",
        type=int,
        default=wire.DEFAULT_MAX_FRAME_BYTES,
        metavar="N",
        help="largest request frame accepted (default %(default)s: 8x a LIBERO observation with two "
        "224 x 224 views); larger ones get an error frame",
    )
    args = ap.parse_args(argv)
    if args.max_frame_bytes < 1:
        ap.error(f"--max-frame-bytes must be >= 1, got {args.max_frame_bytes}")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    with cli.bad_input():
        if args.policy.startswith("ws://"):
            raise ValueError(f"--policy {args.policy!r}: the server serves an embedded policy, not another server")
        name, kwargs = registry.parse_spec(args.policy)
        extra = dict(args.policy_arg)
        if set(kwargs) & set(extra):
            raise ValueError(
                f"{', '.join(sorted(set(kwargs) & set(extra)))} given in --policy and --policy-arg; give each once"
            )
        policy = registry.make(name, **kwargs, **extra)
    try:
        server = serve(policy, args.host, args.port, args.api_key, max_frame_bytes=args.max_frame_bytes)
    except OSError as e:  # the port is taken, the address is not this machine's, ...
        cli.fail(
            f"cannot listen on {args.host}:{args.port} ({e.strerror or e}); pick a free --port (0: any) "
            "or another --host"
        )
    with server:
        print(f"serving {args.policy} on {server.uri}", flush=True)
        try:
            server.wait()
        except KeyboardInterrupt:
            print("stopped", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
