"""TLS for the gateway's own listeners: a certificate and key from the config, client certificates optional."""

from __future__ import annotations

import ssl
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

__all__ = ["ServerTls"]


class ServerTls(BaseModel):
    """Serve HTTPS with a certificate and key; with ``client_ca``, clients present certificates (mutual TLS).

    Relative paths are relative to the config file's folder.
    """

    model_config = ConfigDict(extra="forbid")

    cert: Path = Field(..., description="Server certificate chain (PEM).")
    key: Path = Field(..., description="Its private key (PEM, unencrypted: the file's permissions protect it).")
    client_ca: Path | None = Field(None, description="CA bundle (PEM) of the client certificates to accept.")
    client_cert: bool = Field(
        True,
        description="With client_ca: require a client certificate (false: verify "
        "one when offered, accept clients without).",
    )
    minimum_version: str = Field("TLSv1_2", pattern=r"^TLSv1_[23]$", description="TLSv1_2 or TLSv1_3.")

    @field_validator("cert", "key", "client_ca")
    @classmethod
    def _exists(cls, value: Path | None, info: ValidationInfo) -> Path | None:
        if value is None:
            return None
        base = (info.context or {}).get("config_dir")
        path = value.expanduser()
        if not path.is_absolute() and base:  # relative to the config file's folder
            path = Path(base) / path
        if not path.is_file():
            raise ValueError(f"no such file: {path}")
        return path

    def context(self) -> ssl.SSLContext:
        """The server-side SSLContext; raises ssl.SSLError / OSError when the files do not load."""
        ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        ctx.minimum_version = ssl.TLSVersion[self.minimum_version]
        ctx.load_cert_chain(self.cert, self.key)
        if self.client_ca is not None:
            ctx.load_verify_locations(cafile=self.client_ca)
            ctx.verify_mode = ssl.CERT_REQUIRED if self.client_cert else ssl.CERT_OPTIONAL
        return ctx
