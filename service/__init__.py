"""The allocation service: exported actors (ONNX) served over HTTP, action mapping server-side.

Run it with ``uvicorn service.app:app`` (or ``python -m service``, which also picks the fastest
settings for this workload: no access log, one onnxruntime thread). The service imports neither
torch nor ``training``: the actors run on onnxruntime, and the physics (``core.mapping``,
``core.access``, ``core.plant``, ``core.policies``) is the same code the training uses.
"""

import os as _os

# The numpy work of a request is on tiny matrices, where a multi-threaded BLAS only contends
# (benchmarks/service_latency.py has the measurement). This default takes effect when the service is the first to import numpy (uvicorn, python -m
# service); the lifespan also limits the BLAS pools at run time (threadpoolctl).
_os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
