"""``flycrane-gs certs``: a team's certificate authority and one TLS identity per member.

Zenoh's mutual TLS (docs/design.md §6) needs, for every member of
a team, a private key and a certificate signed by a CA that all members
trust. :func:`generate_team_certs` makes them with the ``cryptography``
package::

    flycrane-gs certs --team TEAM.toml --out DIR [--days N] [--host HOST | MEMBER=HOST ...]
                      [--endpoint MEMBER=tls/HOST:PORT ... [--install-dir DIR]] [--force]

Members of a team of N robots are ``agent0`` … ``agent<N-1>``, ``gs`` (the
ground station and its tools: commands, monitor, record, live), ``mocap`` (the
MoCap bridge, ``flycrane-gs mocap``, on the MoCap computer) and ``sitl`` (the
simulator, which stands in for the MoCap system and its bridge). The certificate of
member ``m`` of team ``T`` has the common name ``flycrane-T-m``
(:func:`common_name`): Zenoh's access control matches remote sessions on it
(``cert_common_names``, see :mod:`onboard.io.zenoh_config`).

Files written to ``DIR`` (created with mode 0700 if missing):

==========================  ======  ============================================
``ca.pem``                  0644    the team CA certificate (every member needs it)
``ca.key``                  0600    the CA key: only to issue certificates; keep it
                                    off the drones (move it offline after issuing)
``<member>.pem``            0644    the member's certificate (server + client auth)
``<member>.key``            0600    the member's private key (PKCS#8, ECDSA P-256)
``zenoh-<member>.json5``    0644    with ``--endpoint``: the member's Zenoh config
==========================  ======  ============================================

With ``--endpoint MEMBER=tls/HOST:PORT`` (repeatable) the command also writes
each member's Zenoh config (:func:`secure_team_configs`): MEMBER listens on
that locator, every member connects to every other member's locator (members
without one only connect), over mutual TLS with the team's access control
(:func:`onboard.io.zenoh_config.secure_peer_config`). The configs name the
files under ``--install-dir`` (where they will be installed on each machine,
e.g. ``/etc/flycrane/tls``; default: ``--out``).

Certificates are X.509 v3, ECDSA P-256 / SHA-256, valid from five minutes
ago (clock skew) for ``--days`` days (default 365). Member certificates carry
the subject alternative names Zenoh checks when it connects with
``verify_name_on_connect``: ``--host HOST`` adds HOST to every member,
``--host MEMBER=HOST`` to one member, and the host of a member's
``--endpoint`` is added to its own; a member given no host gets ``127.0.0.1``
and ``localhost`` (SITL and tests). HOST may be an IP address or a DNS name.

Existing files are never overwritten unless ``--force`` (then keys are
rewritten with mode 0600 whatever the old file's mode was). Errors name the
option or file concerned; the command exits 2 on bad usage, 1 when writing
fails.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import json
import os
import re
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from groundstation.usage import parse_with_team
from onboard.config import TeamConfig
from onboard.io.zenoh_config import (
    TlsIdentity,
    ZenohConfigError,
    member_common_name,
    secure_peer_config,
    team_members,
)

__all__ = [
    "DEFAULT_DAYS",
    "DEFAULT_HOSTS",
    "CertError",
    "TeamCerts",
    "certs_main",
    "common_name",
    "generate_team_certs",
    "member_names",
    "secure_team_configs",
    "team_cert_paths",
]

#: Validity of the CA and member certificates unless ``--days`` [days].
DEFAULT_DAYS = 365
#: Subject alternative names of a member given no ``--host``.
DEFAULT_HOSTS = ("127.0.0.1", "localhost")
#: Certificates start this long before "now" (clocks of the members may differ).
BACKDATE = dt.timedelta(minutes=5)
#: The longest validity accepted by ``--days`` (about 20 years).
MAX_DAYS = 7300

_LABEL = r"[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
#: A DNS host name: dot-separated labels of letters, digits and inner hyphens.
_DNS_RE = re.compile(rf"(?=.{{1,253}}$){_LABEL}(\.{_LABEL})*")


class CertError(ValueError):
    """A certificate request that cannot be honoured; the message names the option or file."""


def member_names(team: TeamConfig) -> list[str]:
    """Every member of ``team`` that needs an identity: ``agent0`` …, ``gs``, ``mocap``,
    ``sitl``."""
    return team_members(team.n_robots)


def common_name(team_name: str, member: str) -> str:
    """Certificate common name of ``member`` of team ``team_name``: ``flycrane-<team>-<member>``."""
    return member_common_name(team_name, member)


@dataclass(frozen=True)
class TeamCerts:
    """Paths of a team's CA and of each member's key and certificate."""

    directory: Path
    ca_certificate: Path
    ca_key: Path
    #: member → (private key, certificate)
    members: Mapping[str, tuple[Path, Path]]

    def key(self, member: str) -> Path:
        return self._member(member)[0]

    def certificate(self, member: str) -> Path:
        return self._member(member)[1]

    def identity(self, member: str) -> TlsIdentity:
        """``member``'s TLS files for :func:`onboard.io.zenoh_config.secure_peer_config`."""
        key, cert = self._member(member)
        return TlsIdentity(str(self.ca_certificate), str(key), str(cert))

    def _member(self, member: str) -> tuple[Path, Path]:
        try:
            return self.members[member]
        except KeyError:
            known = ", ".join(self.members)
            raise CertError(f"no identity for member {member!r} (known: {known})") from None


