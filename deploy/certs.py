"""Certificates for TLS between a deployment's routers: one CA, one certificate per host.

Made with the ``cryptography`` library (no hand-written crypto): an ECDSA P-256 CA that
signs, for each host, a leaf certificate whose subject common name is the host's name
(the name a router's ``access_control`` policy knows that router by, through
``cert_common_names``) and whose subject alternative names are the host's name and IP
address (what a connecting router checks with ``verify_name_on_connect``). Each leaf
serves for both ends of a link (``serverAuth`` and ``clientAuth``): a router listens with
it and connects with it, so both sides of every router-to-router link prove who they
are (mutual TLS). Private keys are written with mode 0600.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
from dataclasses import dataclass
from pathlib import Path

VALID_DAYS = 30
"""How long a deployment's certificates are valid (days from their creation)."""


@dataclass(frozen=True)
class CertFiles:
    """The PEM files of one host.

    Attributes
    ----------
    ca : Path
        The deployment's CA certificate (public; every host gets the same one).
    cert, key : Path
        This host's certificate and its private key (mode 0600).
    """

    ca: Path
    cert: Path
    key: Path


def _write(path: Path, data: bytes, private: bool) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600 if private else 0o644)


class Authority:
    """A fresh certificate authority for one deployment.

    Parameters
    ----------
    name : str
        The CA's common name (e.g. ``driftswarm <scenario> CA``).
    """

    def __init__(self, name: str) -> None:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import NameOID

        self._key = ec.generate_private_key(ec.SECP256R1())
        subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
        now = dt.datetime.now(dt.UTC)
        self._cert = (
            x509.CertificateBuilder()
            .subject_name(subject).issuer_name(subject)
            .public_key(self._key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=VALID_DAYS))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True,
                                         crl_sign=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False,
                                         decipher_only=False), critical=True)
            .sign(self._key, hashes.SHA256())
        )

    def ca_pem(self) -> bytes:
        """The CA certificate, PEM."""
        from cryptography.hazmat.primitives import serialization

        return self._cert.public_bytes(serialization.Encoding.PEM)

    def issue(self, common_name: str, addresses: tuple[str, ...] = ()) -> tuple[bytes, bytes]:
        """A leaf certificate and its private key, PEM.

        Parameters
        ----------
        common_name : str
            Subject CN; also a DNS subject alternative name.
        addresses : tuple of str
            IP addresses (v4 or v6) and further DNS names for the subject alternative
            names.

        Returns
        -------
        (bytes, bytes)
            The certificate and the PKCS#8 private key, PEM.
        """
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

        key = ec.generate_private_key(ec.SECP256R1())
        names: list[x509.GeneralName] = [x509.DNSName(common_name)]
        for a in addresses:
            try:
                names.append(x509.IPAddress(ipaddress.ip_address(a)))
            except ValueError:
                names.append(x509.DNSName(a))
        now = dt.datetime.now(dt.UTC)
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
            .issuer_name(self._cert.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=VALID_DAYS))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName(names), critical=False)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                  ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .sign(self._key, hashes.SHA256())
        )
        key_pem = key.private_bytes(serialization.Encoding.PEM,
                                    serialization.PrivateFormat.PKCS8,
                                    serialization.NoEncryption())
        return cert.public_bytes(serialization.Encoding.PEM), key_pem

    def write_host(self, folder: Path, common_name: str,
                   addresses: tuple[str, ...] = ()) -> CertFiles:
        """Write ``ca.pem``, ``<cn>.pem`` and ``<cn>.key`` (0600) into ``folder``."""
        cert, key = self.issue(common_name, addresses)
        files = CertFiles(folder / "ca.pem", folder / f"{common_name}.pem",
                          folder / f"{common_name}.key")
        _write(files.ca, self.ca_pem(), private=False)
        _write(files.cert, cert, private=False)
        _write(files.key, key, private=True)
        return files


def tls_config(files: CertFiles) -> dict[str, object]:
    """The ``transport/link/tls`` section of a router's zenoh config for mutual TLS.

    The router listens and connects with the same certificate, trusts only the
    deployment's CA, demands a certificate from every TLS peer (``enable_mtls``) and
    checks that a router it connects to is the host it dialled (``verify_name_on_connect``).
    """
    return {
        "root_ca_certificate": str(files.ca),
        "listen_certificate": str(files.cert),
        "listen_private_key": str(files.key),
        "connect_certificate": str(files.cert),
        "connect_private_key": str(files.key),
        "enable_mtls": True,
        "verify_name_on_connect": True,
    }
