"""deploy/serve.py and deploy/client.py on a real loopback socket: replies equal Policy's chunks for the same seeds, batched
or not; malformed and wrongly shaped requests, messages of more frames than the protocol's, observations that are not
finite or beyond --max-state-z training standard deviations, and batches over the request limit (megabytes of them too)
get error replies naming the field (or the limit) and the server goes on; a frame over the socket's bound is not read,
and the client refuses to send one, naming the bound; requests that wait together are answered by calls of at most --max-batch observations; a client that vanishes costs
nothing; AsyncChunks asks ahead and switches chunks at the right entries. Every wait is bounded, as a failure guard
only: no assertion counts on how fast the server or the threads run, or in which order requests arrive."""
import contextlib
import json
import selectors
import signal
import subprocess
import sys
import threading

import numpy as np
import pytest
import torch

zmq = pytest.importorskip("zmq")

from deploy import serve  # noqa: E402
from conftest import ROOT, TINY, run  # noqa: E402
from policy import Policy  # noqa: E402
from deploy.client import AsyncChunks, PolicyClient, ServerError, pack  # noqa: E402
from deploy.wire import FRAME_BYTES  # noqa: E402

TIMEOUT = 10.0  # seconds any one reply may take


@pytest.fixture(scope="module")
def lasa_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("serve") / "run"
    run("train.py", "--task", "lasa", "--data", "CShape", *TINY, "--epochs", "1", "--max-steps", "2", "--out", str(folder))
    return folder


@contextlib.contextmanager
def serving(instance):
    """`instance` (a serve.Server) serving in a thread of this process until the block ends."""
    thread = threading.Thread(target=instance.serve, daemon=True)
    thread.start()
    try:
        yield instance
    finally:
        instance.stop()
        thread.join(TIMEOUT)
    assert not thread.is_alive()


@pytest.fixture
def server(lasa_run):
    """A server of the tiny LASA policy in a thread of this process, on a free loopback port."""
    backend, info = serve.backend_of(serve.Args(ckpt=str(lasa_run)))
    with serving(serve.Server(backend, info, port=0, max_batch=8)) as instance:
        yield instance


def observation(batch=1, seed=0):
    return np.random.default_rng(seed).normal(size=(batch, 2, 3)).astype(np.float32) * 0.1 + [0, 0, 1]


def raw_request(address, frames):
    """Send raw frames from a fresh DEALER and return the decoded reply header."""
    socket = zmq.Context.instance().socket(zmq.DEALER)
    socket.setsockopt(zmq.LINGER, 0)
    socket.connect(address)
    try:
        socket.send_multipart(frames)
        assert socket.poll(int(1000 * TIMEOUT)), "no reply"
        return json.loads(socket.recv_multipart()[0])
    finally:
        socket.close(0)


def test_defaults_listen_on_loopback_only():
    assert serve.Args().host == "127.0.0.1"


def test_replies_equal_the_policy_for_the_same_seed_batched_or_not(server, lasa_run):
    policy = Policy.from_pretrained(lasa_run)
    clients = [PolicyClient(server.address, TIMEOUT) for _ in range(4)]
    try:
        assert clients[0].info()["horizons"]["prediction"] == 16
        for i, client in enumerate(clients):  # four requests in flight at once: batched as they happen to arrive
            client.send(observation(i + 1, seed=i), seed=10 + i)
        for i, client in enumerate(clients):
            expected = policy(observation(i + 1, seed=i), 1, torch.Generator().manual_seed(10 + i))
            chunk = client.receive()
            assert chunk.shape == (i + 1, 16, 3)
            assert np.abs(chunk - expected).max() < 1e-5  # float32 sums in another order in a batch of up to 8
            assert np.abs(np.linalg.norm(chunk, axis=-1) - 1).max() < 1e-6
        two = clients[0](observation(), nfe=2, seed=3)
        assert np.abs(two - policy(observation(), 2, torch.Generator().manual_seed(3))).max() < 1e-6
    finally:
        for client in clients:
            client.close()


