"""The one error type of the service: a 4xx whose message starts with the field it is about."""

from __future__ import annotations


class ApiError(Exception):
    """An HTTP error response ``{"detail": "<field>: <message>", "field": ..., "errors": ...}``."""

    def __init__(self, status: int, field: str, message: str, *, errors: list | None = None,
                 headers: dict[str, str] | None = None):
        super().__init__(f"{field}: {message}")
        self.status = status
        self.field = field
        self.message = message
        self.errors = errors
        self.headers = headers

    def body(self) -> dict:
        out = {"detail": f"{self.field}: {self.message}", "field": self.field}
        if self.errors is not None:
            out["errors"] = self.errors
        return out


def short(value, limit: int = 80) -> str:
    """repr of client-supplied ``value``, cut to ``limit`` characters (for messages)."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."
