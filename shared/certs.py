"""``ivm certs DIR``: a certificate authority and one certificate and key per identity (mutual TLS).

Made with the ``cryptography`` package: ECDSA P-256 keys, SHA-256 signatures.  The deployment
folder ``DIR`` holds only what the robot needs, one folder per identity:

* ``ca.pem``: the CA certificate (public: every board gets it);
* ``<identity>/<identity>.pem`` and ``<identity>/<identity>.key`` (the folder 0700, the key 0600):
  the certificate's common name is the identity, which the router's access control matches
  (``shared/security.py``); a service reads only its own folder;
* ``https/https.pem``, ``https/https.key`` and ``web-ca.pem``: the web view's HTTPS certificate,
  from a CA of its own (``web-ca.pem`` is what a browser imports), so that it can never pose as the
  Zenoh router;
* a fleet (``ivm certs DIR --robot rover1 --robot rover2 --base base``): each robot's and each base's
  own set, named ``<robot>.<role>`` (``rover1.router``, ``rover1.memory``, ``rover1.scorer``,
  ``rover1.encoder``, ``rover1.uplink``, ``rover1.operator``, ``rover1.viewer``; ``base.router``,
  ``base.base``, ``base.operator``, ``base.viewer``), so that one robot's disk holds no identity
  another robot's router grants anything (``shared/security.py``);
* ``revoked.txt``: the identities the router refuses (``ivm certs DIR --revoke NAME``);
* with ``passwords``: ``<identity>/<identity>.password`` (random) and ``router/users.txt`` (the
  router's ``user:password`` dictionary) for Zenoh's user/password authentication on top.

The CA keys (``ca.key``, ``web-ca.key``) are written to a CA folder outside ``DIR`` (default
``DIR-ca`` beside it); ``make_certs`` refuses a CA folder inside ``DIR``.  Keep it off the robot.

Only the router's certificate is for server use (extended key usage ``serverAuth``, and subject
alternative names ``IP:127.0.0.1``, ``DNS:localhost`` and the ``hosts`` given, which the clients
verify); every other identity's is for client use only (``clientAuth``, no address).  A stolen
board key therefore cannot serve as the router: TLS clients refuse a server certificate without
``serverAuth`` or without the address they dialled.

Running it again on the same folder keeps the CAs (unless ``new_ca``) and issues fresh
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

CA_DAYS = 3650  # the CA of `ivm certs`: ten years (rotate it with --new-ca, then re-issue every identity)
CERT_DAYS = 397  # its identities: about a year, the longest lifetime browsers accept for a server

SERVICE_IDENTITIES = ("router", "memory", "scorer", "encoder")  # one per service of a main board
ROLE_IDENTITIES = ("operator", "viewer")  # the human roles: operator may change the memory, viewer only reads
# a fleet: each robot's and each base's identities are its own, ``<robot>.<role>`` (``--robot``, ``--base``)
ROBOT_ROLES = (*SERVICE_IDENTITIES, "uplink", *ROLE_IDENTITIES)
BASE_ROLES = ("router", "base", *ROLE_IDENTITIES)
RESERVED = ("ca", "web-ca", "https")  # file and folder names of the CAs and of the web view's HTTPS pair
ROUTER = "router"  # the one identity whose certificate is for server use
HTTPS = "https"  # the web view's HTTPS certificate (signed by the web CA)
REVOKED = "revoked.txt"  # in the deployment folder: one revoked identity a line (``#`` starts a comment)


def _write(path: Path, data: bytes, secret: bool) -> None:
    """Write atomically; secrets are created with mode 0600 (never world-readable, even briefly)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.unlink(missing_ok=True)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600 if secret else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def _private_dir(path: Path) -> Path:
    """A folder only its owner may enter (0700), made so or tightened."""
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(path, 0o700)
    return path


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


def make_ca(days: int = CA_DAYS, name: str = "ivm CA") -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A self-signed CA that may sign identities (path length 0: no intermediate CAs)."""
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(_name(name)).issuer_name(_name(name))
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
          hosts: Iterable[str] = (), days: int = CERT_DAYS,
          server: bool = False, client: bool | None = None) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A certificate whose common name is ``identity``.

    ``server``: for server use (``serverAuth``, the addresses ``hosts`` as subject alternative
    names); ``client`` (default: not ``server``): for client use (``clientAuth``).  A client-only
    certificate has no address, and a TLS client refuses it as a server's.  Both: a fleet robot's
    router, which serves its robot and is a client of the base's router.
    """
    client = not server if client is None else client
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.timezone.utc)
    not_after = min(now + dt.timedelta(days=days), ca_cert.not_valid_after_utc)
    builder = (x509.CertificateBuilder().subject_name(_name(identity)).issuer_name(ca_cert.subject)
               .public_key(key.public_key()).serial_number(x509.random_serial_number())
               .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(not_after)
               .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
               .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                            data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                            crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
               .add_extension(x509.ExtendedKeyUsage([u for u, on in ((ExtendedKeyUsageOID.SERVER_AUTH, server),
                                                                     (ExtendedKeyUsageOID.CLIENT_AUTH, client)) if on]),
                              critical=False)
               .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                              critical=False))
    if server:
        builder = builder.add_extension(_san(hosts), critical=False)
    return key, builder.sign(ca_key, hashes.SHA256())


