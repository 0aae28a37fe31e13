"""Who may say what in a run: per-run credentials, Zenoh access control, TLS certificates.

Every session of a run carries a role (``plant``, ``controller``, ``shim``, ``recorder``,
``launcher``). Two mechanisms of Zenoh itself guard the run (ECOSYSTEM.md, "Zenoh"):

* **Authentication.** ``ncs run`` makes a user and a random password per role for each run
  (Zenoh's user-password authentication, ``transport/auth/usrpwd`` with a dictionary file);
  a peer that cannot show one is refused when it connects to any node. Nodes started by hand
  on several hosts use TLS with mutual authentication instead (``ncs certs DIR``: a CA and one
  certificate per role, common name = role; ``ncs node ... --tls DIR``).
* **Access control** (``access_control``, default deny). Each role may put only on the keys
  of its role (:func:`put_keys`) and subscribe only to what it reads (:func:`subscribe_keys`);
  everything else from it is dropped by the receiving session.

Zenoh's user-password check runs one way: the session that accepts a connection learns the
opener's user name, the opener learns nothing of the acceptor. A node receives from the
nodes it connected to over those links, so the run also gives each role a random Zenoh id
(kept with the passwords, never on a command line), and the access control knows a role by
its user name *or* its id. With TLS both ends of a link see the other's certificate, and
roles are known by common name alone.

This module only builds dictionaries and bytes; writing files is the shell's
(:mod:`network.launcher`, :mod:`network.cli.certs`), reading them the session's
(:mod:`network.session`).
"""

from __future__ import annotations

import datetime
import json
import secrets
from dataclasses import dataclass, field

from controller.errors import InputError
from network.keys import Keys

ROLES = ("plant", "controller", "shim", "recorder", "launcher")
CERT_ROLES = ROLES  # ``ncs certs`` makes one certificate per role
DICTIONARY_FILE = "usrpwd.txt"  # in a credentials directory: ``user:password`` per line
CREDENTIALS_FILE = "credentials.json"  # in a credentials directory: passwords and Zenoh ids
CA_FILE = "ca.pem"  # in a TLS directory, beside ``<role>.pem`` and ``<role>.key``
# every kind of message Zenoh's access control knows (zenoh-config 1.10, AclMessage)
ACL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")


class SecurityError(InputError):
    """Credentials or certificates that cannot be used (missing file, unknown role, bad TLS endpoint)."""


def check_role(role: str) -> str:
    """``role`` itself if it is one of :data:`ROLES`, else :class:`SecurityError`."""
    if role not in ROLES:
        raise SecurityError(f"role {role!r}: one of {', '.join(ROLES)}")
    return role


# -- who may say what ------------------------------------------------------------------------------
# The control verbs (issue 28): the key each is said on (under ``ncs/<run>/control/``) and the
# roles that may say it. A node acts on a verb only when it comes on its key, and the access
# control lets no other role put on that key (:func:`put_keys`), so no node can stop, abort or
# end another by a verb on a key of its own (``control/ready``, ``control/status``). With a
# launcher it alone says go, stop and abort (and asks ``where``); without one (nodes started by
# hand) only the plant says stop, at the end of its steps (:data:`HAND_STARTED_VERBS`).
CONTROL_VERBS: dict[str, tuple[str, tuple[str, ...]]] = {
    "go": ("go", ("launcher",)),
    "stop": ("stop", ("launcher",)),
    "abort": ("stop", ("launcher",)),
    "where": ("stop", ("launcher",)),
    "exit": ("exit", ("recorder",)),
}
HAND_STARTED_VERBS: dict[str, tuple[str, tuple[str, ...]]] = {
    "stop": ("stop", ("plant",)),
    "exit": ("exit", ("recorder",)),
}


def control_verbs(launcher: bool = True) -> dict[str, tuple[str, tuple[str, ...]]]:
    """Verb -> (its key under ``control/``, the roles that may say it), with or without a launcher."""
    return CONTROL_VERBS if launcher else HAND_STARTED_VERBS


