"""The paper's system model (numpy + scipy); ``__version__`` is the project's one version."""

from importlib import metadata as _metadata


def _version() -> str:
    """The installed package's version; in a checkout that is not installed, pyproject's."""
    try:
        return _metadata.version("remote-estimation-allocator")
    except _metadata.PackageNotFoundError:
        import tomllib
        from pathlib import Path

        pyproject = Path(__file__).resolve().parents[1] / "pyproject.toml"
        return tomllib.loads(pyproject.read_text())["project"]["version"]


__version__ = _version()
