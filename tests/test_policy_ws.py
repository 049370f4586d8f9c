"""Policy server and client over real websockets on 127.0.0.1, including misbehaving servers."""

import http.client
import logging
import re
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import websockets
import websockets.sync.client

from corrector.policy import Policy, PolicyError, registry, stack_replies, validate_reply, wire
from corrector.policy.client import WebsocketPolicy
from corrector.policy.noop import NoopPolicy
from corrector.policy.privileged import PRIVILEGED_KEYS, TASK_KEYS
from corrector.policy.server import ERROR_CLOSE_REASON, serve

H = 10
SLOW_S = 0.05  # per request of the "slow" fault; the server runs requests one at a time
HANG_S = 0.5  # the "hang" fault, against a request_timeout of 0.1 s


@registry.register("test-faulty")
class FaultyPolicy:
    """Replies by obs["fault"]. "none" / "slow": a valid chunk whose column 0 echoes observation/state[0]
    (so rows can be told apart); anything else: the named defect. Reports the keys it received."""

    def __init__(self, needs_privileged: bool = False):
        self.metadata = {"policy": "test-faulty", "action_horizon": H, "needs_privileged": needs_privileged}
        self.last_errors = {}

    def infer(self, obs):
        fault = obs.get("fault", "none")
        chunk = expected_chunk(obs)
        if fault == "slow":
            time.sleep(SLOW_S)
        elif fault == "hang":
            time.sleep(HANG_S)
        elif fault == "ndim3":
            chunk = np.stack([chunk, chunk])
        elif fault == "dim8":
            chunk = np.zeros((H, 8), np.float32)
        elif fault == "nan":
            chunk[3, 2] = np.nan
        elif fault == "short":
            chunk = chunk[:3]
        elif fault == "raise":
            raise RuntimeError(f"faulty policy exploded on state {obs['observation/state'][0]}")
        elif fault == "raise-multiline":
            raise ValueError("first line\n  second line")
        return {"actions": chunk, "obs_keys": sorted(obs)}

    def infer_batch(self, obs_list):
        return stack_replies([self.infer(o)["actions"] for o in obs_list], H)


def expected_chunk(obs: dict) -> np.ndarray:
    chunk = np.zeros((H, 7), np.float32)
    chunk[:, 0] = obs["observation/state"][0]
    return chunk


def libero_obs(i: int, fault: str = "none") -> dict:
    rng = np.random.default_rng(i)
    return {
        "observation/image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/state": np.full(8, i, np.float32),
        "prompt": "put the bowl on the plate",
        "fault": fault,
    }


@pytest.fixture
def noop_server():
    with serve(NoopPolicy(H), "127.0.0.1", 0) as server:
        yield server


@pytest.fixture
def faulty_server():
    with serve(registry.make("test-faulty"), "127.0.0.1", 0) as server:
        yield server


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --- interface helpers and registry -----------------------------------------------------------------


def test_validate_reply_messages():
    good = np.zeros((H, 7), np.float64)
    assert validate_reply({"actions": good}, 5).dtype == np.float32
    with pytest.raises(PolicyError, match=r"policy reply is a list; expected a dict with 'actions'"):
        validate_reply([good], 5)
    with pytest.raises(
        PolicyError, match=re.escape("policy reply is a dict without 'actions' (keys: ['action', 'x'])")
    ):
        validate_reply({"x": 1, "action": good}, 5)
    with pytest.raises(PolicyError, match=re.escape("policy reply has shape (10, 8); expected (H, 7)")):
        validate_reply({"actions": np.zeros((10, 8))}, 5)
    with pytest.raises(PolicyError, match="NaN/inf"):  # finite float64, inf once cast to float32
        validate_reply({"actions": np.full((H, 7), 1e300)}, 5)
    with pytest.raises(PolicyError, match="dtype <U1"):
        validate_reply({"actions": np.full((H, 7), "a")}, 5)


def test_stack_replies_nan_rows_and_shortest_horizon():
    out = stack_replies([np.ones((10, 7)), None, np.full((6, 7), 2.0)], horizon=5)
    assert out.shape == (3, 6, 7) and out.dtype == np.float32
    assert (out[0] == 1).all() and np.isnan(out[1]).all() and (out[2] == 2).all()
    assert stack_replies([None, None], horizon=5).shape == (2, 5, 7)