@pytest.mark.parametrize("frames, named", [
    ([b"not json"], "JSON header"),
    ([b'{"id": 1}'], "'obs'"),
    (pack({"id": 1, "obs": {"state": {"shape": [1, 5], "dtype": "float32"}}}, [np.zeros((1, 5), np.float32)]),
     "obs['state'] must be (B, 2, 3)"),
    (pack({"id": 1, "obs": {"state": {"shape": [1, 2, 3], "dtype": "uint8"}}}, [np.zeros((1, 2, 3), np.uint8)]),
     "obs['state'] must be"),
    ([b'{"id": 1, "obs": {"state": {"shape": [1, 2, 3], "dtype": "float32"}}}', b"short"], "24 bytes, got 5"),
    ([b'{"id": 1, "obs": {"state": {"shape": [1, 2, 3], "dtype": "float32"}}}'], "names 1 arrays, the message carries 0"),
    (pack({"id": 1, "obs": {"state": {"shape": [1, 2, 3], "dtype": "float32"},
                            "front": {"shape": [1], "dtype": "uint8"}}}, [np.zeros((1, 2, 3), np.float32),
                                                                           np.zeros(1, np.uint8)]), "unknown ['front']"),
    (pack({"id": 1, "seed": -4, "obs": {"state": {"shape": [1, 2, 3], "dtype": "float32"}}},
          [np.zeros((1, 2, 3), np.float32)]), "'seed'"),
    # more frames than the protocol has: the header and one per array (state here), the header alone for info
    (pack({"id": 1, "obs": {"state": {"shape": [1, 2, 3], "dtype": "float32"}}}, [np.zeros((1, 2, 3), np.float32)])
     + [b""] * (10 ** 5 - 2), "the header names 1 arrays, the message carries 99999"),
    ([b'{"id": 1, "info": true}', b""], "holds 2 frames; an info request is its header alone"),
    ([b'{"id": 1, "info": true}'.ljust(serve.HEADER_BYTES + 1)], "header frame is 65537 bytes, over the 65536"),
], ids=["not-json", "no-obs", "shape", "dtype", "short", "no-array", "unknown", "seed", "1e5-frames", "info-frames",
        "long-header"])
def test_a_bad_request_gets_an_error_naming_it_and_the_server_goes_on(server, frames, named):
    header = raw_request(server.address, frames)
    assert named in header["error"]
    client = PolicyClient(server.address, TIMEOUT)
    try:
        assert client(observation()).shape == (1, 16, 3)
    finally:
        client.close()


def test_a_vanished_client_costs_nothing(server):
    for _ in range(5):  # ask and leave before the reply
        gone = PolicyClient(server.address, TIMEOUT)
        gone.send(observation(4))
        gone.close()
    client = PolicyClient(server.address, TIMEOUT)
    try:
        for _ in range(3):
            assert client(observation()).shape == (1, 16, 3)
        with pytest.raises(ServerError, match="obs"):
            client.send(np.zeros((1, 3, 3)))
            client.receive()
    finally:
        client.close()


def state_request(state, rid=1):
    """The frames of a request for the state stack `state`, in its own dtype (PolicyClient sends float32)."""
    return pack({"id": rid, "obs": {"state": {"shape": list(state.shape), "dtype": str(state.dtype)}}}, [state])


@pytest.mark.parametrize("value, dtype", [(np.nan, np.float32), (np.inf, np.float32), (-np.inf, np.float64),
                                          (1e300, np.float64)])  # 1e300: finite in float64, inf in the policy's float32
def test_an_observation_that_is_not_finite_gets_an_error_naming_the_field_and_the_server_goes_on(server, value, dtype):
    state = observation(3).astype(dtype)
    state[1, 0, 2] = value
    header = raw_request(server.address, state_request(state))
    assert "obs['state']" in header["error"] and "not finite" in header["error"] and "(1, 0, 2)" in header["error"]
    assert "chunk" not in header
    client = PolicyClient(server.address, TIMEOUT)
    try:
        assert client(observation()).shape == (1, 16, 3)
    finally:
        client.close()


