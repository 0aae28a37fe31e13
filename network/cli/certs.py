"""CLI verb ``ncs certs DIR``: a CA and one TLS certificate per node, for runs across hosts.

``ncs certs DIR [--days N] [--force]`` writes ``DIR/ca.pem`` and, for each role (plant,
controller, shim, recorder, launcher), ``DIR/<role>.pem`` and ``DIR/<role>.key`` (mode 0600),
the certificate's common name being the role (:func:`network.security.make_certificates`).
The CA's private key is not kept: a set cannot be extended, only made anew. Give each host
``ca.pem`` and the files of the nodes it runs, and start those with ``ncs node NODE ...
--tls DIR`` on ``tls/HOST:PORT`` endpoints: a peer is admitted only with a certificate of
this CA, and may then do only what its role may (README, "Running across hosts").
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from controller.errors import UsageError


def write_certificates(directory: str | Path, days: int = 365, force: bool = False) -> list[Path]:
    """Make a fresh set of certificates in ``directory`` (created 0700 if missing).

    Parameters
    ----------
    directory : str or Path
    days : int
        Validity of the certificates.
    force : bool
        Replace a set already there (else :class:`UsageError`).

    Returns
    -------
    list of Path
        The files written.
    """
    from network.security import CA_FILE, make_certificates

    if days < 1:
        raise UsageError(f"--days: must be >= 1, got {days}")
    d = Path(directory)
    if (d / CA_FILE).exists() and not force:
        raise UsageError(f"{d / CA_FILE} exists: a set of certificates is there already (--force replaces it)")
    try:
        d.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"{d}: cannot create it ({exc.strerror or exc})") from None
    written = []
    for name, data in make_certificates(days=days).items():
        path = d / name
        mode = 0o600 if name.endswith(".key") else 0o644
        try:
            if path.exists():
                path.unlink()
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
            with os.fdopen(fd, "wb") as f:
                f.write(data)
        except OSError as exc:
            raise UsageError(f"{path}: cannot write it ({exc.strerror or exc})") from None
        written.append(path)
    return written


def _cmd_certs(args: argparse.Namespace) -> int:
    written = write_certificates(args.dir, args.days, args.force)
    print(f"ncs certs: {len(written)} files in {args.dir} (CA ca.pem; per node NODE.pem, NODE.key); "
          "copy ca.pem and each node's two files to its host, start it with --tls DIR")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``ncs certs``."""
    p = sub.add_parser("certs", help="make a CA and one TLS certificate per node (ncs node --tls DIR)")
    p.add_argument("dir", help="directory to write ca.pem, NODE.pem, NODE.key into")
    p.add_argument("--days", type=int, default=365, help="validity of the certificates (default 365)")
    p.add_argument("--force", action="store_true", help="replace a set of certificates already in DIR")
    p.set_defaults(func=_cmd_certs)
