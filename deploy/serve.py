"""A policy server: python -m deploy.serve --ckpt runs/<run>/ckpt --port 5555 [--host 127.0.0.1], or --onnx policy.onnx.

Answers observation -> chunk over ZeroMQ (a ROUTER socket at tcp://HOST:PORT; the framing is deploy/client.py's:
a JSON header frame, then the arrays' raw bytes). HOST is 127.0.0.1 by default, so that only this machine is
served; give --host 0.0.0.0 to serve a network you trust (there is no authentication). The policy runs in
PyTorch (Policy, at the request's NFE or --nfe) or, with --onnx, as the graph deploy/export.py wrote (its NFE).

Requests that wait together are answered by one batched call (at most --max-batch observations), each with
its own a_0: drawn with torch.Generator().manual_seed(seed) when the request gives a seed, else from the
server's generator (--seed). A malformed request (not our framing, arrays of the wrong shape or dtype, a
missing camera) gets an error reply that names what is wrong, and the server goes on; a reply to a client
that is gone is dropped by ZeroMQ (a ROUTER does not queue for unknown peers), so it costs nothing.
Ctrl-C or SIGTERM stops the server.

Exports: Args, TorchBackend, OnnxBackend, Server, main.
"""
import dataclasses
import signal
import sys
import threading

import numpy as np
import torch

import cli
from checkpoint import find_checkpoint, load_checkpoint
from policy import as_observation, policy_from_checkpoint
from deploy.wire import pack, unpack


@dataclasses.dataclass
class Args:
    ckpt: str = ""
    """checkpoint to serve: a ckpt folder, a run folder or a former ckpt.pt"""
    port: int = 5555
    """TCP port (0: any free port, printed at start)"""
    host: str = "127.0.0.1"
    """interface to listen on: 127.0.0.1 serves this machine only"""
    onnx: str = ""
    """serve this exported graph (deploy/export.py) under onnxruntime instead of a checkpoint's PyTorch policy"""
    nfe: int = 1
    """network evaluations per chunk where a request names none (PyTorch only; a graph has its own)"""
    max_batch: int = 16
    """most observations answered by one call"""
    seed: int = 0
    """seed of the server's generator, for requests without a seed"""
    threads: int = 0
    """CPU threads of the policy (0: torch's or onnxruntime's default)"""


class TorchBackend:
    """The PyTorch policy: run(obs, a0, nfe) is Policy.__call__ with a given a_0."""

    name = "pytorch"

    def __init__(self, policy, nfe):
        self.policy, self.nfe = policy, nfe

    def initial_point(self, batch, generator):
        return self.policy.method.initial_point(self.policy.prior, (batch, self.policy.horizon), generator)

    @torch.inference_mode()
    def run(self, obs, a0, nfe):
        p = self.policy
        o = as_observation(obs, p.normalizer.mean.dtype)
        return p.method.sample(p.net, a0, p.net.encode(p.normalizer(o)), nfe).double().numpy()


class OnnxBackend:
    """An exported graph (export.OnnxPolicy); its NFE is fixed."""

    name = "onnxruntime"

    def __init__(self, exported):
        self.exported, self.nfe = exported, exported.nfe

    def initial_point(self, batch, generator):
        return self.exported.method.initial_point(self.exported.prior, (batch, self.exported.horizon), generator)

    def run(self, obs, a0, nfe):
        if nfe != self.nfe:
            raise ValueError(f"this server runs a graph exported at NFE {self.nfe}; 'nfe' {nfe} needs another export")
        return self.exported.run(obs, a0.numpy()).astype(np.float64)


