"""TLS files and listeners: :data:`ConfigFile`, the type of every certificate, key and CA bundle a
config names; :class:`ServerTls`, the gateway's own listeners (a certificate and key, client
certificates optional).

A file a config names is found relative to the config's folder and refused at load unless it is
a regular file: TLS libraries read these files whole, synchronously, when a connection is set up,
and a device (``/dev/zero``) feeds them forever while a FIFO blocks them until a writer comes, in
the event loop's thread, where no signal handler can run any more. So the check is made when the
config is loaded, with the file's position in the YAML, not when the first connection is tried.
"""

from __future__ import annotations

import ssl
import stat
from pathlib import Path
from typing import Annotated

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationInfo

__all__ = ["ConfigFile", "ServerTls", "config_file"]


def config_file(value: Path, info: ValidationInfo) -> Path:
    """``value`` made absolute against the config's folder (the loader's ``config_dir`` context;
    ``~`` expanded), after checking that it is a regular file; ValueError otherwise."""
    path = value.expanduser()
    base = (info.context or {}).get("config_dir")
    if not path.is_absolute() and base:
        path = Path(base) / path
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        raise ValueError(f"no such file: {path}") from None
    except OSError as exc:
        raise ValueError(f"cannot read {path}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(mode):
        raise ValueError(f"not a regular file: {path} (a device or a FIFO would block the gateway when read)")
    return path


ConfigFile = Annotated[Path, AfterValidator(config_file)]
"""A config field naming a file (see the module docstring): ``ca_file: ConfigFile | None = None``."""


class ServerTls(BaseModel):
    """Serve HTTPS with a certificate and key; with ``client_ca``, clients present certificates (mutual TLS).

    Relative paths are relative to the config file's folder.
    """

    model_config = ConfigDict(extra="forbid")

    cert: ConfigFile = Field(..., description="Server certificate chain (PEM).")
    key: ConfigFile = Field(..., description="Its private key (PEM, unencrypted: the file's permissions protect it).")
    client_ca: ConfigFile | None = Field(None, description="CA bundle (PEM) of the client certificates to accept.")
    client_cert: bool = Field(
        True,
        description="With client_ca: require a client certificate (false: verify "
        "one when offered, accept clients without).",
    )
    minimum_version: str = Field("TLSv1_2", pattern=r"^TLSv1_[23]$", description="TLSv1_2 or TLSv1_3.")

    def context(self) -> ssl.SSLContext:
        """The server-side SSLContext; raises OSError naming the file when one does not load
        (OpenSSL's own message, "[SSL] PEM lib", names none)."""
        ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        ctx.minimum_version = ssl.TLSVersion[self.minimum_version]
        try:
            ctx.load_cert_chain(self.cert, self.key)
        except (ssl.SSLError, OSError) as exc:
            raise OSError(f"cannot load the certificate {self.cert} with its key {self.key}: {exc}") from exc
        if self.client_ca is not None:
            try:
                ctx.load_verify_locations(cafile=self.client_ca)
            except (ssl.SSLError, OSError) as exc:
                raise OSError(f"cannot load the client CA bundle {self.client_ca}: {exc}") from exc
            ctx.verify_mode = ssl.CERT_REQUIRED if self.client_cert else ssl.CERT_OPTIONAL
        return ctx
