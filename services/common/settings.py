"""Settings every service has; each reads ``FLOWDANCE_<NAME>`` env vars and the same as flags."""

from __future__ import annotations

from typing import Any

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from dance.flow import BACKENDS as FLOW_BACKENDS

ENV_PREFIX = "FLOWDANCE_"


class ServiceSettings(BaseSettings):
    """Binding, auth, batching and limits; a service's own settings class adds to these."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="ignore")

    host: str = Field("127.0.0.1", description="Interface to bind; 0.0.0.0 to serve other machines.")
    port: int = Field(0, ge=0, le=65535, description="TCP port.")
    api_key: str | None = Field(None, description="When set, every endpoint but the probes needs 'Authorization: Bearer <key>'.")
    open_probes: bool = Field(True, description="With an API key, readiness (/readyz, /v2/health/ready) still answers without it, as liveness (/healthz, /v2/health/live) always does: load balancers and Kubernetes probes send no credentials. false: readiness needs the key too.")
    max_batch: int = Field(32, ge=1, description="Most rows in one batched model execution.")
    # 0: a batch takes the rows queued when the model is free, and the rows that arrive while it
    # runs make the next one (Triton's default too). On 2 CPU cores, 16 one-row clients got 811
    # req/s with 0 against 651 with 5 ms, 8-row clients the same either way (bench/README.md).
    max_wait_ms: float = Field(0.0, ge=0, description="Longest wait for more rows after the first one of a batch arrives (0: run with what is queued; the rows that come meanwhile form the next batch).")
    queue_size: int = Field(1024, ge=1, description="Most rows admitted (being served) at once; a request that would exceed it gets 503 with Retry-After before any work. Also the most items of one request.")
    max_delay_ms: float = Field(100.0, gt=0, description="Admission bound: a request whose rows would wait longer than this behind the rows already admitted (estimated from recent requests) gets 503 at once, with Retry-After-Ms saying when the work ahead should have drained. The rows one batch holds (max_batch) are always admitted, so a model slower than the bound still runs full batches.")
    adaptive_limit: bool = Field(True, description="Also refuse (503) a request that would put more rows in flight than 1.25x the knee: the fewest rows beyond which more rows did not pay (measured half a second at a time since the start, with a window at twice the limit now and then so that it climbs where they do). Keeps the latency of one-row floods near that at capacity, which the delay bound alone does not. false: the delay bound alone (where more rows do not pay, the limit refuses at ordinary loads too; bench/README.md).")
    ticket_grace_ms: float = Field(0.0, ge=0, description="Retry tickets, off by default (0: at 4x overload they cost a quarter to a third of the answers); 100 turns them on. A refused request that sent 'Retry-Ticket: ask' (flowdance_client does) gets a ticket in its 503 (Retry-Ticket) and sends it back with its retry; from the time it was told to come back until it does (or this long after that time), its rows are held for it: later requests count them ahead of their own, so refused clients are let in in the order they were refused instead of losing to whoever sends next. 0: no tickets.")
    max_body_bytes: int = Field(64 * 2**20, ge=1024, description="Largest request body; larger ones get 413.")
    retry_after_s: int = Field(1, ge=0, description="Retry-After seconds sent with 503 answers; a busy 503 also sends Retry-After-Ms, the time the work ahead should take to drain, never more than this.")
    flow_backend: str = Field("dis", description="dance.flow backend for in-process flow: dis or raft.")
    flow_options: dict[str, Any] = Field(default_factory=dict, description="Options of the flow backend as JSON, e.g. '{\"preset\": \"fast\"}'.")
    torch_threads: int = Field(1, ge=1, description="torch CPU threads of a service process (flow resizing, RAFT); more than 1 collapsed under load on shared CPUs, see bench/README.md.")
    log_level: str = Field("info", description="uvicorn log level: critical, error, warning, info, debug.")

    @model_validator(mode="after")
    def _queue_holds_a_batch(self) -> "ServiceSettings":
        if self.queue_size < self.max_batch:
            raise ValueError(f"queue_size ({self.queue_size}) must be at least max_batch ({self.max_batch})")
        if self.flow_backend not in FLOW_BACKENDS:
            raise ValueError(f"unknown flow backend {self.flow_backend!r}; choose one of {', '.join(FLOW_BACKENDS)}")
        return self