def team_cert_paths(team: TeamConfig, directory: Path) -> TeamCerts:
    """Where :func:`generate_team_certs` puts (or put) the files of ``team`` in ``directory``."""
    members = {m: (directory / f"{m}.key", directory / f"{m}.pem") for m in member_names(team)}
    return TeamCerts(directory, directory / "ca.pem", directory / "ca.key", members)


def generate_team_certs(
    team: TeamConfig,
    directory: str | os.PathLike[str],
    *,
    days: int = DEFAULT_DAYS,
    hosts: Sequence[str] = (),
    member_hosts: Mapping[str, Sequence[str]] | None = None,
    force: bool = False,
    now: dt.datetime | None = None,
) -> TeamCerts:
    """Write a team CA and a key + certificate for every member of ``team`` into ``directory``.

    ``hosts`` go into every member certificate, ``member_hosts[m]`` into member
    ``m``'s; a member with neither gets :data:`DEFAULT_HOSTS`. Raises
    :class:`CertError` (nothing written) when an argument is bad or, without
    ``force``, when any target file exists.
    """
    if isinstance(days, bool) or not isinstance(days, int) or not 1 <= days <= MAX_DAYS:
        raise CertError(f"--days: must be an integer in 1..{MAX_DAYS}, got {days!r}")
    out = Path(directory)
    paths = team_cert_paths(team, out)
    member_hosts = dict(member_hosts or {})
    unknown = sorted(set(member_hosts) - set(paths.members))
    if unknown:
        raise CertError(
            f"--host: unknown member {unknown[0]!r} (members: {', '.join(paths.members)})"
        )
    sans = {
        m: _subject_alt_names([*hosts, *member_hosts.get(m, ())] or list(DEFAULT_HOSTS))
        for m in paths.members
    }
    targets = [
        paths.ca_certificate,
        paths.ca_key,
        *(p for kc in paths.members.values() for p in kc),
    ]
    if out.exists() and not out.is_dir():
        raise CertError(f"--out: {out} exists and is not a directory")
    if not force:
        existing = [p for p in targets if p.exists() or p.is_symlink()]
        if existing:
            raise CertError(
                f"--out: {existing[0]} exists ({len(existing)} of the {len(targets)} files); "
                "refusing to overwrite keys (use --force to replace them)"
            )
    out.mkdir(mode=0o700, parents=True, exist_ok=True)

    start = (now or dt.datetime.now(dt.UTC)) - BACKDATE
    end = start + BACKDATE + dt.timedelta(days=days)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = _name(team.name, "ca")
    ca_cert = (
        _certificate(ca_name, ca_name, ca_key, start, end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_key_usage(cert_sign=True), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), False)
        .sign(ca_key, hashes.SHA256())
    )
    _write_key(paths.ca_key, ca_key)
    _write_public(paths.ca_certificate, ca_cert.public_bytes(serialization.Encoding.PEM))
    ca_ski = ca_cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    for member, (key_path, cert_path) in paths.members.items():
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            _certificate(_name(team.name, member), ca_name, key, start, end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(_key_usage(cert_sign=False), critical=True)
            .add_extension(
                x509.ExtendedKeyUsage(
                    [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
                ),
                critical=False,
            )
            .add_extension(x509.SubjectAlternativeName(sans[member]), critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), False)
            .add_extension(
                x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski), False
            )
            .sign(ca_key, hashes.SHA256())
        )
        _write_key(key_path, key)
        _write_public(cert_path, cert.public_bytes(serialization.Encoding.PEM))
    return paths


