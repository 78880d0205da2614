"""The team's PKI: a CA and one key and certificate per process (`sweepteam pki init`).

Every certificate is issued by the team CA, its common name naming the process's role and id
(`router`, `world`, `monitor`, `robot-<id>`, `observer`); the router's access control matches
those names (bus/zenoh_security.py, docs/security.md). Keys are ECDSA P-256, written PKCS#8
PEM with mode 0600; the layout of the directory is the one `bus.zenoh_security` reads.

The router's certificate names the hosts clients reach it by (localhost, 127.0.0.1 and ::1,
plus `--router-host`), since clients check the router's name; the others can only be used to
connect (client authentication), so a robot's key can never pose as the router.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import ipaddress
import json
import os
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from bus.zenoh_security import ca_file, cert_file, common_name, key_file, roster_file

__all__ = ["PkiError", "IssuedPki", "issue_pki", "identities"]

CA_NAME = "sweepteam team CA"
DEFAULT_DAYS = 365
LOOPBACK_HOSTS = ("localhost", "127.0.0.1", "::1")
_KEY_MODE = 0o600
_CERT_MODE = 0o644


class PkiError(ValueError):
    """A PKI that cannot be issued as asked; the message is one line."""


@dataclass(frozen=True, slots=True)
class IssuedPki:
    """What `issue_pki` wrote: the directory and the common names it issued, CA first."""

    out: Path
    names: tuple[str, ...]
    robots: tuple[int, ...]


def identities(robots: Iterable[int]) -> list[str]:
    """The common names of a team: router, world, monitor, robot-<id> per id, observer."""
    return [
        common_name("router"),
        common_name("world"),
        common_name("monitor"),
        *(common_name("robot", r) for r in robots),
        common_name("observer"),
    ]


def _check(robots: Sequence[int], days: int, router_hosts: Sequence[str]) -> None:
    if not robots:
        raise PkiError("--robots must be at least 1")
    if any(isinstance(r, bool) or not isinstance(r, int) or r < 1 for r in robots):
        raise PkiError(f"robot ids are ints >= 1, not {list(robots)!r}")
    if len(set(robots)) != len(robots):
        raise PkiError(f"a robot id appears twice in {list(robots)!r}")
    if days < 1:
        raise PkiError(f"--days must be at least 1, got {days}")
    for host in router_hosts:
        if not (_is_ip(host) or re.fullmatch(r"[A-Za-z0-9]([A-Za-z0-9.-]*[A-Za-z0-9])?", host)):
            raise PkiError(f"--router-host {host!r} is not a host name or an IP address")


def _is_ip(text: str) -> bool:
    try:
        ipaddress.ip_address(text)
    except ValueError:
        return False
    return True


def _existing(out: Path) -> list[Path]:
    if not out.exists():
        return []
    if not out.is_dir():
        raise PkiError(f"--out {out} is a file")
    return sorted(
        p for p in out.iterdir() if p.suffix in (".pem", ".key") or p.name == "roster.json"
    )


def issue_pki(
    out: Path,
    robots: Sequence[int],
    *,
    router_hosts: Sequence[str] = (),
    days: int = DEFAULT_DAYS,
    force: bool = False,
    now: dt.datetime | None = None,
) -> IssuedPki:
    """Write a team CA and a key + certificate for every process of a team of `robots` into
    `out` (layout: bus/zenoh_security.py). Refuses to replace an existing PKI unless `force`.

    Raises PkiError with one line on bad input."""
    robots = list(robots)
    _check(robots, days, router_hosts)
    out = Path(out)
    found = _existing(out)
    if found and not force:
        raise PkiError(
            f"--out {out} already holds a PKI ({found[0].name}, ...); --force replaces it"
        )
    for old in found:  # nothing of the replaced PKI stays behind (a robot-8 of the old CA)
        old.unlink()
    if not out.exists():
        out.mkdir(parents=True)
        os.chmod(out, 0o700)  # the keys' directory: its owner only
    start = (now or dt.datetime.now(dt.UTC)) - dt.timedelta(minutes=5)  # allow a little skew
    end = start + dt.timedelta(days=days)

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, CA_NAME)])
    ca_cert = (
        _builder(ca_subject, ca_subject, ca_key.public_key(), start, end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_usage(cert_sign=True), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), False)
        .sign(ca_key, hashes.SHA256())
    )
    _write_key(out / "ca.key", ca_key)
    _write(ca_file(out), ca_cert.public_bytes(serialization.Encoding.PEM), _CERT_MODE)
    names = identities(robots)
    for name in names:
        key = ec.generate_private_key(ec.SECP256R1())
        subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
        builder = (
            _builder(subject, ca_subject, key.public_key(), start, end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(_usage(), critical=True)
            .add_extension(
                x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), False
            )
        )
        if name == "router":
            builder = builder.add_extension(
                x509.ExtendedKeyUsage(
                    [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
                ),
                critical=False,
            ).add_extension(_alt_names([*LOOPBACK_HOSTS, *router_hosts]), critical=False)
        else:
            builder = builder.add_extension(
                x509.ExtendedKeyUsage([ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False
            )
        cert = builder.sign(ca_key, hashes.SHA256())
        _write_key(key_file(out, name), key)
        _write(cert_file(out, name), cert.public_bytes(serialization.Encoding.PEM), _CERT_MODE)
    roster = {"robots": sorted(robots), "names": names, "not_after": end.isoformat()}
    _write(roster_file(out), (json.dumps(roster, indent=2) + "\n").encode(), _CERT_MODE)
    return IssuedPki(out=out, names=("ca", *names), robots=tuple(sorted(robots)))


def _builder(
    subject: x509.Name, issuer: x509.Name, public_key, start: dt.datetime, end: dt.datetime
) -> x509.CertificateBuilder:
    return (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(issuer)
        .public_key(public_key)
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
    )


def _usage(*, cert_sign: bool = False) -> x509.KeyUsage:
    return x509.KeyUsage(
        digital_signature=not cert_sign,
        content_commitment=False,
        key_encipherment=False,
        data_encipherment=False,
        key_agreement=False,
        key_cert_sign=cert_sign,
        crl_sign=cert_sign,
        encipher_only=False,
        decipher_only=False,
    )


def _alt_names(hosts: Iterable[str]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for host in dict.fromkeys(hosts):
        if _is_ip(host):
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        else:
            names.append(x509.DNSName(host))
    return x509.SubjectAlternativeName(names)


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    data = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    _write(path, data, _KEY_MODE)


def _write(path: Path, data: bytes, mode: int) -> None:
    """Write `data` to `path` created with `mode` from the start (a key is never readable by
    others, not even for a moment), replacing what was there."""
    tmp = path.with_name(path.name + ".tmp")
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(tmp, mode)  # whatever the umask made of it
    tmp.replace(path)
