"""Bearer-token authentication (a FastAPI dependency), token sources and the binding rule."""

from __future__ import annotations

import ipaddress
import os
import secrets
from pathlib import Path
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

TOKEN_ENV = "TEXTINPLACE_TOKEN"
bearer = HTTPBearer(auto_error=False, description="the service's token (--token-file or TEXTINPLACE_TOKEN)")


def read_token(token_file: Path | None) -> str | None:
    """The token from ``token_file`` (stripped), else from ``TEXTINPLACE_TOKEN``, else None.

    Raises:
        ValueError: the file is missing or empty.
    """
    if token_file is not None:
        if not token_file.is_file():
            raise ValueError(f"{token_file}: no such token file")
        token = token_file.read_text().strip()
        if not token:
            raise ValueError(f"{token_file}: the token file is empty; write the token into it")
        return token
    return os.environ.get(TOKEN_ENV, "").strip() or None


def check_binding(host: str, token: str | None) -> None:
    """Refuse to listen anywhere but loopback without a token.

    Raises:
        ValueError: a non-loopback ``host`` and no token.
    """
    if token is None and not is_loopback(host):
        raise ValueError(
            f"refusing to listen on {host} without a token: pass --token-file FILE or set {TOKEN_ENV} "
            "(or listen on 127.0.0.1)"
        )


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve anywhere
        return False


async def require_token(
    request: Request, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]
) -> None:
    """401 unless the request carries ``Authorization: Bearer <the service's token>`` (when one is set)."""
    token: str | None = request.app.state.token
    if token is None:
        return
    if credentials is None or not secrets.compare_digest(credentials.credentials.encode(), token.encode()):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "this service needs 'Authorization: Bearer <token>'",
            headers={"WWW-Authenticate": "Bearer"},
        )