@pytest.mark.parametrize("value", [1e30, -1e30, 1e6])
def test_an_absurd_finite_state_gets_an_error_naming_the_field_and_the_server_goes_on(server, value):
    """Beyond --max-state-z = 1e3 training standard deviations of its coordinate: what the network would see is
    far beyond anything it was trained on (1e30 got a finite chunk)."""
    mean, std = server.statistics
    state = observation(3)
    state[2, 1, 0] = value
    header = raw_request(server.address, state_request(state))
    assert "chunk" not in header
    assert f"obs['state'] holds 1 value(s) more than --max-state-z = 1000 training standard deviations" in header["error"]
    assert f"the first {np.float32(value):g} at (2, 1, 0) (coordinate 0: mean {mean[0]:.4g}, std {std[0]:.4g})" \
        in header["error"]
    state[2, 1, 0] = mean[0] + 999 * std[0]  # within the bound: answered
    client = PolicyClient(server.address, TIMEOUT)
    try:
        assert client(state).shape == (3, 16, 3)
        assert client.info()["limits"]["max_state_z"] == 1000
    finally:
        client.close()


def test_max_state_z_0_lifts_the_bound(lasa_run):
    backend, info = serve.backend_of(serve.Args(ckpt=str(lasa_run)))
    with serving(serve.Server(backend, info, port=0, max_state_z=0)) as instance:
        client = PolicyClient(instance.address, TIMEOUT)
        try:
            state = observation()
            state[0, 0, 0] = 1e30
            assert client(state).shape == (1, 16, 3)  # the policy answers it, a finite chunk on its manifold
            assert client.info()["limits"]["max_state_z"] is None
        finally:
            client.close()


def test_max_abs_state_refuses_a_state_beyond_it_as_a_sensor_fault(lasa_run):
    backend, info = serve.backend_of(serve.Args(ckpt=str(lasa_run)))
    with serving(serve.Server(backend, info, port=0, max_abs_state=10.0)) as instance:
        client = PolicyClient(instance.address, TIMEOUT)
        try:
            state = observation(2)
            state[0, 1, 0] = -11.0  # some 20 training standard deviations: within --max-state-z, beyond this bound
            with pytest.raises(ServerError, match=r"obs\['state'\] holds 1 value\(s\) beyond --max-abs-state = 10"):
                client(state)
            state[0, 1, 0] = -9.0  # within the bound: answered
            assert client(state).shape == (2, 16, 3)
        finally:
            client.close()


def test_a_batch_over_the_request_limit_gets_an_error_at_once_and_the_next_client_is_answered(server):
    assert server.max_request_batch == serve.Args().max_request_batch == 256
    big, small = PolicyClient(server.address, TIMEOUT), PolicyClient(server.address, TIMEOUT)
    try:
        big.send(observation(257))
        small.send(observation(), seed=1)  # right behind it
        with pytest.raises(ServerError, match=r"obs\['state'\] declares a batch of 257 .*--max-request-batch = 256"):
            big.receive()
        assert small.receive().shape == (1, 16, 3)
        assert big(observation(2)).shape == (2, 16, 3)  # the big client too goes on
    finally:
        big.close()
        small.close()
    # from the header alone: 200,000 observations declared without their bytes are refused for the batch, not the bytes
    header = raw_request(server.address, [json.dumps(
        {"id": 7, "obs": {"state": {"shape": [200000, 2, 3], "dtype": "float32"}}}).encode(), b""])
    assert header["id"] == 7 and "declares a batch of 200000" in header["error"] and "bytes" not in header["error"]


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_a_batch_over_the_request_limit_of_megabytes_gets_an_error_and_the_server_goes_on(server, dtype):
    """200,000 LASA state stacks, 4.8 MB in float32 and 9.6 MB in float64, with their bytes: under the socket's
    frame bound, so that the server reads the request and refuses it by its limit (it got no reply in 10 s)."""
    state = np.zeros((200000, 2, 3), dtype)
    assert state.nbytes < server.max_frame_bytes == FRAME_BYTES
    header = raw_request(server.address, state_request(state, rid=8))
    assert header["id"] == 8 and "obs['state'] declares a batch of 200000" in header["error"] \
        and "--max-request-batch = 256" in header["error"]
    client = PolicyClient(server.address, TIMEOUT)
    try:
        with pytest.raises(ServerError, match=r"declares a batch of 200000 .*--max-request-batch = 256"):
            client(state)
        assert client(observation()).shape == (1, 16, 3)
    finally:
        client.close()


