"""The policy server's client, asynchronous chunks for a control loop, and a loopback benchmark:
python -m deploy.client --address tcp://127.0.0.1:5555 --clients 1 4 --requests 200.

It speaks the server's wire format (deploy/wire.py: a JSON header frame, then the arrays' raw bytes), and sends
no frame over the server's bound (wire.FRAME_BYTES, or the server's own once info() has told it), which the
server would not read and so never answer: such a request raises ValueError naming the bound instead.

AsyncChunks runs a control loop one action per step: it asks for the next chunk `lead` steps before the
current one runs out, with the observation of that step, and while it waits the current chunk goes on, so
the arm does not wait on the network or the policy; the new chunk starts at its entry `lead`, the step it
was asked for plus the steps that passed.

Exports: ServerError, draw_seed, PolicyClient, AsyncChunks, Args, main.
"""
import dataclasses
import itertools
import statistics
import threading
import time

import numpy as np

import cli
from deploy.wire import FRAME_BYTES, pack, unpack


class ServerError(RuntimeError):
    """The server's error reply to a request."""


def draw_seed(generator):
    """A seed in [0, 2^31) from a numpy or a torch generator (which then moves on, as a policy's draw moves it)."""
    if hasattr(generator, "integers"):
        return int(generator.integers(2 ** 31))
    import torch

    return int(torch.randint(2 ** 31, (), generator=generator))


class PolicyClient:
    """Requests to a policy server over one DEALER socket: send/receive for asynchronous use, or call it as Policy."""

    def __init__(self, address="tcp://127.0.0.1:5555", timeout=5.0):
        import zmq

        self.zmq, self.address, self.timeout = zmq, address, timeout
        self.context = zmq.Context.instance()
        self.socket = self.context.socket(zmq.DEALER)
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.connect(address)
        self.ids = itertools.count()
        self.waiting = None  # the id of the request whose reply is awaited
        self.limits = None  # the server's, once info() has asked

    def send(self, obs, seed=None, nfe=None):
        """Ask for the chunk of obs ((B, To, obs_dim) array, or {"state": ..., camera: ...}) at `nfe` (None: the
        server's); returns the request id. ValueError, before anything is sent, for an array over the server's
        frame bound: a server whose largest allowed request needs more than FRAME_BYTES says so in info(), asked
        then."""
        arrays = obs if isinstance(obs, dict) else {"state": obs}
        arrays = {k: np.asarray(v, np.uint8 if k != "state" else np.float32) for k, v in arrays.items()}
        if self.limits is None and max(a.nbytes for a in arrays.values()) > FRAME_BYTES:
            self.info()
        bound = self.limits["max_frame_bytes"] if self.limits else FRAME_BYTES
        for name, a in arrays.items():
            if a.nbytes > bound:
                rows = bound // (a.nbytes // len(a)) if a.ndim and len(a) else 0
                raise ValueError(f"obs[{name!r}] is {a.nbytes} bytes, over the server's frame bound max_frame_bytes = "
                                 f"{bound}, which it would not read nor answer: send at most {rows} observations "
                                 f"per request")
        header = {"id": next(self.ids), "obs": {k: {"shape": list(v.shape), "dtype": str(v.dtype)}
                                                for k, v in arrays.items()}}
        if seed is not None:
            header["seed"] = int(seed)
        if nfe is not None:
            header["nfe"] = int(nfe)
        self.socket.send_multipart(pack(header, arrays.values()))
        self.waiting = header["id"]
        return header["id"]

    def ready(self):
        """Whether the awaited reply has arrived (without waiting)."""
        return bool(self.socket.poll(0))

    def receive(self, timeout=None):
        """The reply to the last request: the chunk (B, Tp, D) float64, or the info dict; ServerError for an error
        reply, TimeoutError after `timeout` seconds (default: the client's). Replies to earlier requests are dropped."""
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not self.socket.poll(int(1000 * left)):
                # a frame over the server's bound is not read: ZeroMQ drops its sender, who hears nothing
                waited = self.timeout if timeout is None else timeout
                raise TimeoutError(f"no reply from {self.address} within {waited} s (a request with a frame over the "
                                   f"server's info()['limits']['max_frame_bytes'] gets none)")
            header, arrays = unpack(self.socket.recv_multipart())
            if header.get("id") != self.waiting:
                continue  # a late reply to a request given up on
            self.waiting = None
            if "error" in header:
                raise ServerError(header["error"])
            return header["info"] if "info" in header else arrays["chunk"]

    def info(self):
        """The served policy's description: method, nfe, manifold, horizons, obs_dim, cameras, task."""
        self.waiting = next(self.ids)
        self.socket.send_multipart(pack({"id": self.waiting, "info": True}))
        info = self.receive()
        self.limits = info.get("limits")
        return info

    def __call__(self, obs, nfe=None, generator=None, seed=None):
        """As Policy(obs, nfe, generator): send and wait; a generator (numpy or torch) draws each request's seed."""
        if seed is None and generator is not None:
            seed = draw_seed(generator)
        self.send(obs, seed, nfe)
        return self.receive()

    def close(self):
        self.socket.close(0)


