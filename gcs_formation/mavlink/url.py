"""Link URLs: one string names a transport, parsed once into a typed :class:`LinkSpec`.

Accepted forms (``HOST`` may be a name, an IPv4 address or ``[IPv6]``; ports are 0..65535, 0
meaning "any free port", which tests use):

==============================================  ==========================================
URL                                             meaning
==============================================  ==========================================
``udpin://HOST:PORT``                           listen for UDP datagrams on HOST:PORT
``udp://HOST:PORT``, ``udp://:PORT``            MAVSDK spelling of ``udpin`` (empty host = 0.0.0.0)
``udpout://HOST:PORT``                          send UDP datagrams to HOST:PORT (we speak first)
``tcp://HOST:PORT``, ``tcpout://HOST:PORT``     TCP client, reconnects with backoff
``tcpin://HOST:PORT``                           TCP server, every accepted connection is a peer
``serial:///dev/ttyX?baud=N``                   serial port, raw 8N1, N baud (default 57600)
``serial:///dev/ttyX:N``                        MAVSDK spelling of the same
``serial_flowcontrol:///dev/ttyX:N``            MAVSDK: the same with RTS/CTS flow control
==============================================  ==========================================

MAVSDK defaults are kept where MAVSDK has them: ``udp://`` alone listens on 0.0.0.0:14540 and
``tcp://`` alone connects to 127.0.0.1:5760. Anything else raises :class:`UrlError` naming the URL
and what was expected.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal
from urllib.parse import parse_qs

from gcs_formation.errors import UrlError

LinkKind = Literal["udpin", "udpout", "tcp", "tcpin", "serial"]

#: What a user can write before ``://`` and the transport it selects.
SCHEMES: dict[str, LinkKind] = {
    "udpin": "udpin",
    "udp": "udpin",  # MAVSDK: udp:// always binds (listens)
    "udpout": "udpout",
    "tcp": "tcp",
    "tcpout": "tcp",  # MAVSDK 2 spelling of a TCP client
    "tcpin": "tcpin",
    "serial": "serial",
    "serial_flowcontrol": "serial",
}

#: Baud rates a POSIX termios can set (the ones radios and autopilots use).
BAUD_RATES = (
    1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 576000,
    921600, 1000000, 1152000, 1500000, 2000000, 3000000,
)

DEFAULT_BAUD = 57600
_EXPECTED = (
    "expected udpin://HOST:PORT, udpout://HOST:PORT, udp://[HOST]:PORT, tcp://HOST:PORT, "
    "tcpin://HOST:PORT or serial:///dev/DEVICE?baud=N"
)


@dataclass(frozen=True, kw_only=True)
class LinkSpec:
    """A parsed link URL.

    ``host``/``port`` are set for network kinds (for ``udpin``/``tcpin`` the local address to bind,
    for ``udpout``/``tcp`` the remote one); ``device``/``baud``/``flow_control`` for serial.
    ``url`` is the text the user wrote, kept for error messages.
    """

    url: str
    kind: LinkKind
    host: str | None = None
    port: int | None = None
    device: str | None = None
    baud: int | None = None
    flow_control: bool = False

    @property
    def listens(self) -> bool:
        """True when the remote end must speak first (we learn peers from what arrives)."""
        return self.kind in ("udpin", "tcpin")

    def __str__(self) -> str:
        return self.url


def _fail(url: str, why: str) -> UrlError:
    return UrlError(f"bad link URL {url!r}: {why}; {_EXPECTED}")


_HOSTPORT = re.compile(
    r"^(?:\[(?P<v6>[0-9A-Fa-f:.]+)\]|(?P<host>[^:\[\]/?#@]*))(?::(?P<port>[^:]*))?$")


def _host_port(url: str, rest: str, kind: LinkKind, scheme: str) -> tuple[str, int]:
    if rest.endswith("/"):
        rest = rest[:-1]
    m = _HOSTPORT.match(rest)
    if m is None:
        raise _fail(url, f"cannot read HOST:PORT from {rest!r}")
    host = m.group("v6") or m.group("host") or ""
    port_text = m.group("port")
    if port_text is None or port_text == "":
        # MAVSDK's defaults for its own spellings; our explicit forms need a port.
        if scheme == "udp":
            port_text = "14540"
        elif scheme == "tcp" and host == "":
            port_text = "5760"
        else:
            raise _fail(url, "missing port")
    if not port_text.isdigit():
        raise _fail(url, f"port {port_text!r} is not a number")
    port = int(port_text)
    if port > 65535:
        raise _fail(url, f"port {port} is out of range 0..65535")
    if host == "":
        if kind in ("udpin", "tcpin"):
            host = "0.0.0.0"
        elif scheme == "tcp":
            host = "127.0.0.1"
        else:
            raise _fail(url, "missing host to send to")
    if kind in ("udpout", "tcp") and port == 0:
        raise _fail(url, "a remote port cannot be 0")
    return host, port


def _serial(url: str, rest: str, flow: bool) -> LinkSpec:
    path, _, query = rest.partition("?")
    baud: int | None = None
    if query:
        params = parse_qs(query, keep_blank_values=True)
        unknown = set(params) - {"baud"}
        if unknown:
            raise _fail(url, f"unknown serial option(s) {', '.join(sorted(unknown))} (only baud=N)")
        text = params["baud"][-1]
        if not text.isdigit():
            raise _fail(url, f"baud {text!r} is not a number")
        baud = int(text)
    # MAVSDK: serial:///dev/ttyUSB0:57600
    m = re.match(r"^(?P<dev>.*?):(?P<baud>\d+)$", path)
    if m:
        if baud is not None:
            raise _fail(url, "baud given twice")
        path, baud = m.group("dev"), int(m.group("baud"))
    if not path.startswith("/") or path == "/":
        raise _fail(url, f"serial device {path!r} must be an absolute path such as /dev/ttyUSB0")
    baud = DEFAULT_BAUD if baud is None else baud
    if baud not in BAUD_RATES:
        raise _fail(url, f"unsupported baud rate {baud} (one of {', '.join(map(str, BAUD_RATES))})")
    return LinkSpec(url=url, kind="serial", device=path, baud=baud, flow_control=flow)


def parse_url(url: str) -> LinkSpec:
    """Parse a link URL into a :class:`LinkSpec`; raises :class:`UrlError` naming the URL.

    Pure (no I/O): a serial device is not checked for existence until the link opens.
    """
    if not isinstance(url, str):
        raise UrlError(f"bad link URL {url!r}: not a string; {_EXPECTED}")
    text = url.strip()
    scheme, sep, rest = text.partition("://")
    if not sep:
        raise _fail(url, "no scheme (missing '://')")
    scheme_l = scheme.lower()
    kind = SCHEMES.get(scheme_l)
    if kind is None:
        raise _fail(url, f"unknown scheme {scheme!r}")
    if kind == "serial":
        return _serial(url, rest, flow=scheme_l == "serial_flowcontrol")
    if "?" in rest or "#" in rest or "@" in rest:
        raise _fail(url, "network URLs take no options")
    host, port = _host_port(url, rest, kind, scheme_l)
    return LinkSpec(url=url, kind=kind, host=host, port=port)