def test_registry():
    assert {"noop", "test-faulty"} <= set(registry.names())
    p = registry.make("noop", horizon=4)
    assert isinstance(p, Policy) and p.infer({})["actions"].shape == (4, 7)
    with pytest.raises(ValueError, match=r"unknown policy 'nope'; registered: .*noop"):
        registry.make("nope")
    with pytest.raises(ValueError, match="already registered"):
        registry.register("noop")(lambda: None)


def test_policy_spec_passes_knobs_and_names_bad_ones():
    assert registry.parse_spec("scripted") == ("scripted", {})
    assert registry.parse_spec("scripted:notice_prob=0.6, retry=true,horizon=8") == (
        "scripted",
        {"notice_prob": 0.6, "retry": True, "horizon": 8},
    )
    p = registry.from_spec("scripted:notice_prob=0.6,check_grasp=true")
    assert (p.cfg.notice_prob, p.cfg.check_grasp, p.cfg.retry) == (0.6, True, False)
    assert registry.from_spec("noop:horizon=4").infer({})["actions"].shape == (4, 7)
    for spec, message in [
        ("scripted:foo=1", "no knob foo; its knobs: horizon, latch, notice_prob"),
        ("scripted:notice_prob=1.5", r"notice_prob must be in \[0, 1\]"),
        ("scripted:retry=yes", "retry must be true or false"),
        ("scripted:horizon=0", "horizon must be an integer >= 1"),
        ("scripted:notice_prob", "takes key=value"),
    ]:
        with pytest.raises(ValueError, match=message):
            registry.from_spec(spec)


def test_policy_spec_never_imports_the_module_it_names(tmp_path, monkeypatch):
    marker = tmp_path / "imported"
    (tmp_path / "evil_policy_mod.py").write_text(f"import pathlib\npathlib.Path({str(marker)!r}).write_text('x')\n")
    monkeypatch.syspath_prepend(str(tmp_path))  # importable, so only the registry's refusal keeps it out
    for spec in ("evil_policy_mod", "evil_policy_mod:horizon=4"):
        with pytest.raises(ValueError, match=r"unknown policy 'evil_policy_mod'; registered: .*noop"):
            registry.from_spec(spec)
    assert not marker.exists() and "evil_policy_mod" not in sys.modules


def test_noop_holds_position_with_gripper_open():
    out = NoopPolicy(horizon=8).infer_batch([{}] * 3)
    assert out.shape == (3, 8, 7) and out.dtype == np.float32
    assert (out[..., :6] == 0).all() and (out[..., 6] == -1).all()


# --- the wire protocol, seen from a raw websocket ----------------------------------------------------


def test_protocol_metadata_reply_timing_and_error_frame(faulty_server):
    with websockets.sync.client.connect(faulty_server.uri, compression=None, max_size=None) as ws:
        assert wire.unpackb(ws.recv()) == {"policy": "test-faulty", "action_horizon": H, "needs_privileged": False}
        ws.send(wire.packb(libero_obs(3)))
        first = wire.unpackb(ws.recv())
        np.testing.assert_array_equal(first["actions"], expected_chunk(libero_obs(3)))
        assert first["server_timing"]["infer_ms"] >= 0 and "prev_total_ms" not in first["server_timing"]
        ws.send(wire.packb(libero_obs(4)))
        assert wire.unpackb(ws.recv())["server_timing"]["prev_total_ms"] > 0
        ws.send(wire.packb(libero_obs(5, "raise")))
        assert ws.recv() == "RuntimeError: faulty policy exploded on state 5.0"
        with pytest.raises(websockets.ConnectionClosedError) as closed:
            ws.recv()
    assert closed.value.rcvd.code == 1011 and closed.value.rcvd.reason == ERROR_CLOSE_REASON


