"""Everything that runs a trained policy outside train.py and eval.py:

    export.py    the 1-NFE policy as one ONNX graph, and OnnxPolicy that runs it as Policy: python -m deploy.export
    serve.py     a policy server over ZeroMQ: python -m deploy.serve --ckpt PATH --port 5555
    wire.py      the server's wire format (a JSON header frame, then the arrays' raw bytes)
    client.py    the server's client, AsyncChunks (ask ahead while a chunk runs) and a loopback benchmark
    blending.py  chunks blended on M where they overlap, or the nearest of K candidates
    arm.py       a policy on the YAM arm in closed loop: python -m deploy.arm --ckpt PATH --can can0

It sits above policy.py and robot/: it imports them, they import nothing of it.
"""
