"""Throwaway TLS certificates for the tests, made with the openssl command line.

``make_ca(d)`` makes a CA in ``d``; ``make_cert(d, name, ca)`` a certificate
signed by it, for DNS:localhost and IP:127.0.0.1, usable by a TLS server and
client.  EC P-256 keys, valid for two days, as ``deploy/zenoh/mksecrets.sh``
makes (ten years there).  Without openssl these raise: the tests that need
certificates fail rather than skip.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path
from typing import NamedTuple

__all__ = ["CA", "Cert", "make_ca", "make_cert", "make_server_certs", "SAN"]

SAN = "DNS:localhost,IP:127.0.0.1"
_EC = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]


class CA(NamedTuple):
    cert: Path  # PEM certificate: what clients trust (root_ca_certificate)
    key: Path  # PEM private key


class Cert(NamedTuple):
    cert: Path  # PEM certificate, signed by the CA
    key: Path  # PEM private key


def _openssl(*args: str) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise RuntimeError(
            "the openssl command is not installed: the TLS tests need it to make certificates"
        )
    r = subprocess.run([exe, *args], capture_output=True, text=True, timeout=30)
    if r.returncode != 0:
        raise RuntimeError(f"openssl {args[0]} failed ({r.returncode}): {r.stderr.strip()}")


def make_ca(directory: Path, name: str = "ca") -> CA:
    """A self-signed CA ``{name}.pem``/``{name}.key`` in ``directory``."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    ca = CA(d / f"{name}.pem", d / f"{name}.key")
    _openssl(
        "req",
        "-x509",
        *_EC,
        "-keyout",
        str(ca.key),
        "-out",
        str(ca.cert),
        "-days",
        "2",
        "-subj",
        "/CN=adp-test-ca",
        "-addext",
        "basicConstraints=critical,CA:TRUE",
        "-addext",
        "keyUsage=critical,keyCertSign,cRLSign",
    )
    return ca


def make_cert(
    directory: Path, name: str, ca: CA, common_name: str | None = None, san: str = SAN
) -> Cert:
    """``{name}.pem``/``{name}.key`` signed by ``ca``; subject CN ``common_name`` (default
    ``name``)."""
    d = Path(directory)
    out = Cert(d / f"{name}.pem", d / f"{name}.key")
    csr, ext, serial = d / f"{name}.csr", d / f"{name}.ext", d / f"{name}.srl"
    ext.write_text(
        "basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\n"
        f"extendedKeyUsage=serverAuth,clientAuth\nsubjectAltName={san}\n"
    )
    _openssl(
        "req",
        "-new",
        *_EC,
        "-keyout",
        str(out.key),
        "-out",
        str(csr),
        "-subj",
        f"/CN={common_name or name}",
    )
    _openssl(
        "x509",
        "-req",
        "-in",
        str(csr),
        "-CA",
        str(ca.cert),
        "-CAkey",
        str(ca.key),
        "-CAcreateserial",
        "-CAserial",
        str(serial),
        "-out",
        str(out.cert),
        "-days",
        "2",
        "-extfile",
        str(ext),
    )
    for p in (csr, ext, serial):
        p.unlink()
    return out


def make_server_certs(directory: Path) -> tuple[CA, Cert]:
    """A CA (``ca.pem``, ``ca.key``) and a server certificate (``server.pem``, ``server.key``) in
    ``directory``: the file names ``deploy/zenoh/mksecrets.sh`` uses, which keeps them."""
    ca = make_ca(directory)
    return ca, make_cert(directory, "server", ca, common_name="adp-router")
