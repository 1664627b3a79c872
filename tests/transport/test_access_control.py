"""Access control at a real router on loopback (issue 15, items 1 and 6): authentication by user
name and password, each tenant confined to its keys, each role to its actions, the admin space
closed. The router is a process holding the ACL of ``transport.access``, read from a config file
with ``-c``: ``facecodec-router``, and zenohd too where it is installed (``make zenohd``)."""

import json
import threading
import time
from pathlib import Path

import pytest

from launch.processes import ProcessGroup
from transport.access import access_control, router_config, subject_names
from transport.config import free_loopback_port, zenoh_config
from transport.zenohd import find_zenohd

zenoh = pytest.importorskip("zenoh")

#: Every router test runs against both routers; zenohd's runs are skipped, saying why, without it.
ROUTERS = [
    "python",
    pytest.param(
        "zenohd",
        marks=pytest.mark.skipif(find_zenohd() is None, reason="zenohd is not installed (make zenohd)"),
    ),
]

PASSWORDS = {
    "encoder-acme": "e-acme",
    "decoder-acme": "d-acme",
    "encoder-globex": "e-globex",
    "decoder-globex": "d-globex",
    "service": "svc",
}
PARAMS = "facecodec/acme/rooms/standup/alice/params"
INFO = "facecodec/acme/rooms/standup/alice/info"
PRESENCE = "facecodec/acme/rooms/standup/alice/presence"
MODEL = "facecodec/acme/models/alice/current"


@pytest.fixture(params=ROUTERS)
def router(request, tmp_path):
    users = tmp_path / "users.txt"
    users.write_text("".join(f"{user}:{password}\n" for user, password in PASSWORDS.items()))
    port = free_loopback_port()
    config = router_config(["acme", "globex"], listen=[f"tcp/127.0.0.1:{port}"], users=str(users), tls=False)
    with ProcessGroup(tmp_path / "logs") as group:
        group.start_router("router", config, port=port, kind=request.param)
        yield port, request.param


def client(port, user, password=None):
    extra = {}
    if user is not None:
        extra = {
            "transport/auth/usrpwd/user": user,
            "transport/auth/usrpwd/password": password or PASSWORDS[user],
        }
    return zenoh.open(zenoh_config(mode="client", connect=[f"tcp/127.0.0.1:{port}"], extra=extra))


def received(session, key):
    got = []
    subscriber = session.declare_subscriber(key, lambda sample: got.append(sample.payload.to_bytes()))
    return got, subscriber


def test_subject_names_per_role_and_tenant():
    assert subject_names("encoder", "acme") == ("encoder-acme", "encoder.acme")
    assert subject_names("service") == ("service", "service")
    with pytest.raises(ValueError, match="belongs to a tenant"):
        subject_names("decoder")
    with pytest.raises(ValueError, match="tenant 'a/b'"):
        access_control(["a/b"])


def test_unauthenticated_and_wrong_password_clients_are_refused(router):
    port, _ = router
    for user, password in ((None, None), ("decoder-acme", "wrong"), ("nobody", "x")):
        with pytest.raises(zenoh.ZError):
            client(port, user, password)


def test_tenants_and_roles_are_confined(router):
    port, _ = router
    with (
        client(port, "encoder-acme") as encoder,
        client(port, "decoder-acme") as decoder,
        client(port, "decoder-globex") as other_tenant,
        client(port, "decoder-acme") as forger,
        client(port, "service") as service,
    ):
        mine, sub_mine = received(decoder, PARAMS)
        theirs, sub_theirs = received(other_tenant, PARAMS)
        token = encoder.liveliness().declare_token(PRESENCE)
        info = encoder.declare_queryable(
            INFO, lambda q: (q.reply(q.key_expr, json.dumps({"v": 1})), q.drop())
        )
        models = service.declare_queryable(
            "facecodec/*/models/*/*", lambda q: (q.reply(q.key_expr, b"real model"), q.drop())
        )
        # A decoder that answers model queries (a substituted face) and one of another tenant.
        fake = forger.declare_queryable(MODEL, lambda q: (q.reply(q.key_expr, b"fake model"), q.drop()))
        time.sleep(0.5)
        # A declared publisher, as the encoder has: its puts go out only when the router lets
        # the decoders' subscriptions reach it (write-side filtering).
        publisher = encoder.declare_publisher(PARAMS)
        time.sleep(0.3)
        publisher.put(b"real frame")
        forger.put(PARAMS, b"forged frame")  # a decoder publishing: dropped at the router
        other_tenant.put(PARAMS, b"cross-tenant frame")
        deadline = time.monotonic() + 5
        while not mine and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)
        assert mine == [b"real frame"]
        assert theirs == [b"cross-tenant frame"]  # only its own put, delivered inside its session

        def answers(session, key):
            return [r.ok.payload.to_bytes() for r in session.get(key, timeout=2.0) if r.ok is not None]

        assert answers(decoder, INFO) == [b'{"v": 1}']
        assert answers(decoder, MODEL) == [b"real model"]  # the decoder's fake reply never arrives
        assert answers(other_tenant, INFO) == [] and answers(other_tenant, MODEL) == []

        def present(session):
            key = "facecodec/acme/rooms/standup/*/presence"
            return [
                str(r.ok.key_expr) for r in session.liveliness().get(key, timeout=2.0) if r.ok is not None
            ]

        assert present(decoder) == [PRESENCE]
        assert present(other_tenant) == []  # tenant B cannot list tenant A's speakers
        # The router's admin space (sessions, client addresses) is closed: only the client's own
        # session answers it.
        own = str(decoder.info.zid())
        admin = [str(r.ok.key_expr) for r in decoder.get("@/**", timeout=2.0) if r.ok is not None]
        assert all(key.startswith(f"@/{own}/") for key in admin), admin
        for thing in (sub_mine, sub_theirs, token, info, models, fake, publisher):
            thing.undeclare()


