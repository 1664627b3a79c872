"""Access control at the zenoh router: who may do what on which keys.

:func:`access_control` builds the ``access_control`` block of a router's config for a list of
tenants, secure by default (``default_permission: "deny"``). The router enforces it on every
client link (``../shared/reference/zenoh-notes.md`` section 2; a peer mesh cannot be enforced, so
encoders, decoders and the service are clients of trusted routers). Roles and what each may do,
per tenant ``T`` (keys of :mod:`proto.keys`):

=========  ===================================================================================
encoder    publish ``…/rooms/*/*/params``, ``fap`` and ``signature``, hold the ``presence``
           token, answer its ``info``, ``keyframe``, ``sign`` and ``hashes/**`` queries; query
           ``facecodec/T/models/**`` (its own model)
decoder    subscribe to and query ``facecodec/T/rooms/**`` (frames, presence, info, key frames),
           query ``facecodec/T/models/**``; it publishes nothing and answers nothing
service    answer ``facecodec/*/models/**`` (it serves every tenant), hold its liveliness token
           under ``facecodec/_service/*``
=========  ===================================================================================

Nothing else is allowed, so a client of tenant A can neither read, list nor query tenant B, a
decoder cannot forge frames or answer model queries, and the router's admin space (``@/**``) is
closed to every client. A client is identified by its user name (``transport/auth/usrpwd``:
``encoder-T``, ``decoder-T``, ``service``) or by its certificate's common name with mTLS
(``encoder.T``, ``decoder.T``, ``service``). Per-speaker authenticity (one encoder of T cannot
pose as another speaker of T) is the end-to-end protection's job, not the router's, so enrolling
a speaker needs no router change; a new tenant does (zenoh reads its ACL at start:
``docs/meeting.md``).

Pure: returns JSON-ready dicts.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from proto.keys import ROOT, check_name

__all__ = [
    "ROLES",
    "SPEAKER_RATES_HZ",
    "access_control",
    "router_config",
    "router_downsampling",
    "subject_names",
]

ROLES = ("encoder", "decoder", "service")


def subject_names(role: str, tenant: str | None = None, speaker: str | None = None) -> tuple[str, str]:
    """``(user name, certificate common name)`` of a client of ``role`` (of ``tenant``; an
    encoder with ``speaker``: that speaker's own credential)."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
    if role == "service":
        return "service", "service"
    if tenant is None:
        raise ValueError(f"a {role} belongs to a tenant")
    check_name(tenant, what="tenant")
    if speaker is not None:
        if role != "encoder":
            raise ValueError("only an encoder has a speaker's own credential")
        check_name(speaker, what="speaker")
        # A dot never appears in a name: tenant "acme-x" cannot collide with speaker x of acme.
        return f"{role}-{tenant}.{speaker}", f"{role}.{tenant}.{speaker}"
    return f"{role}-{tenant}", f"{role}.{tenant}"


def _rule(rule_id: str, flow: str, messages: Sequence[str], key_exprs: Sequence[str]) -> dict[str, Any]:
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": [flow],
        "messages": list(messages),
        "key_exprs": list(key_exprs),
    }


def _subjects(
    subject_id: str, role: str, tenant: str | None, speaker: str | None = None
) -> list[dict[str, Any]]:
    user, common_name = subject_names(role, tenant, speaker)
    return [
        {"id": f"{subject_id}-user", "usernames": [user]},
        {"id": f"{subject_id}-cert", "cert_common_names": [common_name]},
    ]


#: Every message type the ACL knows: what a router of the mesh may pass on for ``facecodec/**``.
_ALL_MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
)


