"""A policy server: python -m deploy.serve --ckpt runs/<run>/ckpt --port 5555 [--host 127.0.0.1], or --onnx policy.onnx.

Answers observation -> chunk over ZeroMQ (a ROUTER socket at tcp://HOST:PORT; the framing is deploy/wire.py's:
a JSON header frame, then the arrays' raw bytes). HOST is 127.0.0.1 by default, so that only this machine is
served; give --host 0.0.0.0 to serve a network you trust (there is no authentication). The policy runs in
PyTorch (Policy, at the request's NFE or --nfe) or, with --onnx, as the graph deploy/export.py wrote (its NFE).

Requests that wait together are answered by batched calls of at most --max-batch observations (a request that
holds more, up to --max-request-batch, is answered by a call of its own), each with its own a_0: drawn with
torch.Generator().manual_seed(seed) when the request gives a seed, else from the server's generator (--seed).
A malformed request (not our framing, arrays of the wrong shape or dtype, a missing camera) gets an error reply
that names what is wrong, and the server goes on; a reply to a client that is gone is dropped by ZeroMQ (a
ROUTER does not queue for unknown peers), so it costs nothing. Ctrl-C or SIGTERM stops the server.

Limits, so that no request holds the one serving loop for long and a client queued behind another is answered;
each is refused by an error reply that names it, and the server goes on:
  - a request is its header frame (HEADER_BYTES, 64 KiB, at most; a longer one is not parsed) and one frame per
    array its header names (an info request is its header alone); a message of more frames is refused unread;
  - a request holds at most --max-request-batch observations (256): one whose header declares more is refused
    from the header alone, before its arrays are read or the policy runs;
  - each frame the socket reads (ZeroMQ's MAXMSGSIZE, which bounds frames, not their count) is at most
    wire.FRAME_BYTES (16 MiB), or what the largest allowed request needs if that is more: --max-request-batch x
    the largest observation's bytes (the state stack To x obs_dim in float64, or one camera's To x H x W x 3
    uint8). It sits far above what the batch limit refuses (200,000 LASA state stacks are 4.8 MB), so that an
    oversized request is read and refused by name; a frame over it is not read: ZeroMQ disconnects its sender
    unanswered, and deploy/client.py refuses to send one (the bound: info()["limits"]["max_frame_bytes"]);
  - one loop turn reads at most --max-batch messages and runs at most --max-batch observations (or one
    request's), then answers; ZeroMQ's ROUTER reads its peers in turn, so a client's request waits behind at
    most a bounded amount of others' work.
A state that the policy cannot answer is a sensor fault upstream, which the policy would answer with a finite,
plausible chunk on its manifold (it does NaN, inf and 1e30 alike); it gets an error reply naming the field
(obs['state']) and where:
  - a value not finite in float32, the precision the policy computes in (NaN, inf, or a float64 beyond +-3.4e38);
  - a value more than --max-state-z (1e3) training standard deviations from the training mean of its coordinate:
    the normalised state the network sees, far beyond anything it was trained on. A coordinate constant in
    training has its std clamped to 1e-6, so the bound there is 1e-3 in the sensor's units (the network sees
    honest noise there as such z-scores too): give such a policy a wider bound, or 0 for none. A graph exported
    before deploy/export.py kept the statistics has none;
  - with --max-abs-state X, a value with |x| > X in the observation's own units (for an arm, its joints' range
    with a margin): no magnitude in a sensor's units is absurd for every sensor, so none is set by default.
A chunk that comes out not finite is refused too.

Exports: HEADER_BYTES, Args, TorchBackend, OnnxBackend, Server, backend_of, main.
"""
import dataclasses
import math
import signal
import sys
import threading

import numpy as np
import torch

import cli
from checkpoint import find_checkpoint, load_checkpoint
from deploy.wire import FRAME_BYTES, pack, read_arrays, read_header
from policy import as_observation, policy_from_checkpoint

