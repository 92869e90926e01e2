"""Service settings, read from the environment (prefix ``ALLOCATOR_``) by pydantic-settings."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

#: The repository's models/ folder: the models shipped with the project.
DEFAULT_MODELS_DIR = Path(__file__).resolve().parents[1] / "models"


class Settings(BaseSettings):
    """Every knob of the service; e.g. ``ALLOCATOR_API_KEY=secret uvicorn service.app:app``."""

    model_config = SettingsConfigDict(env_prefix="ALLOCATOR_", frozen=True)

    models_dir: Path = Field(DEFAULT_MODELS_DIR, description="Folder of model folders "
                             "(<id>/actor.onnx + <id>/card.json).")
    api_key: SecretStr | None = Field(None, description="When set, every /v1 route (and "
                                      "/metrics, unless metrics_public) needs "
                                      "'Authorization: Bearer <key>' (compared in constant time).")
    max_body_bytes: int = Field(8 * 1024 * 1024, gt=0, description="Largest request body "
                                "accepted, bytes; larger ones get 413.")
    max_batch: int = Field(4096, gt=0, description="Most states in one batch request.")
    max_batch_work: int = Field(2**19, gt=0, description="Most states x N x M in one batch "
                                "request (the cost of a decision grows with it); larger "
                                "ones get 422 before they are computed.")
    intra_op_threads: int = Field(1, ge=1, description="onnxruntime intra-op threads per "
                                  "session (1 is fastest for these small actors: scale with "
                                  "worker processes instead).")
    inter_op_threads: int = Field(1, ge=1, description="onnxruntime inter-op threads.")
    blas_threads: int | None = Field(1, ge=1, description="Threads of numpy's and scipy's BLAS "
                                     "while the app runs (None: leave them alone). The "
                                     "matrices of one decision are tiny: more threads only "
                                     "contend.")
    offload_work: int = Field(4096, ge=0, description="Requests of more than this many "
                              "states x N x M are parsed and decided in a worker thread so that "
                              "the event loop keeps serving; smaller ones run inline (a thread "
                              "hop costs more than their whole computation).")
    compute_threads: int = Field(2, ge=1, description="Worker threads for the requests above "
                                 "offload_work (more wait for one; one per core is enough), "
                                 "and the parts such a batch is split into, decided at once "
                                 "on as many threads.")
    bake_timeout_s: float = Field(120.0, gt=0, description="A bake (POST /v1/models) runs in "
                                  "a worker process, killed with a 422 if it has not finished "
                                  "this many seconds after it was asked.")
    bake_workers: int = Field(1, ge=1, description="Bakes at once (each in a worker process, "
                              "started at the first bake and kept); more wait for a free one, "
                              "at most bake_timeout_s.")
    bake_max_sensors: int = Field(100, ge=1, description="Largest N a bake accepts.")
    bake_max_channels: int = Field(50, ge=1, description="Largest M a bake accepts.")
    bake_max_levels: int = Field(16, ge=1, description="Largest H (channel gain levels) a "
                                 "bake accepts.")
    bake_max_state_dim: int = Field(16, ge=1, description="Largest plant state (and "
                                    "measurement) dimension a bake accepts.")
    max_models: int = Field(32, ge=0, description="Most baked models in the models folder "
                            "(ALLOCATOR_MAX_MODELS); a bake beyond gets 507: DELETE one first.")
    allow_delete_shipped: bool = Field(False, description="Let DELETE /v1/models/{id} remove "
                                       "models that were not baked (shipped or exported ones).")
    watch_interval_s: float | None = Field(0.5, gt=0, description="Each worker checks the "
                                           "models folder this often and reloads what changed "
                                           "(a bake, delete or reload on one worker reaches "
                                           "the others); None: only on reload.")
    header_timeout_s: float = Field(10.0, gt=0, description="python -m service closes a "
                                    "connection whose request headers are not complete this "
                                    "many seconds after it opened or after its last response.")
    body_timeout_s: float = Field(10.0, gt=0, description="A request body not complete this "
                                  "many seconds after its headers gets 408.")
    max_connections: int | None = Field(1000, ge=1, description="python -m service answers "
                                        "503 to new requests while this many connections are "
                                        "open (uvicorn's limit_concurrency; None: no limit).")
    metrics_public: bool = Field(False, description="Serve /metrics without the API key "
                                 "(by default it needs the key when one is set: it lists the "
                                 "model ids and their traffic).")
    access_log: bool = Field(False, description="Keep uvicorn's access log (it costs "
                             "0.1-0.2 ms per request and multi-ms tails).")

    @field_validator("api_key", mode="before")
    @classmethod
    def _empty_key_is_no_key(cls, value):
        return None if value == "" else value


@lru_cache
def get_settings() -> Settings:
    """The settings of this process, read once."""
    return Settings()