def secure_team_configs(
    team: TeamConfig,
    certs: TeamCerts,
    endpoints: Mapping[str, str],
    *,
    verify_name_on_connect: bool = True,
) -> dict[str, dict[str, Any]]:
    """Zenoh config of every member: a full mesh over mutual TLS with the team's ACL.

    ``endpoints[m]`` is the ``tls/HOST:PORT`` locator member ``m`` listens on;
    a member without one only connects. Every member connects to every other
    member's endpoint. Raises :class:`CertError` for an unknown member and
    :class:`~onboard.io.zenoh_config.ZenohConfigError` for a bad locator.
    """
    members = member_names(team)
    unknown = sorted(set(endpoints) - set(members))
    if unknown:
        raise CertError(
            f"--endpoint: unknown member {unknown[0]!r} (members: {', '.join(members)})"
        )
    for member, locator in endpoints.items():
        if not isinstance(locator, str) or not re.fullmatch(r"tls/\S+:[0-9]{1,5}", locator):
            raise CertError(f"--endpoint: {member}: expected tls/HOST:PORT, got {locator!r}")
    out: dict[str, dict[str, Any]] = {}
    for member in members:
        listen = [endpoints[member]] if member in endpoints else []
        connect = [e for other, e in endpoints.items() if other != member]
        out[member] = secure_peer_config(
            team.name,
            team.n_robots,
            member,
            certs.identity(member),
            listen,
            connect,
            verify_name_on_connect=verify_name_on_connect,
        )
    return out


def _name(team_name: str, member: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "flycrane"),
            x509.NameAttribute(NameOID.COMMON_NAME, common_name(team_name, member)),
        ]
    )


def _certificate(
    subject: x509.Name,
    issuer: x509.Name,
    key: ec.EllipticCurvePrivateKey,
    start: dt.datetime,
    end: dt.datetime,
) -> x509.CertificateBuilder:
    """``key``'s certificate for ``subject`` by ``issuer``, valid from ``start`` to ``end``,
    with a random serial number; extensions and the signature still to add."""
    return (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(issuer)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
    )


def _key_usage(cert_sign: bool) -> x509.KeyUsage:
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


def _subject_alt_names(hosts: Iterable[str]) -> list[x509.GeneralName]:
    names: list[x509.GeneralName] = []
    for host in dict.fromkeys(hosts):  # keep order, drop duplicates
        if not isinstance(host, str) or not host:
            raise CertError(f"--host: empty host name {host!r}")
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
            continue
        except ValueError:
            pass
        if not _DNS_RE.fullmatch(host):
            raise CertError(f"--host: not an IP address or DNS name: {host!r}")
        names.append(x509.DNSName(host))
    return names


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    data = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    _write(path, data, 0o600)


def _write_public(path: Path, data: bytes) -> None:
    _write(path, data, 0o644)