DEPLOY = Path(__file__).parents[2] / "deploy"


@pytest.mark.parametrize("name", ["router-secure.json5", "router-site-a.json5", "router-site-b.json5"])
def test_the_deployed_router_configs_are_the_generated_ones_and_zenoh_loads_them(name):
    import subprocess
    import sys

    path = DEPLOY / "zenoh" / name
    text = path.read_text()
    command = text.splitlines()[0].split("`")[1].split()  # python -m transport.access --tenant ...
    regenerated = subprocess.run(
        [sys.executable, *command[1:]], capture_output=True, text=True, check=True, cwd=DEPLOY.parent
    ).stdout
    assert regenerated == text, f"deploy/zenoh/{name} is stale: regenerate it with its first line"
    config = zenoh.Config.from_file(str(path))
    assert json.loads(config.get_json("access_control/default_permission")) == "deny"


@pytest.mark.parametrize("role", ["encoder", "decoder", "service"])
def test_the_deployed_client_configs_load_and_connect_with_their_role(role, tmp_path):
    """deploy/zenoh/client-<role>.json5 as a client's base config: zenoh loads it, it names the
    role's subject, and with the test router's endpoint and password it gets in."""
    path = DEPLOY / "zenoh" / f"client-{role}.json5"
    config = zenoh.Config.from_file(str(path))
    user = json.loads(config.get_json("transport/auth/usrpwd/user"))
    assert user == ("service" if role == "service" else f"{role}-acme")
    assert json.loads(config.get_json("mode")) == "client"
    users = tmp_path / "users.txt"
    users.write_text(f"{user}:pw\n")
    port = free_loopback_port()
    router = router_config(["acme"], listen=[f"tcp/127.0.0.1:{port}"], users=str(users), tls=False)
    with ProcessGroup(tmp_path / "logs") as group:
        group.start_router("router", router, port=port)
        conf = zenoh_config(
            mode="client",
            connect=[f"tcp/127.0.0.1:{port}"],
            config_file=path,
            extra={"transport/auth/usrpwd/password": "pw"},
        )
        with zenoh.open(conf) as session:
            assert session.info.routers_zid()


@pytest.mark.parametrize("kind", ROUTERS)
def test_tls_with_the_test_ca_script_and_passwords(tmp_path, kind):
    """deploy/make-test-ca.sh, then a router with router_config(): a client that trusts the CA
    and knows its password connects; one without the CA, or without a password, is refused."""
    import shutil
    import subprocess

    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    certs = tmp_path / "certs"
    subprocess.run(["bash", str(DEPLOY / "make-test-ca.sh"), str(certs)], check=True, capture_output=True)
    users = tmp_path / "users.txt"
    users.write_text("decoder-acme:d-acme\n")
    port = free_loopback_port()
    config = router_config(
        ["acme"],
        listen=[f"tls/127.0.0.1:{port}"],
        certificate=str(certs / "router.pem"),
        private_key=str(certs / "router.pk8.key"),
        ca=str(certs / "ca.pem"),
        users=str(users),
    )
    with ProcessGroup(tmp_path / "logs") as group:
        group.start_router("router", config, port=port, kind=kind)
        ca = {"transport/link/tls/root_ca_certificate": str(certs / "ca.pem")}
        login = {"transport/auth/usrpwd/user": "decoder-acme", "transport/auth/usrpwd/password": "d-acme"}

        def connect(extra):
            return zenoh.open(zenoh_config(mode="client", connect=[f"tls/localhost:{port}"], extra=extra))

        with connect({**ca, **login}) as session:
            assert session.info.routers_zid()
        for extra in (login, ca):  # no CA to check the router, or no password
            with pytest.raises(zenoh.ZError):
                connect(extra)


