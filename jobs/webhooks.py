"""Webhooks: a job's terminal status POSTed to its ``notify_url``, the Standard
Webhooks way (https://www.standardwebhooks.com), at least once.

* Signing: ``webhook-id`` (the outbox row's id, the same on every attempt),
  ``webhook-timestamp`` (the attempt's Unix time) and ``webhook-signature:
  v1,<base64 HMAC-SHA256(key, f"{id}.{timestamp}.{body}")>``, the key being the
  base64 after ``whsec_`` in the ``webhook_secret`` setting (:func:`sign`,
  :func:`verify`; checked against the spec's published test vector in the tests).
* Where to: :func:`check_url` at submit refuses a scheme outside
  ``webhook_allowed_schemes`` and a host that is, or resolves to, an address that is
  not public (loopback, private, link-local, ...) unless ``webhook_allowed_hosts``
  names it. Each attempt resolves the host again and connects to a checked address
  itself (the name kept for ``Host`` and TLS), so a DNS answer that changes after
  the check cannot point a delivery into the server's own network. Redirects are
  not followed; proxies from the environment are not used.
* Retries: :class:`Deliverer` (a thread of the API process, ``brass serve``) takes
  due rows from :mod:`jobs.outbox`; a 2xx acknowledges, anything else is retried
  after ``webhook_backoff_seconds`` doubling up to ``webhook_max_backoff_seconds``,
  until ``webhook_deadline_seconds`` after the job finished. The outbox is in the job
  store, so deliveries survive a restart (and a SIGKILL mid-attempt: the row is due
  again once the attempt's hold passes).
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import hmac
import ipaddress
import json
import logging
import socket
import threading
import time
from collections.abc import Callable, Sequence
from datetime import timedelta
from urllib.parse import urlsplit, urlunsplit

import httpx

from jobs import outbox
from jobs.db import Database

__all__ = ["Deliverer", "check_url", "permitted_addresses", "secret_key", "sign", "verify"]

log = logging.getLogger("brass.webhooks")

# Percent-encoded (up to 12 characters a code point), it still fits the request line
# within max_header_bytes (16384 by default).
MAX_URL_LENGTH = 1024
_PREFIX = "whsec_"
Resolver = Callable[[str, int], list[str]]


def secret_key(secret: str) -> bytes:
    """The HMAC key of a ``whsec_``-prefixed base64 secret; ValueError saying the fix."""
    fix = (
        "set BRASS_WEBHOOK_SECRET to 'whsec_' and the base64 of 24 to 64 random bytes, e.g. "
        """python3 -c "import base64, secrets; print('whsec_' + """
        """base64.b64encode(secrets.token_bytes(32)).decode())\""""
    )
    if not secret.startswith(_PREFIX):
        raise ValueError(f"webhook_secret does not start with {_PREFIX!r}: {fix}")
    try:
        key = base64.b64decode(secret[len(_PREFIX) :], validate=True)
    except binascii.Error:
        raise ValueError(f"webhook_secret is not base64 after {_PREFIX!r}: {fix}") from None
    if not 24 <= len(key) <= 64:
        raise ValueError(f"webhook_secret holds {len(key)} bytes: {fix}")
    return key


def sign(secret: str, msg_id: str, timestamp: int, body: str) -> str:
    """The ``webhook-signature`` header of ``body`` sent as ``msg_id`` at ``timestamp``."""
    mac = hmac.new(secret_key(secret), f"{msg_id}.{timestamp}.{body}".encode(), hashlib.sha256)
    return "v1," + base64.b64encode(mac.digest()).decode()


def verify(
    secret: str, msg_id: str, timestamp: int, body: str, header: str, *, tolerance: float = 300
) -> bool:
    """Does ``header`` (space-separated ``v1,<sig>`` entries) hold the signature, and is
    ``timestamp`` within ``tolerance`` seconds of now? (What a receiver does.)"""
    if abs(time.time() - int(timestamp)) > tolerance:
        return False
    expected = sign(secret, msg_id, timestamp, body)
    return any(hmac.compare_digest(expected, given) for given in header.split())


def _networks(allowed: Sequence[str]):
    names, nets = set(), []
    for entry in allowed:
        try:
            nets.append(ipaddress.ip_network(entry, strict=False))
        except ValueError:
            names.add(entry.lower().rstrip("."))
    return names, nets


def _public(ip) -> bool:
    if ip.version == 6 and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    return ip.is_global and not ip.is_multicast


def _resolve(host: str, port: int) -> list[str]:
    infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    return list(dict.fromkeys(info[4][0] for info in infos))


def permitted_addresses(
    host: str, port: int, allowed_hosts: Sequence[str], resolve: Resolver = _resolve
) -> list[str]:
    """The addresses of ``host`` a delivery may connect to: all of them if the
    allow-list names the host, else those that are public or in an allowed network.
    ValueError (naming the address and the setting) when one is not: a name that
    resolves to a private address as well as a public one is refused whole."""
    names, nets = _networks(allowed_hosts)
    try:
        addresses = resolve(host, port)
    except OSError as exc:
        raise ValueError(f"notify_url: cannot resolve {host!r} ({exc})") from None
    if host.lower().rstrip(".") in names:
        return addresses
    for address in addresses:
        ip = ipaddress.ip_address(address.split("%", 1)[0])
        if not (_public(ip) or any(ip in net for net in nets)):
            raise ValueError(
                f"notify_url: {host!r} is {address}, not a public address; a server's own "
                "network is reached only when the webhook_allowed_hosts setting names it"
            )
    return addresses