class Sent:
    """A client's socket, keeping the size of the largest frame of every message sent."""

    def __init__(self, socket):
        self.socket, self.largest = socket, []

    def send_multipart(self, frames):
        self.largest.append(max(len(f) for f in frames))
        self.socket.send_multipart(frames)

    def __getattr__(self, name):
        return getattr(self.socket, name)


def test_the_client_refuses_a_frame_over_the_server_bound_before_sending_it(server):
    """A frame over the bound would not be read (its sender is dropped, unanswered): the client names the bound
    instead, learning the server's from info() first, and sends nothing of it."""
    client = PolicyClient(server.address, TIMEOUT)
    client.socket = Sent(client.socket)
    try:
        rows = FRAME_BYTES // (2 * 3 * 4)
        state = np.zeros((rows + 1, 2, 3), np.float32)  # one observation over the bound
        with pytest.raises(ValueError, match=rf"obs\['state'\] is {state.nbytes} bytes, over the server's frame bound "
                                             rf"max_frame_bytes = {FRAME_BYTES}, .* send at most {rows} observations"):
            client.send(state)
        assert client.limits["max_frame_bytes"] == FRAME_BYTES
        assert client.socket.largest == [len(b'{"id": 0, "info": true}')]  # the info request alone
        assert client(observation()).shape == (1, 16, 3)
    finally:
        client.close()


def test_a_frame_over_the_socket_bound_is_not_read_and_the_server_goes_on(server):
    """The bound is FRAME_BYTES (16 MiB), far above what the largest allowed request needs (256 float64 state stacks
    of 2 x 3): a frame of the bound is read (here a header, refused by its own limit), one byte more is not."""
    from zmq.utils.monitor import recv_monitor_message
    client = PolicyClient(server.address, TIMEOUT)
    try:
        limits = client.info()["limits"]
        bound = FRAME_BYTES
        assert limits["max_frame_bytes"] == server.max_frame_bytes == bound > 256 * 2 * 3 * 8
        assert limits["max_request_batch"] == 256 and limits["max_batch"] == 8
        largest = raw_request(server.address, state_request(observation(256).astype(np.float64)))
        assert largest["chunk"]["shape"] == [256, 16, 3]  # the largest allowed request fits
    finally:
        client.close()

    def info_request(size):  # an info request padded with spaces (still JSON) to `size` bytes
        return [b'{"id": 3, "info": true}'.ljust(size)]

    assert "header frame is 16777216 bytes" in raw_request(server.address, info_request(bound))["error"]  # read
    socket = zmq.Context.instance().socket(zmq.DEALER)
    socket.setsockopt(zmq.LINGER, 0)
    monitor = socket.get_monitor_socket(zmq.EVENT_DISCONNECTED)
    try:
        socket.connect(server.address)
        socket.send_multipart(info_request(bound + 1))
        # one byte more is not read: ZeroMQ drops the connection, and no reply comes
        assert monitor.poll(int(1000 * TIMEOUT)), "the server read a frame over its bound"
        assert recv_monitor_message(monitor)["event"] == zmq.EVENT_DISCONNECTED
        assert not socket.poll(0)
    finally:
        socket.disable_monitor()
        monitor.close(0)
        socket.close(0)
    client = PolicyClient(server.address, TIMEOUT)
    try:
        assert client(observation()).shape == (1, 16, 3)
    finally:
        client.close()


class Recording(serve.TorchBackend):
    """The PyTorch backend, recording how many observations each policy call takes."""

    def __init__(self, backend):
        super().__init__(backend.policy, backend.nfe)
        self.calls = []

    def run(self, obs, a0, nfe):
        self.calls.append(len(a0))
        return super().run(obs, a0, nfe)