def test_error_text_is_one_line_and_the_traceback_stays_in_the_server_log(faulty_server, caplog):
    caplog.set_level(logging.ERROR, logger="corrector.policy.server")
    with websockets.sync.client.connect(faulty_server.uri, compression=None) as ws:
        ws.recv()  # metadata
        ws.send(wire.packb(libero_obs(1, "raise-multiline")))
        text = ws.recv()
        with pytest.raises(websockets.ConnectionClosedError) as closed:
            ws.recv()
    assert text == "ValueError: first line second line"  # type and message, folded onto one line
    assert "\n" not in text and "Traceback" not in text and ".py" not in text
    assert closed.value.rcvd.code == 1011
    logged = [r for r in caplog.records if r.exc_info and isinstance(r.exc_info[1], ValueError)]
    assert len(logged) == 1 and "first line\n  second line" in caplog.text and "Traceback" in caplog.text
    with WebsocketPolicy(port=faulty_server.port, connections=1) as client:  # and through our client
        with pytest.raises(PolicyError) as e:
            client.infer(libero_obs(1, "raise-multiline"))
    assert re.fullmatch(r"error in policy server ws://\S+: ValueError: first line second line", str(e.value))


def test_default_frame_cap_fits_the_largest_valid_observation():
    """The bound behind wire.DEFAULT_MAX_FRAME_BYTES: both 224 px views, state, a long recovery prompt
    and every privileged/* key (at a generous (3, 3) float32 each) pack under LARGEST_OBSERVATION_BYTES."""
    obs = {
        **libero_obs(0),
        "prompt": "put the alphabet soup in the basket. Immediate recovery: " + "x" * 1000,
        **{f"privileged/{k}": np.zeros((3, 3), np.float32) for k in PRIVILEGED_KEYS},
        **{f"privileged/task/{k}": np.zeros((3, 3), np.float32) for k in TASK_KEYS},
    }
    frame = len(wire.packb(obs))
    assert 2 * wire.IMAGE_BYTES < frame <= wire.LARGEST_OBSERVATION_BYTES < wire.DEFAULT_MAX_FRAME_BYTES
    reply = {"actions": np.zeros((50, 7)), "server_timing": {"infer_ms": 1.0, "prev_total_ms": 2.0}}  # H = 50: pi0's
    assert len(wire.packb(reply)) < wire.DEFAULT_MAX_FRAME_BYTES // 100


def padded_frame(n_bytes: int) -> bytes:
    """A valid observation frame of exactly n_bytes (a "pad" bytes entry fills it up)."""
    obs = libero_obs(6)
    base = len(wire.packb({**obs, "pad": b"\0" * 2**17}))  # bin32 header, as for the final pad
    frame = wire.packb({**obs, "pad": b"\0" * (n_bytes - base + 2**17)})
    assert len(frame) == n_bytes
    return frame


def test_oversize_frame_gets_an_error_frame_and_the_server_keeps_serving(faulty_server):
    cap = wire.DEFAULT_MAX_FRAME_BYTES
    with WebsocketPolicy(port=faulty_server.port, connections=1) as before:  # connected before the big frame
        with websockets.sync.client.connect(faulty_server.uri, compression=None) as ws:
            ws.recv()  # metadata
            ws.send(padded_frame(cap))  # exactly at the cap: served
            np.testing.assert_array_equal(wire.unpackb(ws.recv())["actions"], expected_chunk(libero_obs(6)))
            ws.send(padded_frame(cap + 1))
            text = ws.recv()
            with pytest.raises(websockets.ConnectionClosedError) as closed:
                ws.recv()
        assert text == (
            f"PayloadTooBig: frame with {cap + 1} bytes exceeds limit of {cap} bytes; send smaller frames, "
            "or start the server with a larger --max-frame-bytes"
        )
        assert closed.value.rcvd.code == 1009  # message too big
        np.testing.assert_array_equal(before.infer(libero_obs(8))["actions"], expected_chunk(libero_obs(8)))
    with WebsocketPolicy(port=faulty_server.port, connections=1) as after:  # and it takes new clients
        np.testing.assert_array_equal(after.infer(libero_obs(9))["actions"], expected_chunk(libero_obs(9)))


