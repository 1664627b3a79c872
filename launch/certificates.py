"""A deployment's own certificate authority, made at set-up with pyca/cryptography.

``facecodec-meeting`` makes one per run folder: a CA, the router's certificate (SAN ``localhost``
and ``127.0.0.1``, common name ``router.local`` as the ACL expects of routers) and one key pair and
certificate per device, its common name the device's ACL subject (``transport/access.py``), so
that every client authenticates with mutual TLS with a key of its own. ECDSA P-256, PKCS#8
private keys (rustls reads them) written 0600. The shell script ``deploy/make-test-ca.sh`` does
the same with openssl for the tests and trials that document it.
"""

from __future__ import annotations

import datetime
import ipaddress
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

__all__ = ["CertificateAuthority", "IssuedCertificate", "write_private"]

#: How long what is issued here stays valid.
VALIDITY = datetime.timedelta(days=30)


def write_private(path: Path, data: bytes) -> Path:
    """``data`` in a new file that only its owner can read (0600 from its creation on)."""
    path.unlink(missing_ok=True)
    path.touch(mode=0o600)
    path.write_bytes(data)
    return path


@dataclass(frozen=True)
class IssuedCertificate:
    """A certificate and its private key, as files."""

    certificate: Path
    private_key: Path


class CertificateAuthority:
    """A CA whose certificate and key are in ``folder`` (``ca.pem``, ``ca.key``, 0600); made
    there when missing, reused otherwise."""

    def __init__(self, folder: Path, *, name: str = "facecodec-deployment-ca") -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.certificate_path = self.folder / "ca.pem"
        key_path = self.folder / "ca.key"
        if self.certificate_path.exists() and key_path.exists():
            self._key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
            self._certificate = x509.load_pem_x509_certificate(self.certificate_path.read_bytes())
            return
        key = ec.generate_private_key(ec.SECP256R1())
        subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
        now = datetime.datetime.now(datetime.UTC)
        certificate = (
            x509.CertificateBuilder()
            .subject_name(subject)
            .issuer_name(subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + VALIDITY)
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(
                x509.KeyUsage(
                    digital_signature=True,
                    key_cert_sign=True,
                    crl_sign=True,
                    content_commitment=False,
                    key_encipherment=False,
                    data_encipherment=False,
                    key_agreement=False,
                    encipher_only=False,
                    decipher_only=False,
                ),
                critical=True,
            )
            .sign(key, hashes.SHA256())
        )
        write_private(key_path, _pkcs8(key))
        self.certificate_path.write_bytes(certificate.public_bytes(serialization.Encoding.PEM))
        self._key, self._certificate = key, certificate

    def issue(
        self, file_stem: str, common_name: str, *, dns_names: tuple[str, ...] = ()
    ) -> IssuedCertificate:
        """A new key pair and a certificate for ``common_name`` (server and client use), as
        ``<file_stem>.pem`` and ``<file_stem>.pk8.key`` (0600) in the CA's folder; the router's
        gets ``dns_names`` and ``127.0.0.1`` as subject alternative names."""
        key = ec.generate_private_key(ec.SECP256R1())
        now = datetime.datetime.now(datetime.UTC)
        names: list[x509.GeneralName] = [x509.DNSName(n) for n in dns_names or (common_name,)]
        if dns_names:
            names.append(x509.IPAddress(ipaddress.ip_address("127.0.0.1")))
        issuer_key = self._key
        if not isinstance(issuer_key, ec.EllipticCurvePrivateKey):
            raise ValueError(f"{self.folder / 'ca.key'}: not an ECDSA key made by this module")
        certificate = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
            .issuer_name(self._certificate.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + VALIDITY)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName(names), critical=False)
            .add_extension(
                x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                critical=False,
            )
            .sign(issuer_key, hashes.SHA256())
        )
        cert_path = self.folder / f"{file_stem}.pem"
        cert_path.write_bytes(certificate.public_bytes(serialization.Encoding.PEM))
        key_path = write_private(self.folder / f"{file_stem}.pk8.key", _pkcs8(key))
        return IssuedCertificate(certificate=cert_path, private_key=key_path)


def _pkcs8(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