def test_requests_waiting_together_are_answered_by_calls_of_at_most_max_batch_observations(lasa_run):
    backend, info = serve.backend_of(serve.Args(ckpt=str(lasa_run)))
    recording = Recording(backend)
    instance = serve.Server(recording, info, port=0, max_batch=8, max_request_batch=32)
    sizes = [20, 3, 3, 3, 3, 3]
    clients = [PolicyClient(instance.address, TIMEOUT) for _ in sizes]
    try:
        for client, n in zip(clients, sizes):  # sent before the server reads any, so that (some) wait together
            client.send(observation(n, seed=n))
        with serving(instance):
            for client, n in zip(clients, sizes):
                assert client.receive().shape == (n, 16, 3)
    finally:
        for client in clients:
            client.close()
    # however they arrived and were grouped: each call holds at most 8 observations, or the request of 20 alone,
    # and every observation is run once
    assert all(n <= 8 or n == 20 for n in recording.calls), recording.calls
    assert sum(recording.calls) == sum(sizes)


def test_limits_must_be_positive():
    with pytest.raises(ValueError, match="--max-request-batch"):
        serve.main(["--ckpt", "unused", "--max-request-batch", "0"])
    with pytest.raises(ValueError, match="--max-abs-state"):
        serve.main(["--ckpt", "unused", "--max-abs-state", "-1"])
    with pytest.raises(ValueError, match="--max-state-z"):
        serve.main(["--ckpt", "unused", "--max-state-z", "-1"])


class Counting:
    """A client stand-in: chunk k holds the value k + the observation's value in every entry of step i + 100 k."""

    def __init__(self):
        self.sent, self.calls, self.arrived = [], 0, True

    def chunk(self, obs):
        k = self.calls
        self.calls += 1
        return (100 * k + np.arange(16))[None, :, None] + 0 * obs[:, :1, :1]

    def __call__(self, obs):
        return self.chunk(obs)

    def send(self, obs):
        self.sent.append(self.chunk(obs))

    def ready(self):
        return self.arrived

    def receive(self):
        return self.sent.pop(0)


def test_async_chunks_ask_lead_steps_ahead_and_start_the_next_chunk_at_entry_lead():
    client = Counting()
    loop = AsyncChunks(client, action_horizon=8, lead=3)
    actions = [float(loop.act(np.zeros((1, 2, 3)))[0]) for _ in range(24)]
    # chunk 0 from step 0 for steps 0..7; chunk 1 asked at step 5, used from its entry 3 at step 8; and so on
    assert actions[:8] == list(range(8))
    assert actions[8:16] == [100 + i for i in range(3, 11)]
    assert actions[16:24] == [200 + i for i in range(3, 11)]
    assert loop.switches == 2 and loop.waits == 0
    with pytest.raises(ValueError, match="lead"):
        AsyncChunks(client, 8, lead=9)


def test_async_chunks_on_a_real_server_switch_chunks_every_ta_steps(server):
    client = PolicyClient(server.address, TIMEOUT)
    try:
        loop = AsyncChunks(client, action_horizon=8, lead=2)
        actions = np.stack([loop.act(observation()) for _ in range(20)])
        assert actions.shape == (20, 3) and loop.switches == 2
        assert np.abs(np.linalg.norm(actions, axis=-1) - 1).max() < 1e-6
    finally:
        client.close()


def test_serve_command_answers_then_stops_on_sigterm(lasa_run):
    process = subprocess.Popen([sys.executable, "-m", "deploy.serve", "--ckpt", str(lasa_run), "--port", "0", "--threads", "1"],
                               cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        selector = selectors.DefaultSelector()
        selector.register(process.stdout, selectors.EVENT_READ)
        assert selector.select(timeout=60), "deploy/serve.py printed nothing"
        line = process.stdout.readline()
        assert "127.0.0.1" in line, line
        client = PolicyClient(line.split(" at ")[-1].strip(), TIMEOUT)
        try:
            chunk = client(observation(), seed=5)
            expected = Policy.from_pretrained(lasa_run)(observation(), 1, torch.Generator().manual_seed(5))
            assert np.abs(chunk - expected).max() < 1e-6
        finally:
            client.close()
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=TIMEOUT) == 0
        assert "stopped after 1 chunks" in process.stderr.read()
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(TIMEOUT)
