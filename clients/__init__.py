"""The simulation client: plays the real world around the allocation service, slot by slot.

- :mod:`clients.world`: the physics (plants, sensors' Kalman filters, Markov channels, decoding
  with ``core.access``, the remote MMSE estimator, AoI) for K policies in lockstep on common
  random numbers. No HTTP, no rerun: testable in-process.
- :mod:`clients.api`: the keep-alive HTTP client of the service, its one-line errors and the
  check of a model's card against its system spec.
- :mod:`clients.recording`: rerun logging (entities, batched ``send_columns``, blueprint).
- :mod:`clients.simulate`: the loop, the summary and the CLI
  (``python clients/simulate.py --url http://127.0.0.1:8000 ...``).
- :mod:`clients.demo`: ``make demo`` (service + client end to end).

Nothing here imports torch or the training package.
"""

import os as _os

# The matrices of one slot are tiny (2x2 plants, N x M gains): a multi-threaded BLAS only
# contends (benchmarks/service_latency.py has the measurement). Effective when clients is imported before
# numpy (the CLI, python -m clients.demo); clients.simulate.run also limits the pools at run
# time when threadpoolctl is installed.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")
