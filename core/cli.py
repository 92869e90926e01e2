"""One way for every command line to end on a user's mistake.

An invalid spec or setting, a missing or unreadable file, a value out of range: the command
stops with one ``error: ...`` line on stderr and exit status 1, never a traceback (2 stays
argparse's usage error). Every CLI (``core.generate``, ``training.*``, ``python -m service``)
runs its work inside :func:`user_errors`; the simulation client's errors carry their own exit
statuses (:mod:`clients.api`) and print the same kind of line.
"""

from __future__ import annotations

from contextlib import contextmanager

from pydantic import ValidationError

from core.spec import error_summary


def error_line(exc: BaseException) -> str:
    """The one line (without ``error:``) for a user error: a ValidationError's first field and
    message, an OSError's file and reason, else the message with its whitespace collapsed."""
    if isinstance(exc, ValidationError):
        return error_summary(exc)
    if isinstance(exc, OSError) and exc.filename is not None:
        return f"{exc.filename}: {exc.strerror or exc}"
    return " ".join(str(exc).split()) or type(exc).__name__


@contextmanager
def user_errors(source: str | None = None):
    """Turn a ValidationError, OSError or ValueError raised inside into ``SystemExit`` with one
    ``error: ...`` line (exit status 1). ``source`` (e.g. the spec file being read) is named
    before a validation message, whose own path names the field."""
    try:
        yield
    except ValidationError as exc:
        where = f"{source}: " if source else ""
        raise SystemExit(f"error: {where}{error_line(exc)}") from None
    except (OSError, ValueError) as exc:
        raise SystemExit(f"error: {error_line(exc)}") from None