def test_clients_take_their_credentials_from_a_zenoh_config_file(router, tmp_path):
    """``--zenoh-config FILE`` of the encoder and decoder: the file is the base, the command
    line's mode and endpoints override it."""
    port, _ = router
    good = tmp_path / "decoder-acme.json5"
    good.write_text(
        '{ transport: { auth: { usrpwd: { user: "decoder-acme", password: "d-acme" } } },\n'
        '  connect: { endpoints: ["tcp/127.0.0.1:1"] } }  // replaced by the command line\n'
    )
    conf = zenoh_config(mode="client", connect=[f"tcp/127.0.0.1:{port}"], config_file=good)
    with zenoh.open(conf) as session:
        assert session.info.routers_zid()
    wrong = tmp_path / "wrong.json5"
    wrong.write_text('{ transport: { auth: { usrpwd: { user: "decoder-acme", password: "nope" } } } }')
    with pytest.raises(zenoh.ZError):
        zenoh.open(zenoh_config(mode="client", connect=[f"tcp/127.0.0.1:{port}"], config_file=wrong))
    broken = tmp_path / "broken.json5"
    broken.write_text("{ transport: ")
    with pytest.raises(ValueError, match="zenoh config .*broken.json5"):
        zenoh_config(mode="client", config_file=broken)
    with pytest.raises(ValueError, match="zenoh config .*absent.json5"):
        zenoh_config(mode="client", config_file=tmp_path / "absent.json5")


@pytest.mark.slow
@pytest.mark.parametrize("kind", ROUTERS)
def test_a_two_router_mesh_with_mtls_carries_a_tenant_between_sites_and_no_further(tmp_path, kind):
    """deploy/'s topology on loopback: router B connects to router A, both with mTLS and the same
    ACL; an encoder on A reaches a decoder of its tenant on B, not one of another tenant."""
    import shutil
    import subprocess

    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    certs = tmp_path / "certs"
    names = ["encoder.acme", "decoder.acme", "decoder.globex"]
    subprocess.run(
        ["bash", str(DEPLOY / "make-test-ca.sh"), str(certs), *names], check=True, capture_output=True
    )
    files = {"certificate": str(certs / "router.pem"), "private_key": str(certs / "router.pk8.key")}
    files["ca"] = str(certs / "ca.pem")
    port_a, port_b = free_loopback_port(), free_loopback_port()
    site_a = router_config(["acme", "globex"], listen=[f"tls/127.0.0.1:{port_a}"], mtls=True, **files)
    site_b = router_config(
        ["acme", "globex"],
        listen=[f"tls/127.0.0.1:{port_b}"],
        connect=[f"tls/localhost:{port_a}"],
        mtls=True,
        **files,
    )

    def client(port, name):
        tls = "transport/link/tls/"
        extra = {
            tls + "root_ca_certificate": str(certs / "ca.pem"),
            tls + "enable_mtls": True,
            tls + "connect_certificate": str(certs / f"{name}.pem"),
            tls + "connect_private_key": str(certs / f"{name}.pk8.key"),
        }
        return zenoh.open(zenoh_config(mode="client", connect=[f"tls/localhost:{port}"], extra=extra))

    with ProcessGroup(tmp_path / "logs") as group:
        group.start_router("site-a", site_a, port=port_a, kind=kind)
        group.start_router("site-b", site_b, port=port_b, kind=kind)
        with (
            client(port_a, "encoder.acme") as encoder,
            client(port_b, "decoder.acme") as decoder,
            client(port_b, "decoder.globex") as other_tenant,
        ):
            mine, sub_mine = received(decoder, PARAMS)
            theirs, sub_theirs = received(other_tenant, PARAMS)
            time.sleep(0.7)
            deadline = time.monotonic() + 5
            publisher = encoder.declare_publisher(PARAMS)
            while not mine and time.monotonic() < deadline:
                publisher.put(b"from site A")
                time.sleep(0.1)
            time.sleep(0.3)
            assert mine and set(mine) == {b"from site A"}
            assert theirs == []
            sub_mine.undeclare()
            sub_theirs.undeclare()
        with pytest.raises(zenoh.ZError):  # a client without a certificate is refused
            zenoh.open(
                zenoh_config(
                    mode="client",
                    connect=[f"tls/localhost:{port_b}"],
                    extra={"transport/link/tls/root_ca_certificate": str(certs / "ca.pem")},
                )
            )


def speakers_router(tmp_path, passwords: dict[str, str], **options):
    """A router config of tenant acme with per-speaker options (``speakers=...``) and these
    users: ``(port, config, login)``, ``login(user)`` opening a client session as that user."""
    users = tmp_path / "users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in passwords.items()))
    port = free_loopback_port()
    config = router_config(["acme"], listen=[f"tcp/127.0.0.1:{port}"], users=str(users), tls=False, **options)

    def login(user):
        extra = {"transport/auth/usrpwd/user": user, "transport/auth/usrpwd/password": passwords[user]}
        return zenoh.open(zenoh_config(mode="client", connect=[f"tcp/127.0.0.1:{port}"], extra=extra))

    return port, config, login


