"""The policy server's wire format, beside the server (deploy/serve.py) that answers in it; deploy/client.py
speaks it too.

ZeroMQ multipart messages (the server's ROUTER socket, a client's DEALER):
    request  frame 0: JSON {"id": int, "obs": {name: {"shape": [...], "dtype": "float32"}, ...}, "seed": int?,
                            "nfe": int?}
             frames 1..: the raw bytes (C order, little-endian) of each array, in the order of "obs"
             {"id": int, "info": true} asks for the policy's description (horizons, cameras, manifold, ...) and
             the server's limits: "limits": {"max_batch", "max_request_batch", "max_frame_bytes", "max_state_z",
             "max_abs_state"}
    reply    frame 0: JSON {"id": int, "chunk": {"shape": [B, Tp, D], "dtype": "float64"}}, frame 1: its bytes;
             or {"id": int, "error": "what was wrong"}, or {"id": int, "info": {...}}
"obs" holds "state" (B, To, obs_dim) and, for a camera policy, one (B, To, H, W, 3) uint8 entry per camera.
"seed" makes the server draw a_0 with torch.Generator().manual_seed(seed), so that a reply equals
Policy(obs, nfe, that generator); without it the server's own generator draws.

The header is read on its own (read_header) before the arrays (read_arrays), so that a server can refuse a
request from what its header declares (a batch over its limit) without touching the arrays' bytes. A server
bounds each frame's size (ZeroMQ's MAXMSGSIZE) at FRAME_BYTES, or more where its largest allowed request needs
it: a frame over it is not read, and its sender is disconnected unanswered, so a client does not send one.

Exports: DTYPES, FRAME_BYTES, pack, read_header, read_arrays, unpack.
"""
import json
import math

import numpy as np

DTYPES = ("float32", "float64", "uint8")
FRAME_BYTES = 16 << 20
"""the frame size a server reads at least (16 MiB): far above what a batch limit of a few hundred observations
needs, so that a request over that limit reaches the server and is refused by name"""


def pack(header, arrays=()):
    """A multipart message: the JSON header (with each array's shape and dtype under header["obs"] or "chunk")
    and the arrays' bytes."""
    return [json.dumps(header).encode()] + [np.ascontiguousarray(a).tobytes() for a in arrays]


def read_header(frames):
    """The JSON header (a dict) of a message; ValueError when the first frame is not one."""
    try:
        header = json.loads(frames[0])
    except (ValueError, UnicodeDecodeError, IndexError):
        raise ValueError("the first frame is not a JSON header") from None
    if not isinstance(header, dict):
        raise ValueError("the header must be a JSON object")
    return header


def read_arrays(header, frames):
    """{name: array} of a message whose header is `header` (views of the frames' bytes, read-only); ValueError
    naming the array that does not match its frame."""
    specs = header.get("obs", {"chunk": header["chunk"]} if "chunk" in header else {})
    if not isinstance(specs, dict):
        raise ValueError("'obs' must map names to {shape, dtype}")
    if len(frames) - 1 != len(specs):
        raise ValueError(f"the header names {len(specs)} arrays, the message carries {len(frames) - 1}")
    arrays = {}
    for (name, spec), data in zip(specs.items(), frames[1:]):
        if not isinstance(spec, dict) or spec.get("dtype") not in DTYPES or not isinstance(spec.get("shape"), list) \
                or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in spec["shape"]):
            raise ValueError(f"obs[{name!r}] needs a shape (list of sizes) and a dtype of {', '.join(DTYPES)}")
        dtype = np.dtype(spec["dtype"]).newbyteorder("<")
        expected = math.prod(spec["shape"]) * dtype.itemsize  # exact: numpy's prod would wrap around in int64
        if len(data) != expected:
            raise ValueError(f"obs[{name!r}]: shape {spec['shape']} of {spec['dtype']} is {expected} bytes, got {len(data)}")
        arrays[name] = np.frombuffer(data, dtype).reshape(spec["shape"])
    return arrays


def unpack(frames):
    """(header, {name: array}) of a message; ValueError naming what is malformed."""
    header = read_header(frames)
    return header, read_arrays(header, frames)