def _split(url: str, schemes: Sequence[str]):
    if len(url) > MAX_URL_LENGTH:
        raise ValueError(f"notify_url: longer than {MAX_URL_LENGTH} characters")
    parts = urlsplit(url)
    scheme = parts.scheme.lower()
    if scheme not in {s.lower() for s in schemes}:
        raise ValueError(
            f"notify_url: the scheme {parts.scheme!r} is not allowed: use "
            f"{' or '.join(schemes)} (the webhook_allowed_schemes setting)"
        )
    if not parts.hostname:
        raise ValueError("notify_url: no host; give an absolute URL like https://host/path")
    if parts.username is not None or parts.password is not None:
        raise ValueError("notify_url: credentials in the URL are not accepted")
    try:
        port = parts.port or (443 if scheme == "https" else 80)
    except ValueError:
        raise ValueError("notify_url: the port is not a number from 0 to 65535") from None
    return parts, scheme, parts.hostname, port


def check_url(
    url: str,
    *,
    schemes: Sequence[str],
    allowed_hosts: Sequence[str],
    resolve: Resolver = _resolve,
) -> str:
    """``url`` if a webhook may go there (see the module's doc); ValueError naming
    the problem and the setting otherwise. Resolves the host (blocking)."""
    _parts, _scheme, host, port = _split(url, schemes)
    permitted_addresses(host, port, allowed_hosts, resolve)
    return url


class Deliverer:
    """Delivers the outbox, in a thread (:meth:`start`) or a call at a time
    (:meth:`run_once`). ``wake`` (a ``threading.Event``) is set when a delivery may
    have been queued (jobs.events.EventHub sets it); it looks every second anyway."""

    def __init__(
        self,
        db: Database,
        *,
        secret: str,
        schemes: Sequence[str],
        allowed_hosts: Sequence[str],
        deadline_seconds: float,
        backoff_seconds: float,
        max_backoff_seconds: float,
        timeout_seconds: float,
        wake: threading.Event | None = None,
        resolve: Resolver = _resolve,
        scrub: Callable[[str], str] | None = None,
    ):
        secret_key(secret)
        self.db, self.secret = db, secret
        self.schemes, self.allowed_hosts, self.resolve = schemes, allowed_hosts, resolve
        self.deadline = timedelta(seconds=deadline_seconds)
        self.backoff, self.max_backoff = backoff_seconds, max_backoff_seconds
        self.timeout = timeout_seconds
        self.scrub = scrub  # applied to the job's error (the same text on every attempt)
        self.wake = wake or threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._http = httpx.Client(follow_redirects=False, trust_env=False, timeout=timeout_seconds)

    def run_once(self) -> int:
        """One attempt at each delivery due now; how many were tried."""
        due = outbox.claim_due(self.db, hold_seconds=2 * self.timeout + 5)
        for delivery in due:
            self.deliver(delivery)
        return len(due)

    def deliver(self, d: outbox.Delivery) -> None:
        with self.db.read() as conn:
            now = outbox.db_clock(conn)
        if now > d.created_at + self.deadline:
            outbox.give_up(self.db, d.id, f"deadline passed after {d.attempts - 1} attempt(s)")
            log.warning("webhook %s for job %s: gave up (deadline)", d.id, d.job_id)
            return
        try:
            status = self._post(d)
            error = None if 200 <= status < 300 else f"HTTP {status}"
        except (httpx.HTTPError, ValueError, OSError) as exc:
            error = f"{type(exc).__name__}: {exc}"
        if error is None:
            outbox.delivered(self.db, d.id)
            return
        delay = min(self.max_backoff, self.backoff * 2.0 ** min(d.attempts - 1, 30))
        remaining = (d.created_at + self.deadline - now).total_seconds()
        log.info("webhook %s attempt %d: %s; next in %.1f s", d.id, d.attempts, error, delay)
        outbox.retry_at(self.db, d.id, max(0.0, min(delay, remaining)), error)

    def _post(self, d: outbox.Delivery) -> int:
        parts, scheme, host, port = _split(d.url, self.schemes)
        address = permitted_addresses(host, port, self.allowed_hosts, self.resolve)[0]
        netloc = f"[{address}]:{port}" if ":" in address else f"{address}:{port}"
        pinned = urlunsplit((scheme, netloc, parts.path or "/", parts.query, ""))
        body = self._body(d)
        timestamp = int(time.time())
        headers = {
            "Host": parts.netloc.rpartition("@")[2],
            "Content-Type": "application/json",
            "User-Agent": "brass-webhooks/0.1.0",
            "webhook-id": d.id,
            "webhook-timestamp": str(timestamp),
            "webhook-signature": sign(self.secret, d.id, timestamp, body),
        }
        extensions = {"sni_hostname": host} if scheme == "https" else {}
        response = self._http.post(
            pinned, content=body.encode(), headers=headers, extensions=extensions
        )
        return response.status_code

    def _body(self, d: outbox.Delivery) -> str:
        doc = json.loads(d.body)
        if self.scrub is None or not doc["data"].get("error"):
            return d.body
        doc["data"]["error"] = self.scrub(doc["data"]["error"])
        return json.dumps(doc, separators=(",", ":"), sort_keys=True)

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="brass-webhooks", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                busy = self.run_once()
            except Exception:  # the store is down, say: try again next time
                log.exception("webhook delivery failed")
                busy = 0
            if not busy:
                self.wake.wait(1.0)
                self.wake.clear()

    def close(self) -> None:
        self._stop.set()
        self.wake.set()
        if self._thread is not None:
            self._thread.join(timeout=self.timeout + 5)
            self._thread = None
        self._http.close()
