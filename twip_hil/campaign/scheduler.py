"""The Dask scheduler of ``sweep --scheduler``: its address, a check that the peer is one, and
the client, none of which may take longer than CONNECT_TIMEOUT_S to fail.

distributed bounds its TCP connection attempts but not the handshake after them: a peer that
accepts and then stays silent (an HTTP server waiting for a request line) holds a Client
forever, a peer that answers with anything else has its first bytes read as a frame length
(an allocation of exabytes), and a Client that failed to start is closed only when it is
garbage collected, after twice its timeout, with a traceback. So the peer is first asked who
it is over one comm, under one deadline; only a peer that answers as a Dask scheduler gets a
Client.
"""

from __future__ import annotations

import asyncio
import logging
import re
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from twip_hil.campaign.store import INSTALL_HINT
from twip_hil.errors import UsageError

CONNECT_TIMEOUT_S = 5.0
FORMS = "tcp://HOST:PORT, tls://HOST:PORT or HOST:PORT"
_ADDRESS = re.compile(
    r"(?:(?P<scheme>tcp|tls)://)?(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(?P<port>[0-9]{1,5})"
)


class SchedulerError(UsageError):
    """The scheduler cannot be had: a malformed address, no answer, or not a scheduler."""


def normalize(address: str) -> str:
    """``address`` with its scheme (tcp unless tls), or SchedulerError if it has none of
    the forms Dask's schedulers listen on."""
    found = _ADDRESS.fullmatch(address.strip())
    if found is None or not 1 <= int(found["port"]) <= 65535:
        raise SchedulerError(f"--scheduler {address!r}: expected {FORMS} (port 1..65535)")
    return f"{found['scheme'] or 'tcp'}://{found['host']}:{int(found['port'])}"


@contextmanager
def client(address: str) -> Iterator[Any]:
    """A Client of the scheduler at ``address`` (normalized), with at least one worker."""
    try:
        from distributed import Client
        from distributed.security import Security
    except ImportError:
        raise SchedulerError(f"--scheduler needs dask.distributed: {INSTALL_HINT}") from None
    timeout_s = CONNECT_TIMEOUT_S
    security = Security()
    connection_args = security.get_connection_args("client")
    if address.startswith("tls://") and connection_args.get("ssl_context") is None:
        raise SchedulerError(
            f"--scheduler {address}: tls:// needs the client's certificate in the Dask "
            "configuration (distributed.comm.tls.ca-file, .client.cert, .client.key)"
        )
    probe(address, timeout_s, connection_args)
    try:
        dask_client = Client(address, timeout=timeout_s, security=security, set_as_default=False)
    except (OSError, TimeoutError) as exc:  # the scheduler went away since it answered
        raise SchedulerError(
            f"--scheduler {address}: the scheduler answered, then the client could not "
            f"connect within {timeout_s:g} s{_reason(exc)}"
        ) from None
    try:
        if not dask_client.scheduler_info()["workers"]:
            dask_client.wait_for_workers(1, timeout=timeout_s)
    except TimeoutError:
        dask_client.close()
        raise SchedulerError(
            f"--scheduler {address}: the scheduler has no workers ({timeout_s:g} s waited)"
        ) from None
    try:
        yield dask_client
    finally:
        dask_client.close()


def probe(address: str, timeout_s: float, connection_args: dict[str, Any]) -> None:
    """SchedulerError unless the peer at ``address`` answers, within ``timeout_s`` in all,
    as a Dask scheduler."""
    from distributed.comm import connect  # imported before the clock starts: it takes a second

    quiet = logging.getLogger("distributed")
    level = quiet.level
    quiet.setLevel(logging.CRITICAL + 1)  # what went wrong is said once, below
    try:
        reply = asyncio.run(
            asyncio.wait_for(_identity(connect, address, timeout_s, connection_args), timeout_s)
        )
    except TimeoutError:
        raise SchedulerError(
            f"--scheduler {address}: no Dask scheduler answered within {timeout_s:g} s"
        ) from None
    except OSError as exc:  # refused, unreachable, closed mid-handshake; also TLS
        raise SchedulerError(
            f"--scheduler {address}: no Dask scheduler answered within {timeout_s:g} s"
            f"{_reason(exc)}"
        ) from None
    except Exception:  # its bytes are not Dask's protocol (read as a frame length, say)
        raise SchedulerError(
            f"--scheduler {address}: the peer is not a Dask scheduler (its answer is not "
            "Dask's protocol)"
        ) from None
    finally:
        quiet.setLevel(level)
    kind = reply.get("type") if isinstance(reply, dict) else None
    if kind != "Scheduler":
        shown = f"a Dask {kind}" if isinstance(kind, str) else "something else"
        raise SchedulerError(f"--scheduler {address}: the peer is {shown}, not a Dask scheduler")


async def _identity(
    connect: Any, address: str, timeout_s: float, connection_args: dict[str, Any]
) -> Any:
    """The peer's answer to Dask's ``identity`` request, after the comm's handshake."""
    # Connection attempts stop a little before the deadline, to report why they failed.
    comm = await connect(address, timeout=0.8 * timeout_s, **connection_args)
    try:
        await comm.write({"op": "identity", "reply": True})
        return await comm.read()
    finally:
        comm.abort()


def _reason(exc: BaseException) -> str:
    """`` (why)`` for an OS-level error somewhere in the chain of ``exc`` (distributed's
    "timed out trying to connect" wraps the refused connection), else nothing."""
    link: BaseException | None = exc
    while link is not None:
        if isinstance(link, OSError) and link.strerror:
            return f" ({link.strerror})"
        link = link.__cause__ or link.__context__
    return ""