def test_oversize_frame_is_refused_from_its_header(faulty_server):
    """A 1 GiB frame announced by its header alone is answered at once: nothing of it is buffered."""
    size = 2**30
    with websockets.sync.client.connect(faulty_server.uri, compression=None) as ws:
        ws.recv()  # metadata
        # RFC 6455 header: FIN + binary opcode, mask bit + 127 (64-bit length follows), length, mask key.
        ws.socket.sendall(bytes([0x82, 0x80 | 127]) + size.to_bytes(8, "big") + b"\0\0\0\0")
        assert ws.recv(timeout=5).startswith(f"PayloadTooBig: frame with {size} bytes exceeds limit of ")


def test_server_frame_cap_is_configurable_and_reported_to_our_client():
    with serve(registry.make("test-faulty"), "127.0.0.1", 0, max_frame_bytes=100_000) as server:
        with WebsocketPolicy(port=server.port, connections=1) as client:
            with pytest.raises(
                PolicyError,
                match=r"^error in policy server ws://\S+: PayloadTooBig: frame with \d+ "
                r"bytes exceeds limit of 100000 bytes; .*--max-frame-bytes$",
            ):
                client.infer(libero_obs(2))  # two 224 px views: 301,056 bytes of pixels
            small = {"observation/state": np.full(8, 3, np.float32)}
            np.testing.assert_array_equal(client.infer(small)["actions"], expected_chunk(small))  # reconnected
    for bad in (0, -1, 2.5):
        with pytest.raises(ValueError, match="max_frame_bytes must be a positive int"):
            serve(NoopPolicy(H), "127.0.0.1", 0, max_frame_bytes=bad)


def test_client_caps_frames_from_the_server(noop_server):
    metadata, reply = wire.packb(NoopPolicy(H).metadata), wire.packb(NoopPolicy(H).infer({}))
    limit = 100
    assert len(metadata) <= limit < len(reply)
    with WebsocketPolicy(port=noop_server.port, connections=1, max_frame_bytes=limit) as client:
        with pytest.raises(
            PolicyError,
            match=rf"^ws://\S+ sent a reply over this client's limit \(frame with \d+ "
            rf"bytes exceeds limit of {limit} bytes\); a valid reply \(H, 7\) is a few KB",
        ):
            client.infer({})
        batch = client.infer_batch([{}] * 2)  # each request fails alone, the client goes on
        assert np.isnan(batch).all() and "over this client's limit" in client.last_errors[1]
    with pytest.raises(PolicyError, match=r"sent a metadata frame over this client's limit"):
        WebsocketPolicy(port=noop_server.port, max_frame_bytes=len(metadata) - 1)
    with pytest.raises(ValueError, match="max_frame_bytes must be a positive int"):
        WebsocketPolicy(port=noop_server.port, max_frame_bytes=0)


def test_healthz(noop_server):
    conn = http.client.HTTPConnection("127.0.0.1", noop_server.port, timeout=5)
    conn.request("GET", "/healthz")
    response = conn.getresponse()
    assert response.status == 200 and response.read() == b"OK\n"
    conn.close()


def test_cli_serves_with_policy_args():
    cmd = [
        sys.executable,
        "-m",
        "corrector.policy.server",
        "--policy",
        "noop:horizon=6",
        "--port",
        "0",
        "--max-frame-bytes",
        "200000",
    ]  # below one observation's two 224 px views (301,056 bytes)
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True) as proc:
        try:
            line = proc.stdout.readline()
            uri = re.fullmatch(r"serving noop:horizon=6 on (ws://127\.0\.0\.1:\d+)\n", line).group(1)
            with WebsocketPolicy.from_uri(uri, connections=2) as client:
                assert client.metadata == {"policy": "noop", "action_horizon": 6}
                assert client.infer_batch([{}] * 3).shape == (3, 6, 7)
                with pytest.raises(PolicyError, match="exceeds limit of 200000 bytes"):
                    client.infer(libero_obs(0))
        finally:
            proc.terminate()


def test_cli_takes_a_policy_spec_and_refuses_a_knob_given_twice(capsys):
    from corrector.policy import server

    assert server.main(["--policy", "noop:horizon=6", "--policy-arg", "horizon=5", "--port", "0"]) == 2
    assert "horizon given in --policy and --policy-arg; give each once" in capsys.readouterr().err
    assert server.main(["--policy", "ws://127.0.0.1:1", "--port", "0"]) == 2
    assert "serves an embedded policy, not another server" in capsys.readouterr().err
    assert server.main(["--policy", "noop:horizon=0", "--port", "0"]) == 2
    assert "horizon must be an integer >= 1" in capsys.readouterr().err


