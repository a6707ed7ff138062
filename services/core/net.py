"""The webhook URL guard's pure part: which URLs may be called back, and which resolved addresses
are refused (loopback, link-local, private, CGNAT, multicast, reserved, and the IPv6 forms that
embed such an IPv4 address). Resolution itself (DNS) happens at the edges."""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass
from urllib.parse import urlsplit

from services.core.errors import InvalidInput

IPAddress = ipaddress.IPv4Address | ipaddress.IPv6Address

# Checked in order; the first match names the reason. Anything else that is not globally
# routable (documentation, benchmarking, 6to4 relay anycast, ...) is "reserved".
_REFUSED_NETWORKS: tuple[tuple[ipaddress.IPv4Network | ipaddress.IPv6Network, str], ...] = tuple(
    (ipaddress.ip_network(net), reason)
    for net, reason in (
        ("0.0.0.0/8", "unspecified"),
        ("127.0.0.0/8", "loopback"),
        ("10.0.0.0/8", "private"),
        ("172.16.0.0/12", "private"),
        ("192.168.0.0/16", "private"),
        ("100.64.0.0/10", "carrier-grade NAT"),
        ("169.254.0.0/16", "link-local"),
        ("224.0.0.0/4", "multicast"),
        ("240.0.0.0/4", "reserved"),
        ("::/128", "unspecified"),
        ("::1/128", "loopback"),
        ("fc00::/7", "private"),
        ("fe80::/10", "link-local"),
        ("fec0::/10", "site-local"),
        ("ff00::/8", "multicast"),
    )
)
# IPv6 prefixes that carry an IPv4 address in their last 32 bits (NAT64 well-known prefix and
# the deprecated IPv4-compatible form): the embedded address is what a translator connects to.
_EMBEDS_IPV4_LOW32 = (ipaddress.ip_network("64:ff9b::/96"), ipaddress.ip_network("::/96"))

ALLOWED_SCHEMES = ("http", "https")


@dataclass(frozen=True)
class CallbackUrl:
    """A parsed http(s) URL: the host to resolve (a name or an IP literal) and the port."""

    url: str
    scheme: str
    host: str
    port: int


def parse_callback_url(url: str) -> CallbackUrl:
    """Raises InvalidInput unless `url` is an absolute http or https URL with a host."""
    try:
        parts = urlsplit(url.strip())
        port = parts.port
    except ValueError as exc:
        raise InvalidInput(f"webhook url is not a valid URL: {exc}") from exc
    if parts.scheme.lower() not in ALLOWED_SCHEMES:
        raise InvalidInput(f"webhook url must be http or https, not {parts.scheme or 'empty'!r}")
    if not parts.hostname:
        raise InvalidInput("webhook url has no host")
    if parts.username or parts.password:
        raise InvalidInput("webhook url must not carry credentials")
    scheme = parts.scheme.lower()
    return CallbackUrl(
        url.strip(), scheme, parts.hostname, port or (443 if scheme == "https" else 80)
    )


def refusal_reason(address: IPAddress) -> str | None:
    """Why a callback to `address` is refused ("loopback", "private", ...), or None when it is a
    globally routable unicast address. IPv4-mapped, NAT64 and 6to4 IPv6 addresses are judged by
    the IPv4 address they carry."""
    if isinstance(address, ipaddress.IPv6Address):
        embedded = address.ipv4_mapped or address.sixtofour
        if embedded is None and address != ipaddress.IPv6Address("::1"):
            for prefix in _EMBEDS_IPV4_LOW32:
                if address in prefix and address != ipaddress.IPv6Address("::"):
                    embedded = ipaddress.IPv4Address(int(address) & 0xFFFFFFFF)
        if embedded is not None:
            inner = refusal_reason(embedded)
            return f"{inner}, embedded in {address}" if inner else None
    for network, reason in _REFUSED_NETWORKS:
        if address in network:
            return reason
    if not address.is_global:
        return "reserved"
    return None


class PrivateAddress(InvalidInput):
    """A webhook URL resolves to an address that callbacks may not reach (maps to 422)."""

    def __init__(self, host: str, address: str, reason: str) -> None:
        super().__init__(
            f"webhook url host {host} resolves to a private address ({address}: {reason}); "
            "the operator can allow such targets with DREAM_WEBHOOK_ALLOW_PRIVATE=true"
        )
        self.address = address


def checked_addresses(host: str, addresses: list[str], *, allow_private: bool) -> list[str]:
    """The addresses a connection may go to, after checking every address `host` resolved to:
    one refused address refuses the host (a name with a public and a private record must not
    reach either by chance). Raises PrivateAddress, or InvalidInput when nothing resolved."""
    checked = []
    for text in addresses:
        address = ipaddress.ip_address(text.split("%", 1)[0])  # drop an IPv6 zone id
        reason = refusal_reason(address)
        if reason and not allow_private:
            raise PrivateAddress(host, str(address), reason)
        checked.append(str(address))
    if not checked:
        raise InvalidInput(f"webhook url host {host} does not resolve")
    return list(dict.fromkeys(checked))
