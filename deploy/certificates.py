"""Certificates for a fleet on mutual TLS (``deploy/zenoh/fleet.json5``), made with openssl.

    python -m deploy.certificates --out DIR --robot robot1 --robot robot2=robot2.lan --client operator

Makes the fleet's CA in DIR (``ca.pem``, ``ca.key``) unless it is there already, then a key and
a certificate signed by it per robot and per client (``<name>.pem``, ``<name>.key``). A
robot's certificate has its robot id as common name, which the fleet example ties to
``neurit/<id>/**``; a client's has its name. ``NAME=HOST`` sets the subjectAltName that
``verify_name_on_connect`` checks (by default the name itself). Keys are readable by their
owner only. Copy ``ca.pem`` and a node's own pair to ``/etc/neurit/tls/`` on each node.
"""
from __future__ import annotations

import argparse
import logging
import subprocess
import sys
from pathlib import Path

from firmware_io.logs import setup_logging

log = logging.getLogger("neurit-certificates")

CA_DAYS = 3650
CERT_DAYS = 825


class CertificateError(RuntimeError):
    """openssl failed; the message is its first line of complaint."""


def _openssl(*args: str, cwd: Path) -> None:
    try:
        done = subprocess.run(["openssl", *args], cwd=cwd, capture_output=True, text=True)
    except FileNotFoundError:
        raise CertificateError("openssl is not installed") from None
    if done.returncode != 0:
        raise CertificateError(f"openssl {args[0]}: {(done.stderr.strip().splitlines() or ['failed'])[-1][:200]}")


def make_ca(directory: Path, name: str = "ca", common_name: str = "neurit-fleet-ca", days: int = CA_DAYS) -> Path:
    """The CA's ``<name>.pem`` and ``<name>.key`` in ``directory``, made unless both exist."""
    directory.mkdir(parents=True, exist_ok=True)
    if not ((directory / f"{name}.pem").exists() and (directory / f"{name}.key").exists()):
        _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", str(days), "-subj", f"/CN={common_name}",
                 "-keyout", f"{name}.key", "-out", f"{name}.pem", cwd=directory)
        (directory / f"{name}.key").chmod(0o600)
    return directory / f"{name}.pem"


def make_certificate(directory: Path, name: str, common_name: str, host: str, ca: str = "ca", days: int = CERT_DAYS) -> Path:
    """``<name>.pem`` and ``<name>.key`` in ``directory``, signed by the CA ``<ca>.pem``: CN
    ``common_name``, subjectAltName ``DNS:host``."""
    extension = directory / f"{name}.ext"
    extension.write_text(f"subjectAltName=DNS:{host}\n")
    try:
        _openssl("req", "-newkey", "rsa:2048", "-nodes", "-subj", f"/CN={common_name}", "-addext", f"subjectAltName=DNS:{host}",
                 "-keyout", f"{name}.key", "-out", f"{name}.csr", cwd=directory)
        _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key", "-CAcreateserial",
                 "-days", str(days), "-extfile", extension.name, "-out", f"{name}.pem", cwd=directory)
    finally:
        extension.unlink(missing_ok=True)
        (directory / f"{name}.csr").unlink(missing_ok=True)
    (directory / f"{name}.key").chmod(0o600)
    return directory / f"{name}.pem"


def _name_and_host(value: str) -> tuple[str, str]:
    name, _, host = value.partition("=")
    if not name or "/" in name or name.startswith("."):
        raise argparse.ArgumentTypeError(f"{value!r}: expected NAME or NAME=HOST")
    return name, host or name


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="deploy.certificates", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True, help="the folder for the CA and the certificates")
    parser.add_argument("--robot", action="append", type=_name_and_host, default=[], help="ID[=HOST]: a robot's certificate, CN = its robot id")
    parser.add_argument("--client", action="append", type=_name_and_host, default=[], help="NAME[=HOST]: a client's certificate")
    args = parser.parse_args(argv)
    setup_logging()
    try:
        make_ca(args.out)
        for name, host in args.robot + args.client:
            make_certificate(args.out, name, name, host)
            log.info("%s: %s.pem and %s.key (CN=%s, DNS:%s)", args.out, name, name, name, host)
    except (CertificateError, OSError) as exc:
        log.error("%s", exc)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