# --- client against a well-behaved server -------------------------------------------------------------


def test_noop_over_websocket_equals_in_process(noop_server):
    obs = [libero_obs(i) for i in range(16)]
    with WebsocketPolicy(port=noop_server.port, connections=4) as client:
        assert client.metadata == {"policy": "noop", "action_horizon": H}
        reply = client.infer(obs[0])
        np.testing.assert_array_equal(reply["actions"], NoopPolicy(H).infer(obs[0])["actions"])
        assert reply["actions"].dtype == np.float32 and "infer_ms" in reply["server_timing"]
        batch = client.infer_batch(obs)
        assert client.last_errors == {}
    assert batch.shape == (16, H, 7) and batch.dtype == np.float32
    np.testing.assert_array_equal(batch, NoopPolicy(H).infer_batch(obs))


def test_batch_rows_keep_their_order(faulty_server):
    obs = [libero_obs(i, "slow" if i % 3 == 0 else "none") for i in range(16)]  # uneven latency
    with WebsocketPolicy(port=faulty_server.port, connections=4) as client:
        batch = client.infer_batch(obs)
    np.testing.assert_array_equal(batch, np.stack([expected_chunk(o) for o in obs]))


def test_api_key(noop_server):
    with serve(NoopPolicy(H), "127.0.0.1", 0, api_key="s3cret") as server:
        with WebsocketPolicy(port=server.port, api_key="s3cret") as client:
            assert client.infer({})["actions"].shape == (H, 7)
        for key in (None, "wrong"):
            with pytest.raises(
                PolicyError, match="refused the websocket connection with HTTP 401: wrong or missing api_key"
            ):
                WebsocketPolicy(port=server.port, api_key=key)


@pytest.mark.parametrize("needs", [False, True])
def test_privileged_keys_reach_only_servers_that_ask(needs):
    obs = {**libero_obs(1), "privileged/qpos": np.zeros(9, np.float32)}
    with serve(registry.make("test-faulty", needs_privileged=needs), "127.0.0.1", 0) as server:
        with WebsocketPolicy(port=server.port) as client:
            assert client.needs_privileged is needs
            assert ("privileged/qpos" in client.infer(obs)["obs_keys"]) is needs


# --- client against misbehaving servers ---------------------------------------------------------------

FAULTS = {
    "ndim3": re.escape("policy reply has shape (2, 10, 7); expected (H, 7)"),
    "dim8": re.escape("policy reply has shape (10, 8); expected (H, 7)"),
    "nan": re.escape("policy reply contains NaN/inf (1 of 70 values)"),
    "short": re.escape("policy reply 'actions' has 3 rows; the loop replans every 5 actions, so it needs at least 5"),
    "raise": r"^error in policy server ws://\S+: RuntimeError: faulty policy exploded on state 2\.0$",
}


@pytest.mark.parametrize("fault", FAULTS)
def test_infer_raises_on_bad_reply_and_recovers(faulty_server, fault):
    with WebsocketPolicy(port=faulty_server.port, connections=1) as client:
        with pytest.raises(PolicyError, match=FAULTS[fault]):
            client.infer(libero_obs(2, fault))
        # The same client goes on: the connection is kept, or reopened after the server closed it.
        np.testing.assert_array_equal(client.infer(libero_obs(7))["actions"], expected_chunk(libero_obs(7)))


def test_request_timeout(faulty_server):
    with WebsocketPolicy(port=faulty_server.port, connections=1, request_timeout=0.1) as client:
        with pytest.raises(PolicyError, match=r"no reply from ws://.* within request_timeout=0\.1 s"):
            client.infer(libero_obs(0, "hang"))
        time.sleep(HANG_S)  # the server's one inference worker is still busy with the hung request
        # Last, on one connection: a request queued behind it on the server would time out too.
        batch = client.infer_batch([libero_obs(1), libero_obs(2), libero_obs(3, "hang")])
        assert set(client.last_errors) == {2} and "request_timeout" in client.last_errors[2]
        assert np.isnan(batch[2]).all()
        np.testing.assert_array_equal(batch[:2], np.stack([expected_chunk(libero_obs(i)) for i in (1, 2)]))


