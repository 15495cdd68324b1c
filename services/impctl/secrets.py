"""The secrets of a secured launch: a local certificate authority, the router's TLS certificate, one client
certificate, user and password per service and per role, written once under ``.impctl/secrets/``.

Made with the ``cryptography`` package (PyPI) rather than by running ``openssl``: key and certificate
generation stays in-process, with typed errors and no shell quoting, and works where no openssl binary
is installed. Every file is created with mode 0600 inside a 0700 folder; nothing is rewritten when it
is there already, so credentials handed out once keep working.

Layout (``DIR`` is the secrets folder)::

    DIR/ca.pem, DIR/ca.key              the local certificate authority (ECDSA P-256, 10 years)
    DIR/router.pem, DIR/router.key      the router's certificate for 127.0.0.1, ::1, localhost and --host names
    DIR/users.txt                       the router's user:password dictionary (zenoh's usrpwd dictionary_file)
    DIR/credentials/<user>.toml         what a process reads through IMP_CREDENTIALS (user, password, ca, cert, key)
    DIR/certs/<user>.pem, .key          that user's client certificate (common name = user name), for mutual TLS
    DIR/zenoh/<user>.json5              a zenoh client config for the zenoh command line (``zenoh --config``)
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import secrets as token
from dataclasses import dataclass
from pathlib import Path

SERVICES = ("gateway", "controller", "trajectory", "ft_estimator", "recorder", "fri_mock", "scenario", "robot", "foxglove")
"""One user per service process (``robot``: the composed robot process; ``foxglove``: the live view, which sets the
controller's config and sends trajectory goals and cancels for whoever uses it); the router's ACL gives each its own keys."""
ROLES = ("operator", "viewer", "replay")
"""People: ``operator`` sends inputs, ``viewer`` only subscribes and reads, ``replay`` (``impctl replay``) publishes
recordings into the replay namespace (``replay/...``) and nowhere else."""
USERS = (*SERVICES, *ROLES)
DEFAULT_HOSTS = ("127.0.0.1", "::1", "localhost")


class SecretsError(RuntimeError):
    """The secrets folder cannot be made or read."""


@dataclass(frozen=True)
class Secrets:
    directory: Path

    @property
    def ca(self) -> Path:
        return self.directory / "ca.pem"

    @property
    def users_file(self) -> Path:
        return self.directory / "users.txt"

    def credentials(self, user: str) -> Path:
        return self.directory / "credentials" / f"{user}.toml"

    def zenoh_config(self, user: str) -> Path:
        return self.directory / "zenoh" / f"{user}.json5"


def _write_private(path: Path, data: bytes) -> None:
    """Create ``path`` with mode 0600 (never readable by others, not even for a moment)."""
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, data)
    finally:
        os.close(fd)
    tmp.replace(path)


def _name(common_name: str):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "impedance-stack"),
                      x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _key_pem(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())


def _issue(ca_cert, ca_key, common_name: str, *, hosts: tuple[str, ...] = (), server: bool, days: int = 825):
    """A leaf certificate signed by the CA: a server one for ``hosts``, or a client one named ``common_name``."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID

    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.UTC)
    builder = (x509.CertificateBuilder().subject_name(_name(common_name)).issuer_name(ca_cert.subject)
               .public_key(key.public_key()).serial_number(x509.random_serial_number())
               .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=days))
               .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
               .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH if server
                                                     else ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False))
    if hosts:
        names = []
        for host in hosts:
            try:
                names.append(x509.IPAddress(ipaddress.ip_address(host)))
            except ValueError:
                names.append(x509.DNSName(host))
        builder = builder.add_extension(x509.SubjectAlternativeName(names), critical=False)
    return builder.sign(ca_key, hashes.SHA256()), key