def verb_allowed(verb: str, key_chunk: str, launcher: bool = True) -> bool:
    """Whether ``verb``, arriving on ``control/<key_chunk>``, is acted on (its key, :func:`control_verbs`)."""
    entry = control_verbs(launcher).get(verb)
    return entry is not None and entry[0] == key_chunk


def _control_put_keys(keys: Keys, role: str, launcher: bool) -> list[str]:
    """The ``control/<verb key>`` keys ``role`` may put on: those of the verbs it may say."""
    chunks = sorted({k for k, roles in control_verbs(launcher).values() if role in roles})
    return [f"{keys.root}/control/{c}" for c in chunks]


def put_keys(keys: Keys, role: str, launcher: bool = True) -> list[str]:
    """The key expressions ``role`` may put on (read from the node programs).

    Parameters
    ----------
    keys : Keys
        The run's keys.
    role : str
        One of :data:`ROLES`.
    launcher : bool
        Whether a launcher supervises the run. Without one (nodes started by hand) the plant
        tells the controller and the shim to stop (``control/stop``); with one, only the
        launcher does.

    Returns
    -------
    list of str
        Every role may also put its own ``<role>/event``, ``diag`` and ``report`` and say
        ``control/ready`` and ``control/status``. The plant puts the uplink's first hop and
        the telemetry, the controller the downlink's first hop and its design, the shim both
        second hops, the drop notices and the recorder's copy of each hop (``shim/hops``); the
        keys of the control verbs are their senders' alone (:data:`CONTROL_VERBS`: the
        launcher ``control/go`` and ``control/stop``, the recorder ``control/exit``; without a
        launcher the plant ``control/stop``); the plant, the shim and the controller answer the
        launcher's ``where`` on ``control/where``. Nobody puts ``meta`` (the recorder writes it
        into the file only).
    """
    check_role(role)
    r = keys.root
    own = {
        "plant": [keys.tx_uplink, keys.telemetry],
        "controller": [keys.tx_downlink, keys.design],
        "shim": [keys.rx_uplink, keys.rx_downlink, keys.drop_uplink, keys.drop_downlink, keys.shim_hops],
        "recorder": [],
        "launcher": [],
    }[role] + _control_put_keys(keys, role, launcher)
    where = [keys.control_where] if role in ("plant", "controller", "shim") else []
    return own + where + [keys.event(role), keys.diag(role), keys.report(role), keys.control_ready,
                          f"{r}/control/status"]


def subscribe_keys(keys: Keys, role: str) -> list[str]:
    """The key expressions ``role`` may subscribe to (what its program reads).

    The recorder and the launcher read everything of the run; the plant the downlink's second
    hop, the drop notices and the design; the controller the uplink's second hop; the shim both
    first hops; each of them the control messages.
    """
    check_role(role)
    r = keys.root
    if role in ("recorder", "launcher"):
        return [keys.all]
    own = {
        "plant": [f"{r}/rx/downlink/**", keys.drop_uplink, keys.drop_downlink, keys.design],
        "controller": [f"{r}/rx/uplink/**"],
        "shim": [f"{r}/tx/**"],
    }[role]
    return own + [f"{r}/control/*"]


