"""``python -m service``: uvicorn with the settings this workload wants.

No access log (it costs 0.1-0.2 ms a request and multi-ms tails), one onnxruntime thread per
session (the default of the settings): scale with ``--workers`` (one process per core), not
with threads. Every ``ALLOCATOR_*`` variable of :class:`service.settings.Settings` applies;
``header_timeout_s`` (:mod:`service.server`) and ``max_connections`` (uvicorn's
``limit_concurrency``) only here, as uvicorn's own command line cannot set them.
"""

from __future__ import annotations

import argparse

import uvicorn

from core.cli import user_errors
from service.settings import Settings


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m service", description=__doc__.split("\n")[0])
    parser.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--workers", type=int, default=1, help="worker processes")
    parser.add_argument("--log-level", default="info")
    args = parser.parse_args(argv)
    with user_errors("settings (ALLOCATOR_* variables)"):
        settings = Settings()  # checked here: a bad variable would otherwise fail in each worker
    uvicorn.run("service.app:app", host=args.host, port=args.port, workers=args.workers,
                log_level=args.log_level, access_log=False,
                http="service.server:HeaderDeadlineProtocol",
                limit_concurrency=settings.max_connections)


if __name__ == "__main__":
    main()
