"""Who may connect to the Floater's router and what each may do (``hsurf access``).

On the real Floater the Zenoh router listens on the WiFi interface with TLS, every client
authenticates with a user name and password (``transport/auth/usrpwd``), and the router's access
control (:func:`hsurf.launcher.access_control`) gives each user a role:

=========  ===================================================================================
role       may
=========  ===================================================================================
floater    everything (the Floater's own services)
agent      everything but the simulation truth (``sim/**``) and ``operator/**`` puts
service    everything but ``operator/**`` puts (the emulator, recorders)
operator   watch everything, put ``operator/command`` (command the swarm), nothing else
viewer     watch everything, put nothing
observer   everything (a developer's client)
=========  ===================================================================================

:func:`write_access` writes, in one folder: ``credentials.txt`` (the router's user:password
dictionary), ``router.json`` (the router's Zenoh settings: listen endpoints, TLS certificate and
key, the dictionary and the access control; for ``hsurf router --zenoh-config``) and one
``<user>.json`` per user (its user name, password and the CA certificate that the router's
certificate must chain to; for ``--zenoh-config`` of ``hsurf monitor``, ``record``, the nodes).
Every file is readable by its owner only. :func:`make_certificates` makes a private CA and the
router's certificate with ``openssl`` (see ``docs/operators.md`` for doing it by hand).
"""

from __future__ import annotations

import json
import secrets
import subprocess
from dataclasses import dataclass
from pathlib import Path

from hsurf.launcher import ROLE_FIELD, access_control

ROLES = ("floater", "agent", "service", "operator", "viewer", "observer")


@dataclass(frozen=True)
class TlsFiles:
    ca_cert: Path  # the CA every client trusts
    cert: Path  # the router's certificate (signed by the CA, names the Floater's address)
    key: Path  # the router's private key


def make_certificates(out: Path, hosts: list[str], *, days: int = 825) -> TlsFiles:
    """A private CA and a router certificate for ``hosts`` (IP addresses or DNS names), by
    ``openssl``; keys are EC P-256, readable by their owner only."""
    out.mkdir(parents=True, exist_ok=True)
    ca_key, ca_cert = out / "ca.key", out / "ca.crt"
    key, csr, cert = out / "router.key", out / "router.csr", out / "router.crt"
    san = ",".join(("IP:" if _is_ip(h) else "DNS:") + h for h in hosts)

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=60)

    run("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
        "-keyout", str(ca_key), "-out", str(ca_cert), "-days", str(days),
        "-subj", "/CN=H-SURF Floater CA")
    run("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
        "-keyout", str(key), "-out", str(csr), "-subj", f"/CN={hosts[0]}")
    ext = out / "router.ext"
    ext.write_text(f"subjectAltName={san}\nbasicConstraints=CA:FALSE\n"
                   "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth\n")
    run("x509", "-req", "-in", str(csr), "-CA", str(ca_cert), "-CAkey", str(ca_key),
        "-CAcreateserial", "-out", str(cert), "-days", str(days), "-extfile", str(ext))
    for f in (ca_key, key):
        f.chmod(0o600)
    csr.unlink()
    ext.unlink()
    return TlsFiles(ca_cert, cert, key)


def _is_ip(h: str) -> bool:
    import ipaddress

    try:
        ipaddress.ip_address(h.strip("[]"))
        return True
    except ValueError:
        return False


def write_access(out: Path, fleet: str, users: dict[str, str], *, listen: list[str],
                 tls: TlsFiles | None = None,
                 passwords: dict[str, str] | None = None) -> dict[str, Path]:
    """The router's and every user's Zenoh settings (see the module doc).

    ``users`` maps user names to roles (:data:`ROLES`); ``passwords`` defaults to a random one
    per user. Returns ``{"router": router.json, user: <user>.json ...}``."""
    bad = {u: r for u, r in users.items() if r not in ROLES}
    if bad:
        raise ValueError(f"unknown role(s) {bad}: allowed {', '.join(ROLES)}")
    for u in users:
        if not u or ":" in u or any(c.isspace() for c in u):
            raise ValueError(f"user name {u!r}: no spaces or ':'")
    out.mkdir(parents=True, exist_ok=True)
    pw = {u: (passwords or {}).get(u) or secrets.token_urlsafe(16) for u in users}
    dictionary = out / "credentials.txt"
    dictionary.write_text("".join(f"{u}:{pw[u]}\n" for u in users))
    dictionary.chmod(0o600)
    by_role = {r: [u for u, ur in users.items() if ur == r] for r in ROLES}
    router: dict[str, object] = {
        "listen/endpoints": listen,
        "transport/auth/usrpwd/dictionary_file": str(dictionary.resolve()),
        "access_control": access_control(fleet, by_role["agent"], operators=by_role["operator"],
                                         viewers=by_role["viewer"], services=by_role["service"]),
    }
    if tls is not None:
        router["transport/link/tls/listen_certificate"] = str(Path(tls.cert).resolve())
        router["transport/link/tls/listen_private_key"] = str(Path(tls.key).resolve())
    files: dict[str, Path] = {}
    rf = out / "router.json"
    rf.write_text(json.dumps(router, indent=1) + "\n")
    rf.chmod(0o600)
    files["router"] = rf
    for u in users:
        d: dict[str, object] = {"transport/auth/usrpwd/user": u,
                                "transport/auth/usrpwd/password": pw[u],
                                ROLE_FIELD: users[u]}  # what hsurf monitor's page offers
        if tls is not None:
            d["transport/link/tls/root_ca_certificate"] = str(Path(tls.ca_cert).resolve())
        f = out / f"{u}.json"
        f.write_text(json.dumps(d, indent=1) + "\n")
        f.chmod(0o600)
        files[u] = f
    return files