@pytest.mark.parametrize("kind", ROUTERS)
def test_a_speakers_own_credential_publishes_only_as_that_speaker(tmp_path, kind):
    # Issue 26: with per-speaker encoder credentials and no shared one, a member's encoder
    # cannot publish frames, signatures, tokens or queryables under another speaker's keys.
    passwords = {"encoder-acme.alice": "a-pw", "encoder-acme.mallory": "m-pw", "decoder-acme": "d-pw"}
    port, config, login = speakers_router(
        tmp_path, passwords, speakers=["acme/alice", "acme/mallory"], tenant_encoders=False
    )
    assert subject_names("encoder", "acme", "alice") == ("encoder-acme.alice", "encoder.acme.alice")

    signature = "facecodec/acme/rooms/standup/alice/signature"
    with ProcessGroup(tmp_path / "logs") as group:
        group.start_router("router", config, port=port, kind=kind)
        with login("encoder-acme.alice") as alice, login("encoder-acme.mallory") as mallory:
            with login("decoder-acme") as decoder:
                frames, sub_frames = received(decoder, PARAMS)
                sigs, sub_sigs = received(decoder, signature)
                fake_token = mallory.liveliness().declare_token(PRESENCE)
                time.sleep(0.5)
                real = alice.declare_publisher(PARAMS)
                real_sig = alice.declare_publisher(signature)
                time.sleep(0.3)
                real.put(b"alice's frame")
                real_sig.put(b"alice's signature")
                mallory.put(PARAMS, b"mallory as alice")
                mallory.put(signature, b"mallory's signature as alice")
                mallory.put("facecodec/acme/rooms/standup/mallory/params", b"mallory as herself")
                deadline = time.monotonic() + 5
                while (not frames or not sigs) and time.monotonic() < deadline:
                    time.sleep(0.05)
                time.sleep(0.3)
                assert frames == [b"alice's frame"] and sigs == [b"alice's signature"]
                key = "facecodec/acme/rooms/standup/*/presence"
                present = [str(r.ok.key_expr) for r in decoder.liveliness().get(key, timeout=2.0) if r.ok]
                assert present == []  # mallory's token as alice never reached the decoder
                for thing in (sub_frames, sub_sigs, fake_token, real, real_sig):
                    thing.undeclare()
    with pytest.raises(ValueError, match="not one of the router's"):
        access_control(["acme"], speakers=["globex/bob"])


@pytest.mark.parametrize("kind", ROUTERS)
def test_a_flood_on_a_speakers_key_is_cut_at_the_router_and_its_sender_is_untouched(tmp_path, kind):
    # Issue 26: a holder of the tenant's shared encoder credential flooding demo-a's key at full
    # rate stalled demo-a for everyone; the per-speaker rate limit drops the flood per session.
    from transport.access import SPEAKER_RATES_HZ

    passwords = {"encoder-acme": "e-pw", "encoder-acme.alice": "a-pw", "decoder-acme": "d-pw"}
    port, config, login = speakers_router(tmp_path, passwords, speakers=["acme/alice"])
    with ProcessGroup(tmp_path / "logs") as group:
        group.start_router("router", config, port=port, kind=kind)
        with login("decoder-acme") as decoder, login("encoder-acme.alice") as alice:
            with login("encoder-acme") as flooder:
                got = {b"a": 0, b"f": 0}
                sub = decoder.declare_subscriber(
                    PARAMS,
                    lambda s: got.__setitem__(s.payload.to_bytes()[:1], got[s.payload.to_bytes()[:1]] + 1),
                )
                time.sleep(0.5)
                real, flood = alice.declare_publisher(PARAMS), flooder.declare_publisher(PARAMS)
                time.sleep(0.3)
                stop, sent = threading.Event(), [0]

                def run() -> None:
                    while not stop.is_set():
                        for _ in range(50):
                            flood.put(b"f" * 64)
                        sent[0] += 50

                thread = threading.Thread(target=run)
                thread.start()
                started = time.monotonic()
                for _ in range(50):  # 2 s at 25 fps
                    real.put(b"a" * 20)
                    time.sleep(0.04)
                stop.set()
                thread.join()
                elapsed = time.monotonic() - started
                time.sleep(0.5)
                assert got[b"a"] == 50  # every genuine frame
                assert sent[0] > 20 * got[b"f"] and got[b"f"] <= SPEAKER_RATES_HZ["params"] * (elapsed + 0.5)
                for thing in (sub, real, flood):
                    thing.undeclare()