def make_ca(common_name: str = "impedance-stack local CA", days: int = 3650):
    """A self-signed certificate authority: (certificate, private key)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec

    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.UTC)
    cert = (x509.CertificateBuilder().subject_name(_name(common_name)).issuer_name(_name(common_name))
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False, key_agreement=False,
                                         encipher_only=False, decipher_only=False), critical=True)
            .sign(key, hashes.SHA256()))
    return cert, key


def write_ca(directory: Path, common_name: str = "impedance-stack local CA"):
    from cryptography.hazmat.primitives import serialization

    cert, key = make_ca(common_name)
    _write_private(directory / "ca.key", _key_pem(key))
    _write_private(directory / "ca.pem", cert.public_bytes(serialization.Encoding.PEM))
    return cert, key


def write_server_cert(directory: Path, ca_cert, ca_key, name: str, hosts: tuple[str, ...]) -> None:
    from cryptography.hazmat.primitives import serialization

    cert, key = _issue(ca_cert, ca_key, name, hosts=hosts, server=True)
    _write_private(directory / f"{name}.key", _key_pem(key))
    _write_private(directory / f"{name}.pem", cert.public_bytes(serialization.Encoding.PEM))


def _load_ca(directory: Path):
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    try:
        cert = x509.load_pem_x509_certificate((directory / "ca.pem").read_bytes())
        key = serialization.load_pem_private_key((directory / "ca.key").read_bytes(), password=None)
    except (OSError, ValueError) as exc:
        raise SecretsError(f"{directory}: the certificate authority (ca.pem, ca.key) cannot be read: {exc}; "
                           f"remove the folder to make new secrets") from None
    return cert, key


def read_users(path: Path) -> dict[str, str]:
    users = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.strip() and ":" in line:
            user, password = line.split(":", 1)
            users[user] = password
    return users


def ensure_secrets(directory: str | Path, hosts: tuple[str, ...] = ()) -> Secrets:
    """Make whatever of the layout above is missing; keep what is there. ``hosts``: further names or addresses
    the router's certificate must be valid for (a router that listens beyond loopback)."""
    from cryptography.hazmat.primitives import serialization

    directory = Path(directory).resolve()
    try:
        directory.mkdir(mode=0o700, parents=True, exist_ok=True)
        os.chmod(directory, 0o700)
        if (directory / "ca.pem").is_file():
            ca_cert, ca_key = _load_ca(directory)
        else:
            ca_cert, ca_key = write_ca(directory)
        if not (directory / "router.pem").is_file():
            write_server_cert(directory, ca_cert, ca_key, "router", tuple(dict.fromkeys((*DEFAULT_HOSTS, *hosts))))
        s = Secrets(directory)
        users = read_users(s.users_file) if s.users_file.is_file() else {}
        for user in USERS:
            users.setdefault(user, token.token_urlsafe(24))
        _write_private(s.users_file, "".join(f"{u}:{p}\n" for u, p in users.items()).encode())
        for user in USERS:
            cert_path = directory / "certs" / f"{user}.pem"
            if not cert_path.is_file():
                cert, key = _issue(ca_cert, ca_key, user, server=False)
                _write_private(directory / "certs" / f"{user}.key", _key_pem(key))
                _write_private(cert_path, cert.public_bytes(serialization.Encoding.PEM))
            if not s.credentials(user).is_file():
                _write_private(s.credentials(user), (
                    f"# Credentials of {user!r} for the secured router: point IMP_CREDENTIALS at this file.\n"
                    f'user = "{user}"\npassword = "{users[user]}"\nca = "../ca.pem"\n'
                    f'cert = "../certs/{user}.pem"\nkey = "../certs/{user}.key"\n').encode())
            if not s.zenoh_config(user).is_file():
                client = {"mode": "client", "scouting": {"multicast": {"enabled": False}},
                          "transport": {"auth": {"usrpwd": {"user": user, "password": users[user]}},
                                        "link": {"tls": {"root_ca_certificate": str(s.ca),
                                                         "connect_certificate": str(cert_path),
                                                         "connect_private_key": str(cert_path.with_suffix(".key")),
                                                         "enable_mtls": True}}}}
                _write_private(s.zenoh_config(user), json.dumps(client, indent=2).encode())
    except OSError as exc:
        raise SecretsError(f"{directory}: cannot write the secrets: {exc.strerror or exc}") from None
    return s