def _write(path: Path, data: bytes, mode: int) -> None:
    """Write ``data`` to ``path`` with ``mode`` from its first byte (never wider rights)."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.unlink(missing_ok=True)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    try:
        os.fchmod(fd, mode)  # the umask may have narrowed it; keys must be exactly 0600
        with os.fdopen(fd, "wb") as f:
            fd = -1
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        if fd >= 0:
            os.close(fd)
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)


# -- command line --------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="flycrane-gs certs",
        description=(
            "Create a team's TLS certificate authority and one key + certificate per member "
            "(agent0.., gs, mocap, sitl) for Zenoh mutual TLS and access control."
        ),
    )
    ap.add_argument("--team", required=True, metavar="FILE", help="team TOML file")
    ap.add_argument("--out", required=True, metavar="DIR", help="directory for the files")
    ap.add_argument(
        "--days",
        type=int,
        default=DEFAULT_DAYS,
        metavar="N",
        help=f"validity in days (default {DEFAULT_DAYS})",
    )
    ap.add_argument(
        "--host",
        action="append",
        default=[],
        metavar="[MEMBER=]HOST",
        help=(
            "subject alternative name (IP or DNS name) for every member, or MEMBER=HOST for one "
            "(repeatable; default 127.0.0.1 and localhost)"
        ),
    )
    ap.add_argument(
        "--endpoint",
        action="append",
        default=[],
        metavar="MEMBER=LOCATOR",
        help=(
            "also write zenoh-MEMBER.json5 for every member: MEMBER listens on LOCATOR "
            "(tls/HOST:PORT) and the others connect to it (repeatable; members without one "
            "only connect)"
        ),
    )
    ap.add_argument(
        "--install-dir",
        metavar="DIR",
        help=(
            "absolute directory where each member will find its files, written into the Zenoh "
            "configs (default: --out itself), e.g. /etc/flycrane/tls"
        ),
    )
    ap.add_argument(
        "--force", action="store_true", help="overwrite existing keys, certificates and configs"
    )
    return ap


def _split_member(option: str, text: str) -> tuple[str | None, str]:
    if "=" not in text:
        return None, text
    member, _, value = text.partition("=")
    if not member or not value:
        raise CertError(f"{option}: expected MEMBER=VALUE, got {text!r}")
    return member, value


def _locator_host(locator: str) -> str | None:
    """HOST of ``tls/HOST:PORT`` (``[v6]`` unbracketed); None if it is not of that form."""
    m = re.fullmatch(r"tls/(\[[^\]]+\]|[^:/\s]+):[0-9]{1,5}", locator)
    return None if m is None else m.group(1).strip("[]")


def certs_main(argv: Sequence[str]) -> int:
    """``flycrane-gs certs ...``; the exit status (0 written, 1 write failure, 2 bad usage)."""
    parsed = parse_with_team(_parser(), argv, lambda text: _fail(text, 2))
    if isinstance(parsed, int):
        return parsed
    args, team = parsed
    try:
        hosts: list[str] = []
        member_hosts: dict[str, list[str]] = {}
        for text in args.host:
            member, host = _split_member("--host", text)
            if member is None:
                hosts.append(host)
            else:
                member_hosts.setdefault(member, []).append(host)
        endpoints: dict[str, str] = {}
        for text in args.endpoint:
            member, locator = _split_member("--endpoint", text)
            if member is None:
                raise CertError(f"--endpoint: expected MEMBER=LOCATOR, got {text!r}")
            if member in endpoints:
                raise CertError(f"--endpoint: member {member!r} given twice")
            endpoints[member] = locator
            listen_host = _locator_host(locator)
            if listen_host is not None and listen_host not in member_hosts.get(member, []):
                member_hosts.setdefault(member, []).append(listen_host)
        out = Path(args.out)
        configs: dict[str, dict[str, Any]] = {}
        if args.install_dir is not None and not Path(args.install_dir).is_absolute():
            raise CertError(f"--install-dir: must be an absolute path, got {args.install_dir!r}")
        if args.install_dir is not None and not endpoints:
            raise CertError("--install-dir: only used with --endpoint (it goes into the configs)")
        if endpoints:
            install = Path(args.install_dir) if args.install_dir else out.resolve()
            paths = team_cert_paths(team, install)
            configs = secure_team_configs(team, paths, endpoints)
            if not args.force:
                for member in configs:
                    path = out / f"zenoh-{member}.json5"
                    if path.exists():
                        raise CertError(f"--out: {path} exists (use --force to replace it)")
        certs = generate_team_certs(
            team,
            out,
            days=args.days,
            hosts=hosts,
            member_hosts=member_hosts,
            force=args.force,
        )
        for member, conf in configs.items():
            text = json.dumps(conf, indent=2) + "\n"
            _write(out / f"zenoh-{member}.json5", text.encode(), 0o644)
    except (CertError, ZenohConfigError) as exc:
        return _fail(str(exc), 2)
    except OSError as exc:
        return _fail(f"--out: cannot write {exc.filename or args.out}: {exc.strerror or exc}", 1)
    print(f"team {team.name}: CA {certs.ca_certificate} (keep {certs.ca_key.name} offline)")
    for member, (key_path, cert_path) in certs.members.items():
        print(f"  {member}: {common_name(team.name, member)}  {key_path.name} {cert_path.name}")
    for member in configs:
        print(f"  zenoh-{member}.json5")
    silent = [m for m in configs if m not in endpoints]
    if len(silent) > 1:  # Zenoh peers do not relay: two connect-only members never meet
        print(
            f"flycrane-gs certs: warning: {', '.join(silent)} have no --endpoint and cannot "
            "reach each other (peers do not relay); give all but one of them an endpoint",
            file=sys.stderr,
        )
    return 0


def _fail(text: str, code: int) -> int:
    print(f"flycrane-gs certs: {text}", file=sys.stderr)
    return code
