"""Fixtures shared by several test files.

The tests compare the compiled kernels with the numpy versions bit for bit, and training runs
with values recorded before: on a host with AVX-512, numpy's SVML log1p and expm1 and torch's
AVX-512 kernels round differently from the scalar and AVX2 paths these were written and
recorded on (by about 1e-15 in an error rate, 3e-9 relative in the weights after two PPO
updates), so the test process and its children run numpy and torch on their AVX2 paths (set
here, before either is imported).
"""

import os
import shutil
import warnings
from pathlib import Path


def _avx2_paths() -> None:
    try:
        cpu = Path("/proc/cpuinfo").read_text()
    except OSError:
        return
    if " avx512f" in cpu:
        os.environ.setdefault("NPY_DISABLE_CPU_FEATURES", "X86_V4 AVX512_ICL AVX512_SPR")
        os.environ.setdefault("ATEN_CPU_CAPABILITY", "avx2")


_avx2_paths()

import pytest  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

from standin import build_models  # noqa: E402

with warnings.catch_warnings():  # imported once here, quietly: starlette's TestClient prefers
    warnings.filterwarnings("ignore", message=".*httpx2.*")  # httpx2, httpx still works
    import fastapi.testclient  # noqa: F401


@pytest.fixture(scope="module")
def one_blas_thread():
    """One BLAS thread, as the client's CLI sets: numpy is imported before the module under
    test, so its pools have their default size (a 2x2 solve took ~50 ms with the default
    threads on 2 busy cores)."""
    with threadpool_limits(1, user_api="blas"):
        yield


@pytest.fixture(scope="session")
def models_dir(tmp_path_factory) -> Path:
    """The good and broken stand-in folders of :func:`standin.build_models`, built once."""
    return build_models(tmp_path_factory.mktemp("models"))


@pytest.fixture(scope="module")
def client(models_dir):
    """A service on :func:`models_dir`, through ``with TestClient(app)`` (one per module)."""
    from service.app import create_app
    from service.settings import Settings
    with fastapi.testclient.TestClient(create_app(Settings(models_dir=models_dir))) as c:
        yield c


@pytest.fixture(scope="module")
def one_model_dir(models_dir, tmp_path_factory):
    """A models folder holding only ``s2-n4-m2``."""
    root = tmp_path_factory.mktemp("one")
    shutil.copytree(models_dir / "s2-n4-m2", root / "s2-n4-m2")
    return root