class AsyncChunks:
    """One action per control step from chunks asked for `lead` steps before the current chunk runs out.

    act(obs) -> action (D,) with obs the current observation stack (batch 1). `execute(chunk) -> chunk` (for
    example a blending.ChunkExecutor's blend) may post-process each chunk; waits counts the switches at which
    the next chunk had not arrived yet (the loop then waits for it)."""

    def __init__(self, client, action_horizon, lead=1):
        if not 1 <= lead <= action_horizon:
            raise ValueError(f"lead must be between 1 and Ta = {action_horizon}, got {lead}")
        self.client, self.Ta, self.lead = client, action_horizon, lead
        self.chunk, self.index, self.start, self.pending, self.waits, self.switches = None, 0, 0, False, 0, 0

    def act(self, obs):
        if self.chunk is None:
            self.chunk, self.index, self.start = self.client(obs)[0], 0, 0
        executed = self.index - self.start  # steps of the current chunk done
        if executed == self.Ta - self.lead and not self.pending:
            self.client.send(obs)
            self.pending = True
        if executed == self.Ta:
            self.switches += 1
            self.waits += not self.client.ready()
            self.chunk, self.index, self.start, self.pending = self.client.receive()[0], self.lead, self.lead, False
        action = self.chunk[self.index]
        self.index += 1
        return action


@dataclasses.dataclass
class Args:
    address: str = "tcp://127.0.0.1:5555"
    """the policy server (python -m deploy.serve --ckpt ... --port N)"""
    clients: tuple[int, ...] = (1, 4)
    """numbers of concurrent clients to measure"""
    requests: int = 200
    """requests per client (bounded loop)"""
    timeout: float = 10.0
    """seconds to wait for one reply"""
    hz: float = 10.0
    """then a control loop at this rate through AsyncChunks (0: none), counting the chunks the arm waited for"""
    steps: int = 80
    """steps of that control loop"""
    lead: int = 2
    """steps ahead that loop asks for the next chunk"""


def request_loop(address, obs, requests, timeout, times, barrier):
    client = PolicyClient(address, timeout)
    try:
        client(obs)  # warm
        barrier.wait()
        for _ in range(requests):
            start = time.perf_counter()
            client(obs)
            times.append(time.perf_counter() - start)
    finally:
        client.close()


def main(argv=None):
    args = cli.parse(Args, argv, description=__doc__)
    probe = PolicyClient(args.address, args.timeout)
    info = probe.info()
    probe.close()
    horizons, rng = info["horizons"], np.random.default_rng(0)
    obs = rng.normal(size=(1, horizons["observation"], info["obs_dim"])).astype(np.float32)
    if info["cameras"]:
        obs = {"state": obs, **{name: rng.integers(0, 256, (1, horizons["observation"], *size, 3), dtype=np.uint8)
                                for name, size in info["cameras"].items()}}
    print(f"{args.address}: {info['method']} at NFE {info['nfe']} ({info['backend']}), batch 1 per request")
    print(f"{'clients':>7} | {'p50 ms':>7} | {'p99 ms':>7} | chunks/s")
    results = []
    for n in args.clients:
        times, barrier = [], threading.Barrier(n + 1)
        threads = [threading.Thread(target=request_loop, args=(args.address, obs, args.requests, args.timeout, times,
                                                               barrier), daemon=True) for _ in range(n)]
        for thread in threads:
            thread.start()
        barrier.wait(timeout=60)
        start = time.perf_counter()
        for thread in threads:
            thread.join(timeout=args.timeout * args.requests)
        wall = time.perf_counter() - start
        ms = sorted(1000 * t for t in times)
        row = {"clients": n, "p50_ms": statistics.median(ms), "p99_ms": ms[min(len(ms) - 1, int(0.99 * len(ms)))],
               "chunks_per_s": len(ms) / wall}
        results.append(row)
        print(f"{n:>7} | {row['p50_ms']:7.2f} | {row['p99_ms']:7.2f} | {row['chunks_per_s']:.0f}")
    if args.hz > 0:
        client = PolicyClient(args.address, args.timeout)
        loop, period = AsyncChunks(client, horizons["action"], args.lead), 1.0 / args.hz
        wake = time.monotonic()
        try:
            for _ in range(args.steps):
                loop.act(obs)
                wake += period
                time.sleep(max(0.0, wake - time.monotonic()))
        finally:
            client.close()
        print(f"control loop at {args.hz:g} Hz, asking {args.lead} steps ahead: the arm waited for {loop.waits} of "
              f"{loop.switches} chunks")
        results.append({"hz": args.hz, "waits": loop.waits, "switches": loop.switches})
    return results


if __name__ == "__main__":
    cli.run(main)