def access_control(keys: Keys, subjects: dict[str, list[dict]], launcher: bool = True) -> dict:
    """Zenoh's ``access_control`` section for a run: default deny, one policy per role.

    A session applies it to what it receives from each remote session (``ingress``): a put on
    a key that is not of the sender's role, a subscriber on what the role does not read, or
    anything from a session that matches no subject, is dropped. What a session sends
    (``egress``) is allowed anywhere under the run's root: it only reaches the subscribers that
    the other side's ingress let through.

    Parameters
    ----------
    keys : Keys
    subjects : dict of str to list of dict
        Role -> the Zenoh subjects it is known by, each a dict of subject properties, e.g.
        ``[{"usernames": ["plant"]}, {"zids": ["1f..."]}]`` or ``[{"cert_common_names":
        ["plant"]}]``; the properties of one dict must all hold, any dict will do.
    launcher : bool
        See :func:`put_keys`.

    Returns
    -------
    dict
        For ``access_control`` (JSON).
    """
    rules, subs, policies = [], [], []
    liveliness_watch = [f"{keys.root}/alive/*"]
    for role, props in subjects.items():
        check_role(role)
        rules += [
            {"id": f"{role}-put", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
             "key_exprs": put_keys(keys, role, launcher)},
            {"id": f"{role}-sub", "messages": ["declare_subscriber"], "flows": ["ingress"],
             "permission": "allow", "key_exprs": subscribe_keys(keys, role)},
            {"id": f"{role}-alive", "messages": ["liveliness_token"], "flows": ["ingress"],
             "permission": "allow", "key_exprs": [f"{keys.root}/alive/{role}"]},
            {"id": f"{role}-watch", "messages": ["declare_liveliness_subscriber", "liveliness_query"],
             "flows": ["ingress"], "permission": "allow", "key_exprs": liveliness_watch},
            {"id": f"{role}-egress", "messages": list(ACL_MESSAGES), "flows": ["egress"],
             "permission": "allow", "key_exprs": [keys.all]},
        ]
        ids = []
        for i, p in enumerate(props):
            ids.append(f"{role}-{i}")
            subs.append({"id": ids[-1], **p})
        policies.append({"id": role, "rules": [f"{role}-{k}" for k in ("put", "sub", "alive", "watch", "egress")],
                         "subjects": ids})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subs,
            "policies": policies}


# -- per-run credentials ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Credentials:
    """The secrets of one run: a password and a Zenoh id per role.

    Parameters
    ----------
    passwords : dict of str to str
        Role (= user name) -> password.
    zids : dict of str to str
        Role -> the Zenoh id its session takes (hex).
    launcher : bool
        Whether a launcher supervises the run (see :func:`put_keys`).
    """

    passwords: dict[str, str]
    zids: dict[str, str]
    launcher: bool = True

    def dictionary(self) -> str:
        """The text of Zenoh's user-password dictionary file: ``user:password`` per line."""
        return "".join(f"{role}:{pw}\n" for role, pw in self.passwords.items())

    def to_json(self) -> str:
        """The text of :data:`CREDENTIALS_FILE`."""
        return json.dumps({"passwords": self.passwords, "zids": self.zids, "launcher": self.launcher})

    @classmethod
    def from_json(cls, text: str) -> "Credentials":
        """The credentials written by :meth:`to_json`; :class:`SecurityError` if they are not."""
        try:
            d = json.loads(text)
            return cls(dict(d["passwords"]), dict(d["zids"]), bool(d.get("launcher", True)))
        except (ValueError, KeyError, TypeError) as exc:
            raise SecurityError(f"not a credentials file ({exc})") from None

    def subjects(self) -> dict[str, list[dict]]:
        """Role -> its subjects: by user name (links it opened) or Zenoh id (links it accepted)."""
        return {role: [{"usernames": [role]}, {"zids": [self.zids[role]]}] for role in self.passwords}


def _zid() -> str:
    # a Zenoh id is up to 16 bytes of hex; a leading zero would be dropped when it is printed
    while True:
        z = secrets.token_hex(16)
        if z[0] != "0":
            return z


def new_credentials(roles: tuple[str, ...] = ROLES) -> Credentials:
    """Fresh random credentials for one run (128-bit passwords and Zenoh ids, :mod:`secrets`)."""
    return Credentials({check_role(r): secrets.token_hex(16) for r in roles}, {r: _zid() for r in roles})


# -- a session's security entries -------------------------------------------------------------------
@dataclass(frozen=True)
class SessionSecurity:
    """What one session needs to take part in a secured run.

    Parameters
    ----------
    role : str
    entries : list of (str, object)
        Zenoh configuration entries (key, JSON value), inserted after the connection defaults.
    tls : bool
        Whether its endpoints must be ``tls/``.
    """

    role: str
    entries: list[tuple[str, object]] = field(default_factory=list)
    tls: bool = False