class Server:
    """The request loop on a bound ROUTER socket; serve() until stop() (or `requests` answered, for tests)."""

    def __init__(self, backend, info, host="127.0.0.1", port=5555, max_batch=16, seed=0):
        import zmq

        self.zmq, self.backend, self.info, self.max_batch = zmq, backend, info, max_batch
        self.generator = torch.Generator().manual_seed(seed)
        self.context = zmq.Context()
        self.socket = self.context.socket(zmq.ROUTER)
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.setsockopt(zmq.MAXMSGSIZE, 256 << 20)  # a larger message is dropped, not read
        address = f"tcp://{host}"
        if port == 0:
            self.port = self.socket.bind_to_random_port(address)
        else:
            self.socket.bind(f"{address}:{port}")
            self.port = port
        self.address = f"{address}:{self.port}"
        self.stopping, self.answered = threading.Event(), 0
        camera_sizes = {k: tuple(v) for k, v in info["cameras"].items()}
        self.expected = {"state": ((info["horizons"]["observation"], info["obs_dim"]), ("float32", "float64")),
                         **{k: ((info["horizons"]["observation"], *size, 3), ("uint8",)) for k, size in
                            camera_sizes.items()}}

    def stop(self):
        self.stopping.set()

    def check(self, header, arrays):
        """The request's observation as the policy takes it, with its batch size; ValueError naming the field."""
        if "obs" not in header:
            raise ValueError("a request needs 'obs' (or 'info': true)")
        missing = set(self.expected) - set(arrays)
        extra = set(arrays) - set(self.expected)
        if missing or extra:
            raise ValueError(f"obs must hold {', '.join(self.expected)}; missing {sorted(missing)}, unknown {sorted(extra)}")
        batch = arrays["state"].shape[0] if arrays["state"].ndim else 0
        for name, (shape, dtypes) in self.expected.items():
            a = arrays[name]
            if a.shape != (batch, *shape) or str(a.dtype.newbyteorder("=")) not in dtypes:
                raise ValueError(f"obs[{name!r}] must be (B, {', '.join(map(str, shape))}) {' or '.join(dtypes)}, "
                                 f"got {tuple(a.shape)} {a.dtype.newbyteorder('=')}")
        if batch < 1:
            raise ValueError("obs['state'] holds no observation (B = 0)")
        seed = header.get("seed")
        if seed is not None and not (isinstance(seed, int) and 0 <= seed < 2 ** 63):
            raise ValueError(f"'seed' must be a non-negative integer, got {seed!r}")
        nfe = header.get("nfe", self.backend.nfe)
        if not (isinstance(nfe, int) and 1 <= nfe <= 100):
            raise ValueError(f"'nfe' must be an integer from 1 to 100, got {nfe!r}")
        obs = {k: np.ascontiguousarray(v, np.float32 if k == "state" else np.uint8) for k, v in arrays.items()}
        return (obs if len(obs) > 1 else obs["state"]), batch, seed, nfe

    def reply(self, peer, header, arrays=()):
        try:
            self.socket.send_multipart([peer, *pack(header, arrays)], flags=self.zmq.NOBLOCK)
        except self.zmq.Again:  # the peer's queue is full (or it is gone): drop the reply
            pass

    def answer(self, batch):
        """One policy call for the valid requests of `batch` [(peer, frames)], grouped by NFE; errors by reply."""
        valid = []
        for peer, frames in batch:
            rid = None
            try:
                header, arrays = unpack(frames)
                rid = header.get("id")
                if header.get("info"):
                    self.reply(peer, {"id": rid, "info": self.info})
                    continue
                valid.append((peer, rid, *self.check(header, arrays)))
            except Exception as error:  # a bad request is answered, never fatal
                self.reply(peer, {"id": rid, "error": str(error)})
        for nfe in sorted({v[-1] for v in valid}):
            group = [v for v in valid if v[-1] == nfe]
            a0 = torch.cat([self.backend.initial_point(n, self.generator if seed is None else
                                                       torch.Generator().manual_seed(seed))
                            for _, _, _, n, seed, _ in group])
            observations = [obs for _, _, obs, *_ in group]
            obs = {k: np.concatenate([o[k] for o in observations]) for k in observations[0]} \
                if isinstance(observations[0], dict) else np.concatenate(observations)
            try:
                chunks = self.backend.run(obs, a0, nfe)
            except Exception as error:
                for peer, rid, *_ in group:
                    self.reply(peer, {"id": rid, "error": f"the policy failed: {error}"})
                continue
            start = 0
            for peer, rid, _, n, _, _ in group:
                chunk = chunks[start:start + n]
                start += n
                self.reply(peer, {"id": rid, "chunk": {"shape": list(chunk.shape), "dtype": "float64"}}, [chunk])
                self.answered += 1

    def serve(self, requests=None, poll_ms=100):
        """Answer requests until stop() or until `requests` chunks are answered."""
        poller = self.zmq.Poller()
        poller.register(self.socket, self.zmq.POLLIN)
        try:
            while not self.stopping.is_set() and (requests is None or self.answered < requests):
                if not poller.poll(poll_ms):
                    continue
                batch = []
                while len(batch) < self.max_batch:
                    try:
                        peer, *frames = self.socket.recv_multipart(self.zmq.NOBLOCK)
                    except self.zmq.Again:
                        break
                    batch.append((peer, frames))
                self.answer(batch)
        finally:
            self.socket.close(0)
            self.context.term()


def backend_of(args):
    """(backend, info): the checkpoint's policy, or the exported graph (whose metadata describes it)."""
    if args.onnx:
        from deploy.export import OnnxPolicy

        exported = OnnxPolicy(args.onnx, args.threads)
        meta = exported.meta
        info = {k: meta.get(k) for k in ("method", "task", "manifold", "horizons", "obs_dim", "cameras")}
        return OnnxBackend(exported), {**info, "nfe": exported.nfe, "backend": OnnxBackend.name}
    checkpoint = load_checkpoint(find_checkpoint(args.ckpt))
    if args.threads:
        torch.set_num_threads(args.threads)
    info = {"method": checkpoint["config"]["method"], "task": checkpoint["config"].get("task"), "nfe": args.nfe,
            "manifold": checkpoint["manifold"], "horizons": checkpoint["horizons"],
            "obs_dim": checkpoint["net"]["obs_dim"], "backend": TorchBackend.name,
            "cameras": {k: list(v) for k, v in (checkpoint["net"].get("cameras") or {}).items()}}
    return TorchBackend(policy_from_checkpoint(checkpoint), args.nfe), info


def main(argv=None):
    args = cli.parse(Args, argv, description=__doc__)
    if not args.ckpt and not args.onnx:
        raise ValueError("--ckpt (a checkpoint or run folder) or --onnx (an exported graph) is required")
    if args.max_batch < 1:
        raise ValueError(f"--max-batch must be at least 1, got {args.max_batch}")
    backend, info = backend_of(args)
    server = Server(backend, info, args.host, args.port, args.max_batch, args.seed)
    signal.signal(signal.SIGTERM, lambda *_: server.stop())
    print(f"serving {info['method']} ({backend.name}, NFE {backend.nfe}) at {server.address}", flush=True)
    try:
        server.serve()
    except KeyboardInterrupt:
        pass
    print(f"stopped after {server.answered} chunks", file=sys.stderr)


if __name__ == "__main__":
    cli.run(main)
