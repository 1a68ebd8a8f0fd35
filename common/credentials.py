"""A run's credentials: one certificate authority per run folder and one certificate per
role process, with the role in the common name (router, env, master, slave-K, or
slaves-LO-HI for a process hosting a group of slaves; common/roles.py), made with the
`cryptography` package. A role loads a bundle (CA, its certificate, its key) and checks it
here first, so a bad one is a one-line error rather than zenoh's "Unable to connect".

The bus itself (TLS, mutual authentication, access control by common name) is zenoh's:
this module only makes and reads the files. It reads the clock (validity windows), so
it is shell, not pure core.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
import stat
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from dsarsa.common.errors import ConfigError, require
from dsarsa.common.fileio import atomic_write, read_bounded
from dsarsa.common.roles import MAX_K, slaves_name

FORMAT = "dsarsa-credentials/1"
FOLDER = "credentials"
CA_DAYS = 3650
LEAF_DAYS = 825
MAX_BUNDLE = 64 << 10  # bytes: a bundle is three PEM blocks, a few KiB
_SLACK = dt.timedelta(minutes=5)  # not_before this far back: clocks of two hosts differ


def role_name(role: str, k: int | Sequence[int] | None = None) -> str:
    """The common name of a role's certificate: router, env, master, slave-K, or
    slaves-LO-HI for a group of slaves in one process (`k` the group's ks)."""
    require(role in ("router", "env", "master", "slave"), f"--role must be router, env, master or slave, got {role!r}")
    require(
        (role == "slave") == (k is not None),
        f"--k goes with --role slave (and only with it), got role {role!r} and k {k}",
    )
    if role != "slave":
        return role
    ks = (k,) if isinstance(k, int) else tuple(k or ())
    require(all(0 <= x <= MAX_K for x in ks), f"--k must be in [0, {MAX_K}], got {k}")
    return slaves_name(ks)


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def _pem(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def _key_pem(key) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def _private_folder(folder: Path) -> None:
    """Refuse a credentials folder another user could have planted or can read."""
    st = folder.lstat()
    require(stat.S_ISDIR(st.st_mode), f"credentials folder {str(folder)!r} is not a folder")
    require(
        st.st_uid == os.getuid() and not st.st_mode & 0o077,
        f"credentials folder {str(folder)!r} must be ours and mode 0700 (it is "
        f"{oct(st.st_mode & 0o777)}, owner uid {st.st_uid}): another user could have planted its CA",
    )


def _usage(ca: bool) -> x509.KeyUsage:
    return x509.KeyUsage(
        digital_signature=True,
        key_cert_sign=ca,
        crl_sign=ca,
        content_commitment=False,
        key_encipherment=False,
        data_encipherment=False,
        key_agreement=False,
        encipher_only=False,
        decipher_only=False,
    )


def _san(host: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


@dataclass(frozen=True)
class Bundle:
    """What one role needs on the bus: the run's CA, its certificate and its key (PEM)."""

    role: str
    ca: bytes
    cert: bytes
    key: bytes

    def save(self, path: Path) -> None:
        doc = {
            "format": FORMAT,
            "role": self.role,
            "ca": self.ca.decode(),
            "cert": self.cert.decode(),
            "key": self.key.decode(),
        }
        atomic_write(path, json.dumps(doc, indent=1).encode(), 0o600)  # a private key: 0600 from creation

    @classmethod
    def load(cls, path: str | Path) -> Bundle:
        data = read_bounded(path, MAX_BUNDLE, "--credentials")
        try:
            doc = json.loads(data)
        except (ValueError, RecursionError) as exc:
            raise ConfigError(f"--credentials {str(path)!r}: not a bundle ({type(exc).__name__})") from None
        require(isinstance(doc, dict) and doc.get("format") == FORMAT, f"--credentials {path}: not a {FORMAT} bundle")
        fields = ("role", "ca", "cert", "key")
        require(
            all(isinstance(doc.get(f), str) for f in fields),
            f"--credentials {path}: a bundle needs the strings {', '.join(fields)}",
        )
        return cls(doc["role"], doc["ca"].encode(), doc["cert"].encode(), doc["key"].encode())

    def certificate(self) -> x509.Certificate:
        return x509.load_pem_x509_certificate(self.cert)

    def check(self, role: str, host: str | None = None, now: dt.datetime | None = None) -> None:
        """Refuse, with the reason, a bundle zenoh would refuse or that names another role:
        unreadable PEM, outside its validity window, not issued by its CA, another common
        name, a key that is not the certificate's, or (the router) `host` missing from
        its subject alternative names."""
        now = now or _now()
        try:
            cert, ca = self.certificate(), x509.load_pem_x509_certificate(self.ca)
            key = serialization.load_pem_private_key(self.key, password=None)
        except (ValueError, TypeError) as exc:
            raise ConfigError(f"credentials of {self.role!r}: unreadable PEM ({exc})") from None
        cn = next((a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)), None)
        stamp = "%Y-%m-%d %H:%M:%SZ"
        for what, c in (("certificate", cert), ("CA", ca)):
            if now < c.not_valid_before_utc:
                raise ConfigError(
                    f"credentials of {cn!r}: the {what} is not valid before "
                    f"{c.not_valid_before_utc:{stamp}} (now {now:{stamp}}; check the clock)"
                )
            if now >= c.not_valid_after_utc:
                raise ConfigError(
                    f"credentials of {cn!r}: the {what} expired at "
                    f"{c.not_valid_after_utc:{stamp}} (now {now:{stamp}}); issue new ones"
                )
        try:
            cert.verify_directly_issued_by(ca)
        except (ValueError, TypeError, InvalidSignature):
            raise ConfigError(f"credentials of {cn!r}: the certificate is not issued by the bundle's CA") from None
        require(cn == role, f"credentials name {cn!r}, but this role is {role!r}")
        spki = (serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)
        require(
            key.public_key().public_bytes(*spki) == cert.public_key().public_bytes(*spki),
            f"credentials of {cn!r}: the key is not the certificate's",
        )
        if host is not None:
            try:
                san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
            except x509.ExtensionNotFound:
                san = x509.SubjectAlternativeName([])
            require(
                _san(host) in san,
                f"credentials of {cn!r}: the certificate does not name the host {host!r} the roles connect to",
            )


class Authority:
    """The run's certificate authority, kept in RUN_DIR/credentials (ca.pem, ca.key)."""

    def __init__(self, folder: Path, cert: x509.Certificate, key):
        self.folder, self.cert, self.key = folder, cert, key

    @classmethod
    def open(cls, run_dir: str | Path, now: dt.datetime | None = None) -> Authority:
        """The run folder's CA; a new one if it has none (a run folder is one trust domain)."""
        folder = Path(run_dir) / FOLDER
        try:
            folder.mkdir(mode=0o700, parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"credentials folder {str(folder)!r}: cannot make it ({exc.strerror})") from None
        _private_folder(folder)
        cert_path, key_path = folder / "ca.pem", folder / "ca.key"
        if cert_path.exists() or key_path.exists():
            try:
                cert = x509.load_pem_x509_certificate(read_bounded(cert_path, MAX_BUNDLE, "CA"))
                key = serialization.load_pem_private_key(read_bounded(key_path, MAX_BUNDLE, "CA key"), password=None)
            except (OSError, ValueError, TypeError) as exc:
                raise ConfigError(
                    f"credentials in {folder}: the CA cannot be read "
                    f"({type(exc).__name__}: {exc}); move the folder away to start anew"
                ) from None
            return cls(folder, cert, key)
        now = now or _now()
        key = ec.generate_private_key(ec.SECP256R1())
        name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"dsarsa run CA {os.urandom(4).hex()}")])
        cert = (
            x509.CertificateBuilder()
            .subject_name(name)
            .issuer_name(name)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - _SLACK)
            .not_valid_after(now + dt.timedelta(days=CA_DAYS))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(_usage(ca=True), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256())
        )
        atomic_write(key_path, _key_pem(key), 0o600)
        atomic_write(cert_path, _pem(cert))
        return cls(folder, cert, key)

    def issue(
        self,
        name: str,
        hosts: tuple[str, ...] = (),
        not_before: dt.datetime | None = None,
        not_after: dt.datetime | None = None,
    ) -> Bundle:
        """A new certificate for role `name` (its common name); `hosts` go into the subject
        alternative names of a router's certificate, which clients verify on connect."""
        now = _now()
        key = ec.generate_private_key(ec.SECP256R1())
        server = name == "router"
        ekus = (
            [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
            if server
            else [ExtendedKeyUsageOID.CLIENT_AUTH]
        )
        sans = [x509.DNSName(name)] + [_san(h) for h in dict.fromkeys(hosts)]
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
            .issuer_name(self.cert.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(not_before or now - _SLACK)
            .not_valid_after(not_after or now + dt.timedelta(days=LEAF_DAYS))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(_usage(ca=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage(ekus), critical=False)
            .add_extension(x509.SubjectAlternativeName(sans), critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(self.key.public_key()), critical=False)
            .sign(self.key, hashes.SHA256())
        )
        return Bundle(name, _pem(self.cert), _pem(cert), _key_pem(key))

    def bundle(self, name: str, hosts: tuple[str, ...] = ()) -> Path:
        """RUN_DIR/credentials/NAME.json: reused while it checks (valid, this CA, this name,
        the hosts named), issued anew otherwise."""
        path = self.folder / f"{name}.json"
        if path.exists():
            try:
                old = Bundle.load(path)
                for host in hosts or (None,):
                    old.check(name, host)
                if old.ca == _pem(self.cert):
                    return path
            except ConfigError:
                pass  # stale or foreign: issue a new one
        self.issue(name, hosts).save(path)
        return path
