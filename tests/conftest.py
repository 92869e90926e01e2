"""Fixtures shared by several test files."""

import shutil
import warnings
from pathlib import Path

import pytest
from threadpoolctl import threadpool_limits

from standin import build_models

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