def session_security(keys: Keys, role: str, creds: Credentials | None = None,
                     dictionary_path: str | None = None, tls_dir: str | None = None) -> SessionSecurity:
    """Authentication and access control for the session of ``role``.

    Parameters
    ----------
    keys : Keys
    role : str
    creds : Credentials or None
        The run's credentials (``ncs run``): user-password authentication, the role's Zenoh
        id, and subjects by user name or Zenoh id.
    dictionary_path : str or None
        Where the dictionary file (:meth:`Credentials.dictionary`) is; required with ``creds``.
    tls_dir : str or None
        A directory of :func:`make_certificates` (``ca.pem``, ``<role>.pem``, ``<role>.key``):
        TLS with mutual authentication, and subjects by certificate common name. A peer is
        trusted for what its certificate's common name (its role) may do, not for its
        address: the name on a certificate is not checked against the host connected to
        (``verify_name_on_connect`` off), so one set of certificates serves any addresses.

    Returns
    -------
    SessionSecurity

    Raises
    ------
    SecurityError
        Neither ``creds`` nor ``tls_dir``, an unknown role, or a role the credentials lack.
    """
    check_role(role)
    if creds is None and tls_dir is None:
        raise SecurityError("no credentials and no TLS directory: nothing to secure the session with")
    entries: list[tuple[str, object]] = []
    subjects: dict[str, list[dict]] = {r: [] for r in ROLES}
    if creds is not None:
        if role not in creds.passwords or dictionary_path is None:
            raise SecurityError(f"the credentials have no user {role!r}" if role not in creds.passwords
                                else "credentials without a dictionary file")
        entries += [("id", creds.zids[role]),
                    ("transport/auth/usrpwd", {"user": role, "password": creds.passwords[role],
                                               "dictionary_file": dictionary_path})]
        for r, props in creds.subjects().items():
            subjects[r] += props
    if tls_dir is not None:
        d = tls_dir.rstrip("/") or "/"
        cert, key = f"{d}/{role}.pem", f"{d}/{role}.key"
        entries.append(("transport/link/tls", {
            "root_ca_certificate": f"{d}/{CA_FILE}", "enable_mtls": True,
            "listen_certificate": cert, "listen_private_key": key,
            "connect_certificate": cert, "connect_private_key": key, "verify_name_on_connect": False}))
        for r in ROLES:
            subjects[r].append({"cert_common_names": [r]})
    launcher = creds.launcher if creds is not None else False
    entries.append(("access_control", access_control(keys, {r: p for r, p in subjects.items() if p}, launcher)))
    return SessionSecurity(role, entries, tls=tls_dir is not None)


# -- certificates -------------------------------------------------------------------------------------
def make_certificates(roles: tuple[str, ...] = CERT_ROLES, days: int = 365) -> dict[str, bytes]:
    """A fresh CA and one certificate per role (common name = role), as PEM bytes.

    ECDSA P-256 keys, signed by the CA; the CA's own key is not returned (nobody can add a
    certificate to the set later: make a new set instead).

    Parameters
    ----------
    roles : tuple of str
    days : int
        Validity of every certificate.

    Returns
    -------
    dict of str to bytes
        File name -> content: ``ca.pem``, ``<role>.pem``, ``<role>.key``.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = datetime.datetime.now(datetime.timezone.utc)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days)

    def name(cn: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "ncs-cosim"),
                          x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = name("ncs-cosim CA")
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(start).not_valid_after(end)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False,
                                       data_encipherment=False, key_agreement=False,
                                       encipher_only=False, decipher_only=False), critical=True)
          .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
          .sign(ca_key, hashes.SHA256()))
    out = {CA_FILE: ca.public_bytes(serialization.Encoding.PEM)}
    for role in roles:
        check_role(role)
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder().subject_name(name(role)).issuer_name(ca_name)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(start).not_valid_after(end)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                # rustls wants a subject alternative name; the common name is what the ACL reads
                .add_extension(x509.SubjectAlternativeName([x509.DNSName(role)]), critical=False)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                               critical=False)
                .sign(ca_key, hashes.SHA256()))
        out[f"{role}.pem"] = cert.public_bytes(serialization.Encoding.PEM)
        out[f"{role}.key"] = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                               serialization.NoEncryption())
    return out
