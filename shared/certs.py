"""``ivm certs DIR``: a certificate authority and one certificate and key per identity (mutual TLS).

Made with the ``cryptography`` package: ECDSA P-256 keys, SHA-256 signatures.  In ``DIR``:

* ``ca.pem`` (the CA certificate, public: every board gets it) and ``ca.key`` (the CA's key:
  keep it off the robot, it can sign new identities);
* ``<identity>.pem`` and ``<identity>.key`` for every identity; the certificate's common name
  is the identity, which the router's access control matches (``shared/security.py``);
* with ``passwords``: ``<identity>.password`` (random) and ``users.txt`` (the router's
  ``user:password`` dictionary) for Zenoh's user/password authentication on top.

Keys and passwords are written with mode 0600.  Every certificate names ``IP:127.0.0.1`` and
``DNS:localhost`` (and the ``hosts`` given) as subject alternative names, so a router's
certificate is valid for ``tls/127.0.0.1:PORT`` and ``tls/localhost:PORT``.

Running it again on the same folder keeps the CA (unless ``new_ca``) and issues fresh
certificates: that is how certificates are rotated before they expire.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import secrets
from collections.abc import Iterable
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from .keys import check_name
from .security import CA_DAYS, CERT_DAYS

SERVICE_IDENTITIES = ("router", "memory", "scorer", "encoder")  # one per service of a main board
ROLE_IDENTITIES = ("operator", "viewer")  # the human roles: operator may change the memory, viewer only reads


def _write(path: Path, data: bytes, secret: bool) -> None:
    """Write atomically; secrets are created with mode 0600 (never world-readable, even briefly)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.unlink(missing_ok=True)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600 if secret else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "ivm"),
                      x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _san(hosts: Iterable[str]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for h in ["127.0.0.1", "localhost", *hosts]:
        try:
            entry: x509.GeneralName = x509.IPAddress(ipaddress.ip_address(h))
        except ValueError:
            entry = x509.DNSName(h)
        if entry not in names:
            names.append(entry)
    return x509.SubjectAlternativeName(names)


def make_ca(days: int = CA_DAYS) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A self-signed CA that may sign identities (path length 0: no intermediate CAs)."""
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(_name("ivm CA")).issuer_name(_name("ivm CA"))
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return key, cert


def issue(ca_key: ec.EllipticCurvePrivateKey, ca_cert: x509.Certificate, identity: str,
          hosts: Iterable[str] = (), days: int = CERT_DAYS) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A certificate whose common name is ``identity``, for both ends of mutual TLS."""
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.timezone.utc)
    not_after = min(now + dt.timedelta(days=days), ca_cert.not_valid_after_utc)
    cert = (x509.CertificateBuilder().subject_name(_name(identity)).issuer_name(ca_cert.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(not_after)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(_san(hosts), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))
    return key, cert


def make_certs(folder: str | Path, boards: Iterable[str] = (), hosts: Iterable[str] = (),
               identities: Iterable[str] | None = None, days: int = CERT_DAYS, new_ca: bool = False,
               passwords: bool = False) -> list[str]:
    """Write the CA (kept if present, unless ``new_ca``) and a fresh certificate and key per identity.

    ``identities`` defaults to the services, ``operator``, ``viewer``, and one per camera board in
    ``boards``.  Returns the identities issued.
    """
    folder = Path(folder)
    names = list(identities) if identities is not None else [*SERVICE_IDENTITIES, *ROLE_IDENTITIES]
    names += [b for b in boards if b not in names]
    for n in names:
        check_name(n, "identity")
    if "ca" in names:
        raise ValueError("identity 'ca': reserved for the certificate authority's files")
    if not 1 <= days <= CA_DAYS:
        raise ValueError(f"certificate lifetime {days} days: give 1 to {CA_DAYS}")
    folder.mkdir(parents=True, exist_ok=True)
    ca_pem, ca_key_file = folder / "ca.pem", folder / "ca.key"
    if ca_pem.exists() and ca_key_file.exists() and not new_ca:
        ca_cert = x509.load_pem_x509_certificate(ca_pem.read_bytes())
        ca_key = serialization.load_pem_private_key(ca_key_file.read_bytes(), password=None)
        if not isinstance(ca_key, ec.EllipticCurvePrivateKey):
            raise ValueError(f"{ca_key_file}: not an ECDSA key made by ivm certs")
    elif ca_pem.exists() != ca_key_file.exists() and not new_ca:
        raise ValueError(f"{folder}: has only one of ca.pem and ca.key; give --new-ca to start a new CA")
    else:
        ca_key, ca_cert = make_ca()
        _write(ca_key_file, _key_pem(ca_key), secret=True)
        _write(ca_pem, ca_cert.public_bytes(serialization.Encoding.PEM), secret=False)
    users: dict[str, str] = {}
    if passwords and (folder / "users.txt").exists():  # identities issued earlier keep their entries
        users = dict(line.split(":", 1) for line in (folder / "users.txt").read_text().split() if ":" in line)
    for n in names:
        key, cert = issue(ca_key, ca_cert, n, hosts, days)
        _write(folder / f"{n}.key", _key_pem(key), secret=True)
        _write(folder / f"{n}.pem", cert.public_bytes(serialization.Encoding.PEM), secret=False)
        if passwords:
            pw = secrets.token_urlsafe(24)
            _write(folder / f"{n}.password", pw.encode(), secret=True)
            users[n] = pw
    if passwords:
        _write(folder / "users.txt", "".join(f"{u}:{p}\n" for u, p in users.items()).encode(), secret=True)
    return names