HEADER_BYTES = 64 << 10
"""the largest header frame the server parses: a request's header names its arrays and a few numbers, well under
1 KiB; the rest is room for long camera names and a client's whitespace"""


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
    """most observations answered by one policy call, and most messages read per loop turn (a request that holds
    more observations, up to --max-request-batch, is answered by a call of its own)"""
    max_request_batch: int = 256
    """most observations one request may hold: a header declaring more gets an error reply before its arrays are
    read; where such a request needs frames over wire.FRAME_BYTES, the socket's frame bound (MAXMSGSIZE) is that"""
    max_state_z: float = 1e3
    """refuse a state more than this many training standard deviations from the training mean of its coordinate,
    as a sensor fault (0: no such bound; see the module's docstring for coordinates constant in training)"""
    max_abs_state: float = 0.0
    """refuse a state with |x| above this, in the observation's own units, as a sensor fault (0: refuse only what
    is not finite in float32; the server knows no sensor's range, see the module's docstring)"""
    seed: int = 0
    """seed of the server's generator, for requests without a seed"""
    threads: int = 0
    """CPU threads of the policy (0: torch's or onnxruntime's default)"""


class TorchBackend:
    """The PyTorch policy: run(obs, a0, nfe) is Policy.__call__ with a given a_0; statistics is its normaliser's
    (mean, std) per state coordinate."""

    name = "pytorch"

    def __init__(self, policy, nfe):
        self.policy, self.nfe = policy, nfe
        self.statistics = tuple(t.double().cpu().numpy() for t in (policy.normalizer.mean, policy.normalizer.std))

    def initial_point(self, batch, generator):
        return self.policy.method.initial_point(self.policy.prior, (batch, self.policy.horizon), generator)

    @torch.inference_mode()
    def run(self, obs, a0, nfe):
        p = self.policy
        o = as_observation(obs, p.normalizer.mean.dtype)
        return p.method.sample(p.net, a0, p.net.encode(p.normalizer(o)), nfe).double().numpy()


class OnnxBackend:
    """An exported graph (export.OnnxPolicy); its NFE is fixed, its statistics those its metadata keeps (None for
    a graph exported before they were kept)."""

    name = "onnxruntime"

    def __init__(self, exported):
        self.exported, self.nfe = exported, exported.nfe
        normalizer = exported.meta.get("normalizer")
        self.statistics = None if normalizer is None else (np.asarray(normalizer["mean"], np.float64),
                                                           np.asarray(normalizer["std"], np.float64))

    def initial_point(self, batch, generator):
        return self.exported.method.initial_point(self.exported.prior, (batch, self.exported.horizon), generator)

    def run(self, obs, a0, nfe):
        if nfe != self.nfe:
            raise ValueError(f"this server runs a graph exported at NFE {self.nfe}; 'nfe' {nfe} needs another export")
        return self.exported.run(obs, a0.numpy()).astype(np.float64)


