"""Settings of the flow service (env prefix FLOWDANCE_)."""

from __future__ import annotations

from pydantic import Field

from services.common.settings import ServiceSettings

DEFAULT_PORT = 8001


class FlowSettings(ServiceSettings):
    """The shared settings; the backend is flow_backend / flow_options."""

    port: int = Field(DEFAULT_PORT, ge=0, le=65535, description="TCP port.")
