"""The tickets that open a tenant's zenoh bridge to its meeting pages (service/routes/browser.py)."""

from __future__ import annotations

from service.routes.browser import TICKET_LIFETIME_S, check_ticket, make_ticket

ADMIN = "an-admin-key-of-enough-length-for-the-tests"


def test_a_ticket_opens_its_tenants_bridge_only_and_only_for_its_lifetime() -> None:
    ticket, expiry = make_ticket(ADMIN, "acme", now=1000.0)
    assert expiry == 1000 + TICKET_LIFETIME_S
    assert check_ticket(ADMIN, ticket, "acme", now=1000.0) == 204
    assert check_ticket(ADMIN, ticket, "acme", now=expiry + 1) == 401  # expired
    assert check_ticket(ADMIN, ticket, "globex", now=1000.0) == 403  # another tenant's bridge
    assert check_ticket("another-admin-key-another-service-instance", ticket, "acme", now=1000.0) == 401
    tenant, at, signature = ticket.split(".")
    assert (
        check_ticket(ADMIN, f"{tenant}.{int(at) + 600}.{signature}", "acme", now=1000.0) == 401
    )  # lengthened
    assert check_ticket(ADMIN, f"globex.{at}.{signature}", "globex", now=1000.0) == 401  # renamed
    for garbage in ("", "acme", "acme.x.y", "acme.1.2.3", "acme.99999999999999.00"):
        assert check_ticket(ADMIN, garbage, "acme", now=1000.0) == 401