def _encoder_rules(encoder: str, tenant: str, speaker: str) -> list[dict[str, Any]]:
    """What an encoder may do: under every speaker's keys (``speaker`` ``*``, the tenant's shared
    encoder credential) or under one speaker's only (a speaker's own credential)."""
    keys = f"{ROOT}/{tenant}/rooms/*/{speaker}"
    models = f"{ROOT}/{tenant}/models/**" if speaker == "*" else f"{ROOT}/{tenant}/models/{speaker}/**"
    leaves = ("params", "fap", "presence", "info", "keyframe", "signature", "sign", "hashes/**")
    return [
        _rule(
            f"{encoder}-in",
            "ingress",
            ["put", "delete", "liveliness_token", "declare_queryable", "reply"],
            [f"{keys}/{leaf}" for leaf in leaves],
        ),
        _rule(f"{encoder}-query", "ingress", ["query"], [models]),
        _rule(
            f"{encoder}-out",
            "egress",
            ["query", "reply"],
            [f"{keys}/info", f"{keys}/keyframe", f"{keys}/sign", f"{keys}/hashes/**", models],
        ),
        # The decoders' subscriptions reach the encoders: a zenoh client drops the puts of a
        # declared publisher that it believes nobody subscribes to (write-side filtering).
        _rule(
            f"{encoder}-interest",
            "egress",
            ["declare_subscriber"],
            [f"{keys}/params", f"{keys}/fap", f"{keys}/signature"],
        ),
    ]


