"""Service settings: one pydantic-settings ``Settings`` read from ``VANP_*`` environment variables.

Command-line flags (``vanp-serve --model --host --port``) override the environment; everything else
is environment-only so secrets (``VANP_TOKEN``) never appear in a process list.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

#: Short names accepted in ``VANP_PROVIDERS`` -> onnxruntime execution provider names.
PROVIDER_ALIASES = {
    "cpu": "CPUExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "tensorrt": "TensorrtExecutionProvider",
    "trt": "TensorrtExecutionProvider",
    "openvino": "OpenVINOExecutionProvider",
    "coreml": "CoreMLExecutionProvider",
    "dml": "DmlExecutionProvider",
}


class Settings(BaseSettings):
    """Everything the HTTP service (and the in-process Zenoh node) is configured by."""

    model_config = SettingsConfigDict(env_prefix="VANP_", extra="ignore", protected_namespaces=())

    # --- model -------------------------------------------------------------------------------
    # Artifact directory (policy.onnx [+ encoder.onnx, head.onnx]) or a policy.onnx file.
    model: Path = Path("artifacts/default")
    # Seconds to keep polling for a model that is not there yet (a volume filled by a trainer); 0 = fail at once.
    model_wait_s: float = Field(default=0.0, ge=0.0)
    # Comma-separated execution providers in priority order: cpu, cuda, tensorrt, openvino (or full ORT names).
    # Unavailable ones are skipped with a warning; CPU is always the last fallback.
    providers: str = "cpu"
    # onnxruntime threads per session: intra-op (0 = ORT's default, one per physical core) and inter-op.
    intra_op_threads: int = Field(default=0, ge=0)
    inter_op_threads: int = Field(default=1, ge=0)
    # Busy-waiting ORT threads cut latency a little but burn idle CPU; off by default for shared machines.
    allow_spinning: bool = False
    warmup: bool = True
    # Directory ``POST /admin/reload`` may load a named artifact from (unset: it reloads only the model in use).
    reload_dir: Path | None = None

    # --- network -----------------------------------------------------------------------------
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535)
    # Optional bearer token for inference and model routes (probes, /metrics and /docs stay open).
    token: SecretStr | None = None
    log_level: str = "info"
    # HTTPS (uvicorn's TLS; docs/security.md): the server's certificate chain and private key (PEM).
    ssl_certfile: Path | None = None
    ssl_keyfile: Path | None = None
    # CA certificate(s) client certificates must chain to, and whether one is asked for: none | optional | required.
    ssl_ca_certs: Path | None = None
    ssl_client_cert: str = "none"
    # The Open Inference Protocol's gRPC service (service/oip_grpc.py) on this port, same host; unset = off.
    # Needs the grpc extra.
    grpc_port: int | None = Field(default=None, ge=1, le=65535)

    # --- dynamic micro-batching --------------------------------------------------------------
    # Requests waiting together are run as one batch of up to max_batch (1 = no batching).
    max_batch: int = Field(default=8, ge=1, le=256)
    # How long the first request of a batch may wait for company (milliseconds; 0 = take what is queued).
    max_wait_ms: float = Field(default=1.0, ge=0.0, le=1000.0)
    # At warm-up, time batch sizes 1, 2, 4, ... max_batch and cap batches at the most efficient one
    # (1 when batching does not cut the per-sample time by >= 10 %: small models on CPU often gain nothing).
    batch_autotune: bool = True
    # Inference worker threads pulling batches (each runs session.run; keep workers x intra threads <= cores).
    workers: int = Field(default=1, ge=1, le=64)
    # Requests queued beyond this are answered 503 (back-pressure instead of unbounded latency).
    max_queue: int = Field(default=256, ge=1)
    # A lone, small HTTP request is decoded and run on the event loop, skipping two thread hand-offs (0.3-0.7 ms on a
    # 2-vCPU VM, docs/benchmarks.md), when the model's warm batch-1 run took at most this many ms (service/inline.py);
    # 0 = never.
    inline_max_ms: float = Field(default=5.0, ge=0.0, le=100.0)

    # --- input limits ------------------------------------------------------------------------
    max_body_bytes: int = Field(default=16 * 1024 * 1024, ge=1024)  # whole request body -> 413 above
    max_image_pixels: int = Field(default=16_000_000, ge=1)  # decoded width x height per frame (bombs)
    max_image_bytes: int = Field(default=4 * 1024 * 1024, ge=64)  # encoded bytes per frame

    # --- Zenoh -------------------------------------------------------------------------------
    # Start the Zenoh node (service.zenoh_node) in this process with the same engine.
    zenoh: bool = False

    @field_validator("log_level")
    @classmethod
    def _check_log_level(cls, value: str) -> str:
        value = value.lower()
        if value not in ("critical", "error", "warning", "info", "debug"):
            raise ValueError(f"log_level must be one of critical/error/warning/info/debug, got {value!r}")
        return value

    @field_validator("ssl_certfile", "ssl_keyfile", "ssl_ca_certs")
    @classmethod
    def _check_ssl_file(cls, value: Path | None) -> Path | None:
        if value is not None and not value.is_file():
            raise ValueError(f"no such file: {value}")
        return value

    @field_validator("ssl_client_cert")
    @classmethod
    def _check_client_cert(cls, value: str) -> str:
        value = value.lower()
        if value not in ("none", "optional", "required"):
            raise ValueError(f"ssl_client_cert must be none, optional or required, got {value!r}")
        return value

    @model_validator(mode="after")
    def _check_ssl(self) -> Settings:
        if (self.ssl_certfile is None) != (self.ssl_keyfile is None):
            raise ValueError("ssl_certfile and ssl_keyfile go together (the certificate and its private key)")
        if self.ssl_client_cert != "none" and (self.ssl_ca_certs is None or self.ssl_certfile is None):
            raise ValueError("ssl_client_cert needs HTTPS (ssl_certfile, ssl_keyfile) and ssl_ca_certs to verify clients")
        return self

    @property
    def uvicorn_ssl(self) -> dict[str, Any]:
        """uvicorn.Config's TLS keyword arguments ({} for plain HTTP)."""
        if self.ssl_certfile is None:
            return {}
        import ssl

        reqs = {"none": ssl.CERT_NONE, "optional": ssl.CERT_OPTIONAL, "required": ssl.CERT_REQUIRED}
        return {"ssl_certfile": str(self.ssl_certfile), "ssl_keyfile": str(self.ssl_keyfile),
                "ssl_ca_certs": None if self.ssl_ca_certs is None else str(self.ssl_ca_certs),
                "ssl_cert_reqs": reqs[self.ssl_client_cert]}

    @field_validator("providers")
    @classmethod
    def _check_providers(cls, value: str) -> str:
        names = [p.strip() for p in value.split(",") if p.strip()]
        if not names:
            raise ValueError("providers must name at least one execution provider, e.g. 'cpu'")
        for name in names:
            if name.lower() not in PROVIDER_ALIASES and not name.endswith("ExecutionProvider"):
                raise ValueError(
                    f"unknown execution provider {name!r}; use one of {sorted(PROVIDER_ALIASES)} "
                    "or a full onnxruntime name such as 'CUDAExecutionProvider'"
                )
        return value

    @model_validator(mode="after")
    def _check_token(self) -> Settings:
        if self.token is not None and len(self.token.get_secret_value()) < 8:
            raise ValueError("token must be at least 8 characters (or unset to disable authentication)")
        return self

    @property
    def provider_list(self) -> list[str]:
        """Execution provider names in priority order (aliases resolved)."""
        out = []
        for name in (p.strip() for p in self.providers.split(",")):
            if name:
                out.append(PROVIDER_ALIASES.get(name.lower(), name))
        return out
