"""Who may reach the API: whether a bind address is loopback, and whether a token is
worth 32 random bytes (what :meth:`service.settings.Settings.check_bind` asks before
the server listens beyond loopback). Imports only the standard library."""

from __future__ import annotations

import ipaddress

__all__ = ["MAKE_TOKEN", "is_loopback", "token_weakness"]


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


# At least 32 random bytes: 64 hex digits (4 bits each) or 43 base64 characters (6 bits).
_HEX = frozenset("0123456789abcdefABCDEF")
_BASE64 = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789-_+/=")
MAKE_TOKEN = 'python3 -c "import secrets; print(secrets.token_urlsafe(32))"'


def token_weakness(token: str) -> str | None:
    """Why ``token`` is not worth 32 random bytes, or None. The rule: 64 or more hex
    digits, or 43 or more base64 (or url-safe base64) characters, at least 10 of them
    different (which any random token has; "aaaa…" has not)."""
    chars = set(token)
    needed = 64 if chars <= _HEX else 43
    if not chars <= _BASE64:
        problem = "it has characters other than base64 (A-Z a-z 0-9 - _ + / =)"
    elif len(token) < needed:
        problem = f"it has {len(token)} characters, fewer than {needed}"
    elif len(chars) < 10:
        problem = f"it repeats {len(chars)} different characters"
    else:
        return None
    return (
        f"{problem}; use 32 random bytes: 64 or more hex digits or 43 or more base64 "
        f"characters, e.g. from {MAKE_TOKEN}"
    )
