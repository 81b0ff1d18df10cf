"""Where the server is, and how to reach it: as the CLI reads it."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from ._errors import InvalidArgument

DEFAULT_ADDRESS = "127.0.0.1:50051"


@dataclass(frozen=True)
class Target:
    """A parsed address: ``host:port`` for grpc, and whether to use TLS."""

    host_port: str
    tls: bool
    token: str | None
    tls_ca_pem: bytes | None


def resolve(address: str | None, token: str | None, tls_ca: str | os.PathLike[str] | None) -> Target:
    """``address`` (default ``BELLOWS_SERVER``, then 127.0.0.1:50051) as
    ``host:port``, ``http://host:port`` or ``https://host:port``; the scheme
    chooses TLS. ``token`` defaults to ``BELLOWS_TOKEN``, ``tls_ca`` (a PEM
    file) to ``BELLOWS_TLS_CA``; a CA without a scheme means https."""
    address = address or os.environ.get("BELLOWS_SERVER") or DEFAULT_ADDRESS
    token = token if token is not None else os.environ.get("BELLOWS_TOKEN") or None
    ca = tls_ca if tls_ca is not None else os.environ.get("BELLOWS_TLS_CA") or None
    scheme, sep, rest = address.partition("://")
    if not sep:
        scheme, rest = ("https" if ca else "http"), address
    if scheme not in ("http", "https"):
        raise InvalidArgument(f"server address {address!r}: the scheme must be http or https", "INVALID_ARGUMENT")
    rest = rest.rstrip("/")
    if not rest or "/" in rest:
        raise InvalidArgument(f"server address {address!r}: expected host:port", "INVALID_ARGUMENT")
    if ":" not in rest.rsplit("]", 1)[-1]:
        raise InvalidArgument(f"server address {address!r}: no port", "INVALID_ARGUMENT")
    if token is not None and not token.isascii():
        raise InvalidArgument("the token must be printable ASCII", "INVALID_ARGUMENT")
    pem = None
    if scheme == "https" and ca is not None:
        try:
            pem = Path(ca).read_bytes()
        except OSError as e:
            raise InvalidArgument(f"reading the CA certificate {ca}: {e}", "INVALID_ARGUMENT") from e
    return Target(rest, scheme == "https", token, pem)


def metadata(t: Target) -> tuple[tuple[str, str], ...]:
    """The call metadata: the bearer token, when there is one."""
    return (("authorization", f"Bearer {t.token}"),) if t.token else ()


# Messages of a columnar ReadRun are about 0.8 MB and exports arrive in
# 1 MiB pieces; the default 4 MB receive limit is kept with room to spare.
CHANNEL_OPTIONS: list[tuple[str, int]] = [
    ("grpc.max_receive_message_length", 16 * 1024 * 1024),
    ("grpc.keepalive_time_ms", 30_000),
]