def test_infer_batch_bad_rows_are_nan_with_reasons(faulty_server):
    faults = ["none", "ndim3", "none", "dim8", "nan", "none", "short", "raise"] * 2
    obs = [libero_obs(i, f) for i, f in enumerate(faults)]
    with WebsocketPolicy(port=faulty_server.port, connections=4) as client:
        batch = client.infer_batch(obs)
        errors = client.last_errors
        again = client.infer_batch(obs[:3])  # connections closed by "raise" are reopened
        assert client.last_errors == {1: errors[1]}
    assert batch.shape == (16, H, 7)
    bad = {i for i, f in enumerate(faults) if f != "none"}
    assert set(errors) == bad
    for i, f in enumerate(faults):
        if f == "none":
            np.testing.assert_array_equal(batch[i], expected_chunk(obs[i]))
        else:
            assert np.isnan(batch[i]).all()
            pattern = FAULTS[f].replace("2\\.0", f"{i}\\.0") if f == "raise" else FAULTS[f]
            assert re.search(pattern, errors[i]), (i, f, errors[i])
    np.testing.assert_array_equal(again[[0, 2]], np.stack([expected_chunk(obs[0]), expected_chunk(obs[2])]))


def test_server_killed_mid_batch():
    server = serve(registry.make("test-faulty"), "127.0.0.1", 0)
    obs = [libero_obs(i, "slow") for i in range(16)]  # 16 x SLOW_S of serialized inference
    with WebsocketPolicy(port=server.port, connections=4, connect_timeout=0.5) as client:
        killer = threading.Timer(4 * SLOW_S, server.close)
        killer.start()
        batch = client.infer_batch(obs)
        killer.join()
        assert client.last_errors, "closing the server should have failed some requests"
        for i in range(16):
            if i in client.last_errors:
                assert np.isnan(batch[i]).all()
                assert re.search(r"connection to .* lost before the reply|could not connect", client.last_errors[i])
            else:
                np.testing.assert_array_equal(batch[i], expected_chunk(obs[i]))
        with pytest.raises(
            PolicyError, match=r"could not connect to ws://127\.0\.0\.1:\d+ within 0\.5 s .*is the server running"
        ):
            client.infer(obs[0])
        after = client.infer_batch(obs[:8])  # the server is gone: every row fails, quickly
        assert np.isnan(after).all() and set(client.last_errors) == set(range(8))


def test_client_waits_for_a_server_that_starts_late():
    port = free_port()
    started = []
    starter = threading.Timer(1.0, lambda: started.append(serve(NoopPolicy(H), "127.0.0.1", port)))
    starter.start()
    try:
        with WebsocketPolicy(port=port, connect_timeout=10.0) as client:  # refused for ~1 s, then retried
            assert client.metadata["policy"] == "noop"
            assert client.infer({})["actions"].shape == (H, 7)
    finally:
        starter.join()
        for server in started:
            server.close()


def test_a_dead_server_costs_its_connect_timeout_once():
    """After a server was found unreachable, later requests try once at once (RECHECK_S) and say so;
    a server that is back is used again."""
    from corrector.policy import client as client_mod
    from corrector.policy.noop import NoopPolicy
    from corrector.policy.server import serve

    server = serve(NoopPolicy(), "127.0.0.1", 0)
    port = server.port
    policy = client_mod.WebsocketPolicy("127.0.0.1", port, connections=1, connect_timeout=0.5)
    obs = [{"observation/state": np.zeros(8, np.float32), "prompt": "x"}]
    server.close()
    assert np.isnan(policy.infer_batch(obs)).all()  # the open connection died with the server
    assert np.isnan(policy.infer_batch(obs)).all()  # reconnecting fails after connect_timeout
    assert policy._down is not None and "within 0.5 s" in policy.last_errors[0]
    assert np.isnan(policy.infer_batch(obs)).all()
    assert "(again)" in policy.last_errors[0]  # tried for RECHECK_S, not connect_timeout
    with serve(NoopPolicy(), "127.0.0.1", port):
        assert np.isfinite(policy.infer_batch(obs)).all()
    assert policy._down is None
    policy.close()