def default_ca_dir(folder: str | Path) -> Path:
    """Where the CA keys go unless told: ``DIR-ca`` beside the deployment folder."""
    folder = Path(folder).absolute()
    return folder.with_name(folder.name + "-ca")


def qualified(robot: str, role: str) -> str:
    """A fleet member's identity: ``<robot>.<role>`` (``rover1.memory``), one key chunk and one folder name.

    A robot name may hold '.', a role never does, so the role is what follows the last '.'."""
    return check_name(f"{check_name(robot, 'robot')}.{role}", "identity")


def robot_identities(robot: str) -> list[str]:
    """Every identity ``ivm certs --robot NAME`` issues: the robot's services and its own operator and viewer."""
    return [qualified(robot, r) for r in ROBOT_ROLES]


def base_identities(base: str) -> list[str]:
    """Every identity ``ivm certs --base NAME`` issues: the base's router and service, its operator and viewer."""
    return [qualified(base, r) for r in BASE_ROLES]


def identity_file(folder: str | Path, identity: str, suffix: str) -> Path:
    """``DIR/<identity>/<identity>.<suffix>``: an identity's own file."""
    return Path(folder) / identity / f"{identity}.{suffix}"


def revoked(folder: str | Path) -> list[str]:
    """The identities in ``DIR/revoked.txt`` (none when the file is missing)."""
    path = Path(folder) / REVOKED
    if not path.is_file():
        return []
    names = [line.split("#", 1)[0].strip() for line in path.read_text().splitlines()]
    return [check_name(n, f"{path}: identity") for n in names if n]


def revoke(folder: str | Path, names: Iterable[str]) -> list[str]:
    """Add identities to ``DIR/revoked.txt``; the whole list after."""
    folder = Path(folder)
    if not (folder / "ca.pem").is_file():
        raise ValueError(f"{folder}: no ca.pem (not a folder made by `ivm certs`)")
    now = revoked(folder)
    for n in names:
        if check_name(n, "identity") in RESERVED:
            raise ValueError(f"identity {n!r}: reserved for the CA and HTTPS files, not an identity")
        if n not in now:
            now.append(n)
    _write(folder / REVOKED, "".join(f"{n}\n" for n in now).encode(), secret=False)
    return now


def _load_or_make_ca(ca_dir: Path, stem: str, name: str, new_ca: bool) -> tuple[ec.EllipticCurvePrivateKey,
                                                                                 x509.Certificate]:
    pem, key_file = ca_dir / f"{stem}.pem", ca_dir / f"{stem}.key"
    if pem.exists() and key_file.exists() and not new_ca:
        cert = x509.load_pem_x509_certificate(pem.read_bytes())
        key = serialization.load_pem_private_key(key_file.read_bytes(), password=None)
        if not isinstance(key, ec.EllipticCurvePrivateKey):
            raise ValueError(f"{key_file}: not an ECDSA key made by ivm certs")
        return key, cert
    if pem.exists() != key_file.exists() and not new_ca:
        raise ValueError(f"{ca_dir}: has only one of {stem}.pem and {stem}.key; give --new-ca to start a new CA")
    key, cert = make_ca(name=name)
    _write(key_file, _key_pem(key), secret=True)
    _write(pem, cert.public_bytes(serialization.Encoding.PEM), secret=False)
    return key, cert


def member(spec: str) -> tuple[str, list[str]]:
    """``NAME`` or ``NAME=HOST,HOST``: a fleet robot or base, and the names or addresses its router is reached at."""
    name, _, hosts = spec.partition("=")
    return check_name(name, "robot"), [h for h in hosts.split(",") if h]


def _identities(identities: Iterable[str] | None, members: list[str], boards: Iterable[str],
                routers: Iterable[str]) -> list[str]:
    """What to issue: ``identities`` (default: the single robot's plain set, or a fleet's ``members``) and the rest."""
    if identities is None:
        identities = members or [*SERVICE_IDENTITIES, *ROLE_IDENTITIES]
    names = list(identities)
    names += [b for b in [*members, *boards, *routers] if b not in names]
    for n in names:
        check_name(n, "identity")
        if n in RESERVED:
            raise ValueError(f"identity {n!r}: reserved for the CA and HTTPS files")
    return names