class Server:
    """The request loop on a bound ROUTER socket; serve() until stop() (or `requests` answered, for tests).

    max_batch, max_request_batch, max_state_z and max_abs_state are Args' --max-batch, --max-request-batch,
    --max-state-z and --max-abs-state (max_state_z holds where the backend has statistics); max_frame_bytes is the
    frame bound the socket was given (MAXMSGSIZE)."""

    def __init__(self, backend, info, host="127.0.0.1", port=5555, max_batch=16, seed=0, max_request_batch=256,
                 max_abs_state=0.0, max_state_z=1e3):
        import zmq

        self.zmq, self.backend, self.info, self.max_batch = zmq, backend, info, max_batch
        self.max_request_batch, self.max_abs_state = max_request_batch, max_abs_state
        self.statistics = getattr(backend, "statistics", None) if max_state_z else None
        self.max_state_z = max_state_z if self.statistics is not None else 0.0
        self.generator = torch.Generator().manual_seed(seed)
        camera_sizes = {k: tuple(v) for k, v in info["cameras"].items()}
        self.expected = {"state": ((info["horizons"]["observation"], info["obs_dim"]), ("float32", "float64")),
                         **{k: ((info["horizons"]["observation"], *size, 3), ("uint8",)) for k, size in
                            camera_sizes.items()}}
        # FRAME_BYTES, or the largest frame an allowed request needs if more: its largest array at the batch limit,
        # in its widest dtype
        widest = {"float32": 4, "float64": 8, "uint8": 1}
        self.max_frame_bytes = max(FRAME_BYTES, *(max_request_batch * math.prod(shape) * max(widest[d] for d in dtypes)
                                                  for shape, dtypes in self.expected.values()))
        self.limits = {"max_batch": max_batch, "max_request_batch": max_request_batch,
                       "max_frame_bytes": self.max_frame_bytes, "max_state_z": self.max_state_z or None,
                       "max_abs_state": max_abs_state or None}
        self.context = zmq.Context()
        self.socket = self.context.socket(zmq.ROUTER)
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.setsockopt(zmq.MAXMSGSIZE, self.max_frame_bytes)  # a larger frame is not read: its peer is dropped
        address = f"tcp://{host}"
        if port == 0:
            self.port = self.socket.bind_to_random_port(address)
        else:
            self.socket.bind(f"{address}:{port}")
            self.port = port
        self.address = f"{address}:{self.port}"
        self.stopping, self.answered = threading.Event(), 0

    def stop(self):
        self.stopping.set()

    def check_batch(self, header):
        """ValueError when the header declares more observations than --max-request-batch: read before the arrays,
        so that an oversized request costs neither decoding nor a policy call."""
        specs = header.get("obs")
        if not isinstance(specs, dict):
            return  # read_arrays names what is wrong
        for name, spec in specs.items():
            shape = spec.get("shape") if isinstance(spec, dict) else None
            if isinstance(shape, list) and shape and isinstance(shape[0], int) and shape[0] > self.max_request_batch:
                raise ValueError(f"obs[{name!r}] declares a batch of {shape[0]} observations; this server answers at "
                                 f"most --max-request-batch = {self.max_request_batch} per request")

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
        with np.errstate(over="ignore"):  # a float64 beyond float32's range becomes inf here, and is refused below
            obs = {k: np.ascontiguousarray(v, np.float32 if k == "state" else np.uint8) for k, v in arrays.items()}
        for name, a in obs.items():
            if a.dtype.kind != "f":
                continue
            bad = ~np.isfinite(a)
            if bad.any():
                raise ValueError(f"obs[{name!r}] holds {int(bad.sum())} value(s) that are not finite in float32 (NaN, "
                                 f"inf or beyond +-3.4e38), the first at {tuple(map(int, np.argwhere(bad)[0]))}: "
                                 f"a sensor fault is refused, not answered")
            if self.max_state_z:
                mean, std = self.statistics
                far = np.abs((a.astype(np.float64) - mean) / std) > self.max_state_z
                if far.any():
                    where = tuple(map(int, np.argwhere(far)[0]))
                    raise ValueError(f"obs[{name!r}] holds {int(far.sum())} value(s) more than --max-state-z = "
                                     f"{self.max_state_z:g} training standard deviations from the training mean, the "
                                     f"first {float(a[where]):g} at {where} (coordinate {where[-1]}: mean "
                                     f"{mean[where[-1]]:.4g}, std {std[where[-1]]:.4g}): a sensor fault is refused, "
                                     f"not answered")
            if self.max_abs_state and (big := np.abs(a) > self.max_abs_state).any():
                raise ValueError(f"obs[{name!r}] holds {int(big.sum())} value(s) beyond --max-abs-state = "
                                 f"{self.max_abs_state:g}, the first {float(a[big][0]):g} at "
                                 f"{tuple(map(int, np.argwhere(big)[0]))}: a sensor fault is refused, not answered")
        return (obs if len(obs) > 1 else obs["state"]), batch, seed, nfe

    def reply(self, peer, header, arrays=()):
        try:
            self.socket.send_multipart([peer, *pack(header, arrays)], flags=self.zmq.NOBLOCK)
        except self.zmq.Again:  # the peer's queue is full (or it is gone): drop the reply
            pass

    def admit(self, peer, frames):
        """A valid request (peer, id, obs, batch, seed, nfe) of a message, or None once it is answered: an info
        request, or an error reply naming what is wrong (a bad request is answered, never fatal)."""
        rid = None
        try:
            if len(frames[0]) > HEADER_BYTES:  # not parsed: its id is unread too
                raise ValueError(f"the header frame is {len(frames[0])} bytes, over the {HEADER_BYTES} this server "
                                 f"reads (HEADER_BYTES)")
            header = read_header(frames)
            rid = header.get("id")
            if header.get("info") and len(frames) > 1:
                raise ValueError(f"the message holds {len(frames)} frames; an info request is its header alone")
            if header.get("info"):
                self.reply(peer, {"id": rid, "info": {**self.info, "limits": self.limits}})
                return None
            self.check_batch(header)
            return (peer, rid, *self.check(header, read_arrays(header, frames)))
        except Exception as error:
            self.reply(peer, {"id": rid, "error": str(error)})
            return None

    def answer(self, requests):
        """One policy call per NFE for the admitted `requests`; a failure, or a chunk that is not finite, is answered
        by an error reply."""
        for nfe in sorted({v[-1] for v in requests}):
            group = [v for v in requests if v[-1] == nfe]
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
                if not np.isfinite(chunk).all():  # never a command the arm could act on
                    self.reply(peer, {"id": rid, "error": "the policy's chunk is not finite"})
                    continue
                self.reply(peer, {"id": rid, "chunk": {"shape": list(chunk.shape), "dtype": "float64"}}, [chunk])
                self.answered += 1

    def serve(self, requests=None, poll_ms=100):
        """Answer requests until stop() or until `requests` chunks are answered.

        Each turn reads at most --max-batch messages and answers the valid ones by calls of at most --max-batch
        observations in all; a request that would overflow the call waits, already read, as the next turn's first
        (alone in its call when it holds more than --max-batch). So a turn's work is bounded whatever is queued."""
        poller = self.zmq.Poller()
        poller.register(self.socket, self.zmq.POLLIN)
        held = None  # an admitted request that did not fit the last call
        try:
            while not self.stopping.is_set() and (requests is None or self.answered < requests):
                if held is None and not poller.poll(poll_ms):
                    continue
                call, size, held = ([held], held[3], None) if held else ([], 0, None)
                for _ in range(self.max_batch):
                    try:
                        peer, *frames = self.socket.recv_multipart(self.zmq.NOBLOCK)
                    except self.zmq.Again:
                        break
                    request = self.admit(peer, frames)
                    if request is None:
                        continue
                    if call and size + request[3] > self.max_batch:
                        held = request
                        break
                    call.append(request)
                    size += request[3]
                self.answer(call)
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
    if args.max_request_batch < 1:
        raise ValueError(f"--max-request-batch must be at least 1, got {args.max_request_batch}")
    if not args.max_abs_state >= 0:
        raise ValueError(f"--max-abs-state must be 0 (no bound) or positive, got {args.max_abs_state}")
    if not args.max_state_z >= 0:
        raise ValueError(f"--max-state-z must be 0 (no bound) or positive, got {args.max_state_z}")
    backend, info = backend_of(args)
    server = Server(backend, info, args.host, args.port, args.max_batch, args.seed, args.max_request_batch,
                    args.max_abs_state, args.max_state_z)
    if args.max_state_z and not server.max_state_z:
        print(f"{args.onnx} keeps no training statistics (exported before deploy/export.py kept them): no "
              "--max-state-z bound; export it again for one", file=sys.stderr)
    signal.signal(signal.SIGTERM, lambda *_: server.stop())
    print(f"serving {info['method']} ({backend.name}, NFE {backend.nfe}) at {server.address}", flush=True)
    try:
        server.serve()
    except KeyboardInterrupt:
        pass
    print(f"stopped after {server.answered} chunks", file=sys.stderr)


if __name__ == "__main__":
    cli.run(main)