def access_control(
    tenants: Sequence[str],
    *,
    router_common_names: Sequence[str] = ("router.local",),
    speakers: Sequence[str] = (),
    tenant_encoders: bool = True,
) -> dict[str, Any]:
    """The router's ``access_control`` block for ``tenants`` (module docstring); the other
    routers of a mesh, identified by their certificates' common names (mTLS: a router connecting
    out presents its certificate, the one it connects to is identified by its server
    certificate), may pass on anything under ``facecodec/**``.

    ``speakers`` (``"tenant/speaker"``): speakers with a credential of their own, ``encoder-T.S``
    (certificate ``encoder.T.S``), that may publish, hold tokens and answer queries only under
    that speaker's keys, and fetch only its models. ``tenant_encoders=False`` drops the tenant's
    shared ``encoder-T`` credential (the end of the migration to per-speaker credentials,
    ``docs/deploy.md``): then no encoder can publish as another speaker.

    Raises
    ------
    ValueError
        A tenant or speaker that is not a valid name, a speaker of another tenant, or no tenant.
    """
    if not tenants:
        raise ValueError("access control needs at least one tenant")
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    by_tenant: dict[str, list[str]] = {}
    for item in speakers:
        tenant, _, speaker = item.partition("/")
        check_name(tenant, what="tenant")
        check_name(speaker, what="speaker")
        if tenant not in tenants:
            raise ValueError(f"speaker {item}: tenant {tenant} is not one of the router's")
        by_tenant.setdefault(tenant, []).append(speaker)
    for tenant in sorted(set(tenants)):
        check_name(tenant, what="tenant")
        models = f"{ROOT}/{tenant}/models/**"
        rooms = f"{ROOT}/{tenant}/rooms/**"
        decoder = f"decoder-{tenant}"
        senders: list[tuple[str, str, str | None]] = (
            [(f"encoder-{tenant}", "*", None)] if tenant_encoders else []
        )
        senders += [(f"encoder-{tenant}.{s}", s, s) for s in sorted(set(by_tenant.get(tenant, ())))]
        for encoder, pattern, own in senders:
            rules += _encoder_rules(encoder, tenant, pattern)
            subjects += _subjects(encoder, "encoder", tenant, own)
            policies.append(
                {
                    "rules": [f"{encoder}-in", f"{encoder}-query", f"{encoder}-out", f"{encoder}-interest"],
                    "subjects": [f"{encoder}-user", f"{encoder}-cert"],
                }
            )
        rules += [
            _rule(
                f"{decoder}-in",
                "ingress",
                ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "query"],
                [rooms, models],
            ),
            _rule(
                f"{decoder}-out", "egress", ["put", "delete", "liveliness_token", "reply"], [rooms, models]
            ),
        ]
        subjects += _subjects(decoder, "decoder", tenant)
        policies.append(
            {"rules": [f"{decoder}-in", f"{decoder}-out"], "subjects": [f"{decoder}-user", f"{decoder}-cert"]}
        )
    rules += [
        _rule(
            "service-in",
            "ingress",
            ["declare_queryable", "reply", "liveliness_token"],
            [f"{ROOT}/*/models/**", f"{ROOT}/_service/*"],
        ),
        _rule("service-out", "egress", ["query"], [f"{ROOT}/*/models/**"]),
    ]
    subjects += _subjects("service", "service", None)
    policies.append({"rules": ["service-in", "service-out"], "subjects": ["service-user", "service-cert"]})
    if router_common_names:
        rules.append(
            {
                "id": "router-mesh",
                "permission": "allow",
                "flows": ["ingress", "egress"],
                "messages": list(_ALL_MESSAGES),
                "key_exprs": [f"{ROOT}/**"],
            }
        )
        subjects.append({"id": "router-cert", "cert_common_names": list(router_common_names)})
        policies.append({"rules": ["router-mesh"], "subjects": ["router-cert"]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


#: Admission limits of every router (zenoh's ``transport/unicast``), in :func:`router_config`
#: and ``facecodec-router``. zenoh's default of 100 handshakes in progress let an outsider's 100
#: half-open TCP connections (no bytes sent) stop every login, since the router closes any
#: connection beyond them at once: 2048 hold 1,000 such connections with room for logins
#: (``tests/transport/test_router_admission.py``). A handshake that has not finished within
#: 5 s is dropped; at most 1,000 sessions, one link each. Each pending connection costs the
#: router a file descriptor: its ``LimitNOFILE`` (``deploy/systemd/``) is above 3,048. A limit of
#: connections per address belongs to the host's firewall (``deploy/nftables/``).
ROUTER_ADMISSION: dict[str, int] = {
    "accept_pending": 2048,
    "accept_timeout": 5000,
    "max_sessions": 1000,
    "max_links": 1,
}


#: The most messages a second one session may put on one speaker's keys (zenoh's downsampling at
#: the router's ingress, one rule per speaker): far above a sender's 25 fps and one signature a
#: second (ten on request), far below a flood. One tenant-credential holder's full-rate garbage
#: on demo-a's key (4.3 million 64-byte messages in 6 s) stalled demo-a for everyone; the rule
#: drops it at the router, per session, so the genuine sender's own session is untouched. A
#: rule covers every room of its speaker (zenoh keeps one rate per rule and session, not per key).
SPEAKER_RATES_HZ = {"params": 60.0, "fap": 60.0, "signature": 20.0}


def router_downsampling(speakers: Sequence[str]) -> list[dict[str, Any]]:
    """The router's ``downsampling`` block for ``speakers`` (``"tenant/speaker"``): at most
    :data:`SPEAKER_RATES_HZ` puts a second per session on each speaker's keys (empty without
    speakers)."""
    rules = []
    for item in sorted(set(speakers)):
        tenant, _, speaker = item.partition("/")
        check_name(tenant, what="tenant")
        check_name(speaker, what="speaker")
        rules += [
            {"key_expr": f"{ROOT}/{tenant}/rooms/*/{speaker}/{leaf}", "freq": freq}
            for leaf, freq in SPEAKER_RATES_HZ.items()
        ]
    if not rules:
        return []
    return [{"id": "speaker-rates", "flows": ["ingress"], "messages": ["put"], "rules": rules}]


def router_config(
    tenants: Sequence[str],
    *,
    listen: Sequence[str] = ("tls/0.0.0.0:7447",),
    certificate: str = "/etc/facecodec/certs/router.pem",
    private_key: str = "/etc/facecodec/certs/router.pk8.key",
    ca: str = "/etc/facecodec/certs/ca.pem",
    users: str = "/etc/facecodec/zenoh-users.txt",
    connect: Sequence[str] = (),
    mtls: bool = False,
    tls: bool = True,
    speakers: Sequence[str] = (),
    tenant_encoders: bool = True,
    rate_limits: bool = True,
) -> dict[str, Any]:
    """A whole router config (zenohd ``-c`` or ``zenoh.Config.from_file``): TLS on ``listen``,
    the access control of ``tenants``, the admission limits of :data:`ROUTER_ADMISSION`, no
    scouting. Clients authenticate by user name and
    password (``users``), or with ``mtls`` by their certificates (checked against ``ca``; their
    common names are the ACL's subjects). ``connect``: the other routers of a mesh (with mTLS this
    router presents its own certificate to them). ``tls=False``: plain TCP endpoints with user
    names and passwords, for loopback (tests, benchmarks, ``make demo``). ``speakers``,
    ``tenant_encoders``: per-speaker encoder credentials (:func:`access_control`), and, with
    ``rate_limits``, those speakers' rate limits (:func:`router_downsampling`). zenoh applies
    them to every session of the router, links to other routers included, which carry several
    senders' frames: set ``rate_limits=False`` on a router that only relays."""
    if mtls and not tls:
        raise ValueError("mTLS needs TLS")
    transport: dict[str, Any] = {"unicast": dict(ROUTER_ADMISSION)}
    if tls:
        link: dict[str, Any] = {
            "listen_certificate": certificate,
            "listen_private_key": private_key,
            "root_ca_certificate": ca,
        }
        transport["link"] = {"tls": link}
        if mtls:
            link.update(
                {"enable_mtls": True, "connect_certificate": certificate, "connect_private_key": private_key}
            )
    if not mtls:
        transport["auth"] = {"usrpwd": {"dictionary_file": users}}
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": list(connect)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": transport,
        "access_control": access_control(tenants, speakers=speakers, tenant_encoders=tenant_encoders),
        **({"downsampling": router_downsampling(speakers)} if speakers and rate_limits else {}),
    }


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m transport.access --tenant T ...``: print :func:`router_config` as JSON5."""
    import argparse
    import json

    p = argparse.ArgumentParser(prog="python -m transport.access", description=main.__doc__)
    p.add_argument("--tenant", action="append", required=True, help="a tenant the router serves (repeatable)")
    p.add_argument("--listen", action="append", default=[], help="endpoint (default tls/0.0.0.0:7447)")
    p.add_argument("--connect", action="append", default=[], help="another router of the mesh")
    p.add_argument("--mtls", action="store_true", help="clients and routers authenticate by certificate")
    p.add_argument(
        "--speaker",
        action="append",
        default=[],
        metavar="TENANT/SPEAKER",
        help="a speaker with an encoder credential of its own, encoder-TENANT.SPEAKER, allowed only under "
        "that speaker's keys (repeatable)",
    )
    p.add_argument(
        "--no-tenant-encoders",
        action="store_true",
        help="no shared encoder-TENANT credential: every encoder signs in as its speaker (docs/deploy.md)",
    )
    p.add_argument(
        "--no-rate-limits",
        action="store_true",
        help="no per-speaker rate limits (for a router that only relays other routers' traffic)",
    )
    args = p.parse_args(argv)
    try:
        config = router_config(
            args.tenant,
            listen=args.listen or ("tls/0.0.0.0:7447",),
            connect=args.connect,
            mtls=args.mtls,
            speakers=args.speaker,
            tenant_encoders=not args.no_tenant_encoders,
            rate_limits=not args.no_rate_limits,
        )
    except ValueError as exc:
        p.error(str(exc))
    words = [f"--tenant {t}" for t in args.tenant] + [f"--listen {e}" for e in args.listen]
    words += [f"--connect {e}" for e in args.connect] + (["--mtls"] if args.mtls else [])
    words += [f"--speaker {s}" for s in args.speaker] + (
        ["--no-tenant-encoders"] if args.no_tenant_encoders else []
    )
    header = (
        "// Generated by `python -m transport.access "
        + " ".join(words)
        + "` (transport/access.py); a test keeps it equal.\n"
    )
    print(header + json.dumps(config, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