def make_certs(folder: str | Path, boards: Iterable[str] = (), hosts: Iterable[str] = (),
               identities: Iterable[str] | None = None, days: int = CERT_DAYS, new_ca: bool = False,
               passwords: bool = False, ca_dir: str | Path | None = None, routers: Iterable[str] = (),
               robots: Iterable[str] = (), bases: Iterable[str] = ()) -> list[str]:
    """Write the CAs to ``ca_dir`` (kept if present, unless ``new_ca``) and a fresh certificate and key per
    identity, each in its own folder of ``folder``, and the web view's HTTPS pair.

    ``identities`` defaults to the services, ``operator``, ``viewer``, and one per camera board in
    ``boards``; ``hosts`` are the addresses of the plain ``router`` (and of the HTTPS pair); ``routers``
    are other routers that serve and join (server and client use, with ``hosts``).  A fleet: each of
    ``robots`` (``NAME`` or ``NAME=HOST,HOST``, see ``member``) gets its own set (``robot_identities``:
    ``rover1.router``, ``rover1.memory``, ...), each of ``bases`` its own (``base_identities``); their
    routers serve and join (a robot's serves the robot and joins the base's; a base's may join a mission
    router) and name only their own hosts, so that no robot's key can pose as another's router or the
    base's.  With ``robots`` or ``bases`` and no ``identities``, the single robot's plain set is not
    issued.  Revoked identities are skipped.  Returns the identities issued.
    """
    hosts = list(hosts)
    robot_specs, base_specs = [member(m) for m in robots], [member(b) for b in bases]
    members = [n for m, _ in robot_specs for n in robot_identities(m)]
    members += [n for b, _ in base_specs for n in base_identities(b)]
    served = {n: hosts for n in routers}  # router -> the hosts its certificate names
    served |= {qualified(m, ROUTER): h for m, h in [*robot_specs, *base_specs]}
    folder = Path(folder).absolute()
    ca_dir = Path(ca_dir).absolute() if ca_dir else default_ca_dir(folder)
    if ca_dir == folder or ca_dir.is_relative_to(folder):
        raise ValueError(f"CA folder {ca_dir}: inside the deployment folder {folder}; the CA key must be kept "
                         "apart (the default is DIR-ca beside it)")
    if (folder / "ca.key").exists():
        raise ValueError(f"{folder / 'ca.key'}: the CA key must not be in the deployment folder; move it to "
                         f"{ca_dir / 'ca.key'} (with ca.pem) and run this again")
    names = _identities(identities, members, boards, served)
    if not 1 <= days <= CA_DAYS:
        raise ValueError(f"certificate lifetime {days} days: give 1 to {CA_DAYS}")
    folder.mkdir(parents=True, exist_ok=True)
    _private_dir(ca_dir)
    ca_key, ca_cert = _load_or_make_ca(ca_dir, "ca", "ivm CA", new_ca)
    web_key, web_cert = _load_or_make_ca(ca_dir, "web-ca", "ivm web CA", new_ca)
    _write(folder / "ca.pem", ca_cert.public_bytes(serialization.Encoding.PEM), secret=False)
    _write(folder / "web-ca.pem", web_cert.public_bytes(serialization.Encoding.PEM), secret=False)
    gone = set(revoked(folder))
    names = [n for n in names if n not in gone]
    users: dict[str, str] = {}
    users_file = folder / ROUTER / "users.txt"
    if passwords and users_file.exists():  # identities issued earlier keep their entries
        users = dict(line.split(":", 1) for line in users_file.read_text().split() if ":" in line)
    for n in [*names, HTTPS]:
        _private_dir(folder / n)
        if n == HTTPS:
            key, cert = issue(web_key, web_cert, HTTPS, hosts, days, server=True)
        elif n in served:  # a router that serves and joins: its own addresses only
            key, cert = issue(ca_key, ca_cert, n, served[n], days, server=True, client=True)
        else:
            key, cert = issue(ca_key, ca_cert, n, hosts, days, server=n == ROUTER, client=n != ROUTER)
        _write(identity_file(folder, n, "key"), _key_pem(key), secret=True)
        _write(identity_file(folder, n, "pem"), cert.public_bytes(serialization.Encoding.PEM), secret=False)
        if passwords and n != HTTPS:
            pw = secrets.token_urlsafe(24)
            _write(identity_file(folder, n, "password"), pw.encode(), secret=True)
            users[n] = pw
    for n in gone:
        users.pop(n, None)
    if passwords:
        _private_dir(users_file.parent)
        _write(users_file, "".join(f"{u}:{p}\n" for u, p in users.items()).encode(), secret=True)
    return names
