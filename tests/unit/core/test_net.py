"""Unit tests of the webhook URL guard (services/core/net.py): every refused range, IPv6 and
the IPv6 forms that embed an IPv4 address, URL parsing, and a host with mixed records."""

from __future__ import annotations

import ipaddress

import pytest

from services.core.errors import InvalidInput
from services.core.net import (
    PrivateAddress,
    checked_addresses,
    parse_callback_url,
    refusal_reason,
)


@pytest.mark.parametrize(
    ("address", "reason"),
    [
        ("127.0.0.1", "loopback"),
        ("127.255.255.254", "loopback"),
        ("10.0.0.1", "private"),
        ("10.255.255.255", "private"),
        ("172.16.0.1", "private"),
        ("172.31.255.255", "private"),
        ("192.168.1.10", "private"),
        ("169.254.169.254", "link-local"),  # cloud metadata service
        ("100.64.0.1", "carrier-grade NAT"),
        ("100.127.255.255", "carrier-grade NAT"),
        ("0.0.0.0", "unspecified"),
        ("0.1.2.3", "unspecified"),
        ("224.0.0.1", "multicast"),
        ("239.255.255.250", "multicast"),
        ("240.0.0.1", "reserved"),
        ("255.255.255.255", "reserved"),
        ("192.0.2.1", "reserved"),  # documentation (TEST-NET-1): not globally routable
        ("198.18.0.1", "reserved"),  # benchmarking
        ("::1", "loopback"),
        ("::", "unspecified"),
        ("fc00::1", "private"),
        ("fd12:3456:789a::1", "private"),
        ("fe80::1", "link-local"),
        ("fec0::1", "site-local"),
        ("ff02::1", "multicast"),
        ("2001:db8::1", "reserved"),
    ],
)
def test_refused_ranges_name_their_reason(address, reason):
    assert refusal_reason(ipaddress.ip_address(address)) == reason


@pytest.mark.parametrize(
    ("address", "inner"),
    [
        ("::ffff:127.0.0.1", "loopback"),
        ("::ffff:10.1.2.3", "private"),
        ("::ffff:169.254.169.254", "link-local"),
        ("::ffff:100.64.1.1", "carrier-grade NAT"),
        ("64:ff9b::a00:1", "private"),  # NAT64 of 10.0.0.1
        ("64:ff9b::7f00:1", "loopback"),  # NAT64 of 127.0.0.1
        ("2002:c0a8:0101::1", "private"),  # 6to4 of 192.168.1.1
        ("::127.0.0.1", "loopback"),  # deprecated IPv4-compatible form
    ],
)
def test_ipv6_forms_of_refused_ipv4_addresses_are_refused(address, inner):
    reason = refusal_reason(ipaddress.ip_address(address))
    assert reason is not None and reason.startswith(inner) and "embedded in" in reason


@pytest.mark.parametrize(
    "address",
    ["93.184.215.14", "8.8.8.8", "1.1.1.1", "2606:4700:4700::1111", "::ffff:8.8.8.8"],
)
def test_public_addresses_pass(address):
    assert refusal_reason(ipaddress.ip_address(address)) is None


def test_a_host_with_one_private_record_among_public_ones_is_refused():
    with pytest.raises(PrivateAddress) as err:
        checked_addresses("mixed.example", ["8.8.8.8", "10.0.0.7"], allow_private=False)
    assert "resolves to a private address (10.0.0.7" in err.value.message
    assert "DREAM_WEBHOOK_ALLOW_PRIVATE" in err.value.message


def test_allow_private_lets_private_addresses_through_in_resolver_order():
    addresses = ["127.0.0.1", "::1", "127.0.0.1"]
    assert checked_addresses("localhost", addresses, allow_private=True) == ["127.0.0.1", "::1"]


def test_zone_ids_are_dropped_and_nothing_resolved_is_refused():
    with pytest.raises(PrivateAddress, match=r"\(fe80::1: link-local\)"):
        checked_addresses("h", ["fe80::1%eth0"], allow_private=False)
    with pytest.raises(InvalidInput, match="does not resolve"):
        checked_addresses("nowhere.invalid", [], allow_private=True)


@pytest.mark.parametrize(
    ("url", "message"),
    [
        ("ftp://example.com/x", "must be http or https"),
        ("file:///etc/passwd", "must be http or https"),
        ("example.com/hook", "must be http or https"),
        ("http:///nohost", "has no host"),
        ("https://user:pw@example.com/", "must not carry credentials"),
        ("http://example.com:99999/", "not a valid URL"),
    ],
)
def test_bad_urls_are_refused(url, message):
    with pytest.raises(InvalidInput, match=message):
        parse_callback_url(url)


def test_urls_parse_to_host_and_default_port():
    assert parse_callback_url("HTTPS://Example.COM/hook").port == 443
    parsed = parse_callback_url("http://[::1]:8080/x")
    assert (parsed.scheme, parsed.host, parsed.port) == ("http", "::1", 8080)
