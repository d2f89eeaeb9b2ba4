"""Who may do what over zenoh: the ``access_control`` rules we generate, the user-password files, and
the checks that keep a daemon off an open network by mistake.

zenoh enforces everything here itself (we add no protocol of our own): identities are the common
names of mutual-TLS certificates or the user names of ``transport/auth/usrpwd``; the rules are zenoh
1.x ``access_control`` (rules, subjects, policies), applied by whichever session the others connect to
(the site daemon listening for monitors, or the office router). Under ``slopemap/<site>``:

- the daemon's identity may put, delete, declare queryables and liveliness tokens, and reply;
- operators may subscribe (also to liveliness) and query, except ``commands/**``;
- commanders (operators allowed to command) may also query ``commands/**``;
- nobody else gets anything (``default_permission: deny``).

A rogue peer therefore cannot publish a fake result, declare the daemon's queryables (so it never
sees an operator's query, nor the token inside it) nor send a command. A wildcard query of an operator
(``slopemap/site/**``) still reaches the command queryable; the daemon refuses commands asked by
wildcard, so it carries no authority.

Commands carry a token, so they travel only over TLS or loopback (`clear_links`).
"""

from __future__ import annotations

import ipaddress
import json
import stat
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

DAEMON_IN = ("put", "delete", "declare_queryable", "liveliness_token", "reply", "declare_subscriber",
             "declare_liveliness_subscriber", "query", "liveliness_query")
"""What the daemon's session sends under its prefix (its own subscribers and queries included: a
monitor in the daemon's process, the advanced publishers' detection)."""
DAEMON_OUT = ("query", "declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "put",
              "delete", "reply", "liveliness_token", "declare_queryable")
"""What is forwarded to the daemon: the operators' queries and subscriptions it must answer."""
OPERATOR_IN = ("declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query")
OPERATOR_OUT = ("put", "delete", "reply", "liveliness_token", "declare_queryable")
"""What an operator receives: the daemon's samples, replies, tokens, and its queryables (so a query
is routed there)."""
SECURE_PROTOCOLS = ("tls", "quic")


@dataclass(frozen=True)
class SiteRoles:
    """The identities (certificate common names or usrpwd user names) of one site's key space."""

    prefix: str
    daemon: tuple[str, ...]
    operators: tuple[str, ...] = ()
    commanders: tuple[str, ...] = ()
    """May query ``commands/**``; they are operators too."""

    def problems(self) -> list[str]:
        out = []
        if not self.daemon or not all(self.daemon):
            out.append(f"{self.prefix}: the daemon's identity is missing (zenoh.identity)")
        for role in ("operators", "commanders"):
            for name in getattr(self, role):
                if not name or any(c in name for c in '"\\\n'):
                    out.append(f"zenoh.{role}: {name!r} is not an identity (a certificate common name or a user name)")
        return out


def _keys(prefix: str) -> list[str]:
    # `**` never matches a chunk starting with `@`: the advanced publishers' caches and liveliness
    # (``<key>/@adv/...``) need their own expression.
    return [f"{prefix}/**", f"{prefix}/**/@adv/**"]


def _rule(rid: str, messages: Sequence[str], flow: str, keys: list[str], permission: str = "allow") -> dict:
    return {"id": rid, "messages": list(messages), "flows": [flow], "permission": permission, "key_exprs": keys}


def _subjects(sid: str, names: Iterable[str]) -> list[dict]:
    """One subject per kind of identity: a zenoh subject with both lists would need both to match."""
    names = sorted(set(names))
    return [{"id": f"{sid}-cn", "cert_common_names": names}, {"id": f"{sid}-user", "usernames": names}]


def _site_acl(n: int, roles: SiteRoles) -> tuple[list[dict], list[dict], list[dict]]:
    keys, p = _keys(roles.prefix), f"s{n}"
    rules = [_rule(f"{p}-daemon-in", DAEMON_IN, "ingress", keys), _rule(f"{p}-daemon-out", DAEMON_OUT, "egress", keys),
             _rule(f"{p}-op-in", OPERATOR_IN, "ingress", keys), _rule(f"{p}-op-out", OPERATOR_OUT, "egress", keys),
             _rule(f"{p}-no-commands", ("query",), "ingress", [f"{roles.prefix}/commands/**"], "deny"),
             _rule(f"{p}-commands", ("query",), "ingress", [f"{roles.prefix}/commands/**"])]
    plain = [o for o in roles.operators if o not in roles.commanders]
    subjects, policies = _subjects(f"{p}-daemon", roles.daemon), []
    policies.append({"rules": [f"{p}-daemon-in", f"{p}-daemon-out"], "subjects": [f"{p}-daemon-cn", f"{p}-daemon-user"]})
    if plain:
        subjects += _subjects(f"{p}-operator", plain)
        policies.append({"rules": [f"{p}-op-in", f"{p}-op-out", f"{p}-no-commands"],
                         "subjects": [f"{p}-operator-cn", f"{p}-operator-user"]})
    if roles.commanders:
        subjects += _subjects(f"{p}-commander", roles.commanders)
        policies.append({"rules": [f"{p}-op-in", f"{p}-op-out", f"{p}-commands"],
                         "subjects": [f"{p}-commander-cn", f"{p}-commander-user"]})
    return rules, subjects, policies


def access_control(sites: Sequence[SiteRoles]) -> dict:
    """zenoh 1.x ``access_control`` for the key spaces of `sites` (one site for a daemon, all of them
    for a router). Pure: the same roles give the same rules."""
    out: dict = {"enabled": True, "default_permission": "deny", "rules": [], "subjects": [], "policies": []}
    for n, roles in enumerate(sites):
        rules, subjects, policies = _site_acl(n, roles)
        out["rules"] += rules
        out["subjects"] += subjects
        out["policies"] += policies
    return out


def access_control_json5(sites: Sequence[SiteRoles]) -> str:
    """The ``access_control`` section as text for a router's zenoh config file (JSON is JSON5)."""
    return json.dumps({"access_control": access_control(sites)}, indent=2, sort_keys=False) + "\n"


# -- links ----------------------------------------------------------------------------------------
def endpoint_host(ep: str) -> tuple[str, str]:
    """``(protocol, host)`` of ``PROTO/HOST:PORT`` (``[v6]`` unbracketed; options after ``#`` dropped)."""
    proto, _, rest = ep.partition("/")
    addr = rest.split("#", 1)[0].split("?", 1)[0]
    host = addr.rsplit(":", 1)[0] if ":" in addr else addr
    return proto, host.strip("[]")


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def clear_links(endpoints: Iterable[str]) -> list[str]:
    """The endpoints over which bytes travel readable by others: not TLS/QUIC and not loopback."""
    out = []
    for ep in endpoints:
        proto, host = endpoint_host(ep)
        if proto not in SECURE_PROTOCOLS and not (proto in ("tcp", "udp") and is_loopback(host)) \
                and not proto.startswith("unixsock"):
            out.append(ep)
    return out


def command_link_problem(endpoints: Iterable[str], what: str) -> str | None:
    """Why a command token must not be sent (or accepted) over these endpoints, or None."""
    clear = clear_links(endpoints)
    if not clear:
        return None
    return (f"{what}: the command token would travel in clear over {', '.join(clear)}; "
            "use tls/ endpoints (or loopback only)")


# -- files ----------------------------------------------------------------------------------------
def secret_file_problem(key: str, path: Path) -> str | None:
    """A key, token or password file must exist and be readable by its owner only (like ssh's keys)."""
    try:
        st = path.stat()
    except OSError as e:
        return f"zenoh.{key}: cannot read {path}: {e.strerror or e}"
    if not stat.S_ISREG(st.st_mode):
        return f"zenoh.{key}: {path} is not a regular file"
    if st.st_mode & 0o077:
        return (f"zenoh.{key}: {path} is readable by group or others (mode {stat.S_IMODE(st.st_mode):o}); "
                f"chmod 600 {path}")
    return None


def pem_problem(key: str, path: Path, label: str) -> str | None:
    """`path` must be a PEM file holding a ``-----BEGIN <label>`` block (zenoh's own message names neither)."""
    try:
        text = path.read_bytes()
    except OSError as e:
        return f"zenoh.{key}: cannot read {path}: {e.strerror or e}"
    if not text.strip():
        return f"zenoh.{key}: {path} is empty"
    if f"-----BEGIN {label}".encode() not in text:
        return f"zenoh.{key}: {path} is not a PEM file with a {label.strip()} (-----BEGIN {label}...)"
    return None


def read_usrpwd(path: Path) -> tuple[str, str]:
    """Our own ``user:password`` (one line), for ``transport/auth/usrpwd``; raises ValueError."""
    line = path.read_text(encoding="utf-8").strip()
    user, sep, password = line.partition(":")
    if not sep or not user or not password or "\n" in line:
        raise ValueError(f"{path}: expected one line user:password")
    return user, password


def usrpwd_auth(usrpwd_file: Path | None, dictionary_file: Path | None) -> dict | None:
    """The ``transport/auth/usrpwd`` section: our credentials when we connect, the dictionary of who
    may connect to us (zenoh's format: one ``user:password`` per line)."""
    out: dict = {}
    if usrpwd_file is not None:
        out["user"], out["password"] = read_usrpwd(usrpwd_file)
    if dictionary_file is not None:
        out["dictionary_file"] = str(dictionary_file)
    return out or None


# -- what check-config says about a daemon's [zenoh] ----------------------------------------------
SECRET_FILES = ("tls_private_key", "command_token_file", "usrpwd_file", "usrpwd_dictionary_file")
PEM_FILES = (("tls_root_ca_certificate", "CERTIFICATE"), ("tls_certificate", "CERTIFICATE"),
             ("tls_private_key", ""))


def file_problems(z) -> list[str]:
    """Every file of a ``[zenoh]`` section (duck-typed `ZenohConfig`) that is missing, not PEM, or a
    secret others can read: all of them, not the first."""
    out = []
    for key in SECRET_FILES:
        if (p := getattr(z, key, None)) is not None and (why := secret_file_problem(key, Path(p))):
            out.append(why)
    for key, label in PEM_FILES:
        p = getattr(z, key, None)
        if p is not None and not any(s.startswith(f"zenoh.{key}:") for s in out):
            if (why := pem_problem(key, Path(p), label)):
                out.append(why)
    if z.config_file is not None and not Path(z.config_file).is_file():
        out.append(f"zenoh.config_file: {z.config_file} is not a readable file")
    return out


def _authenticated(z) -> bool:
    return bool(z.tls_mtls or getattr(z, "usrpwd_dictionary_file", None))


def exposure_problems(z) -> list[str]:
    """Listening beyond loopback needs TLS, authentication and our access control (unless
    ``allow_insecure``); a command token never travels in clear; mTLS needs a tls/ endpoint."""
    out = []
    exposed = [ep for ep in z.listen if not is_loopback(endpoint_host(ep)[1])]
    if exposed and not getattr(z, "allow_insecure", False):
        if clear := clear_links(exposed):
            out.append(f"zenoh.listen: {', '.join(clear)} listens beyond loopback without TLS; use tls/ "
                       "(or allow_insecure = true)")
        if not _authenticated(z):
            out.append(f"zenoh.listen: {', '.join(exposed)} listens beyond loopback with no authentication; "
                       "set tls_mtls = true or usrpwd_dictionary_file (or allow_insecure = true)")
        if not getattr(z, "access_control", False):
            out.append(f"zenoh.access_control: {', '.join(exposed)} listens beyond loopback without access "
                       "control; set access_control = true with identity/operators (or allow_insecure = true)")
    if z.command_token_file is not None:
        if why := command_link_problem((*z.listen, *z.connect), "zenoh.command_token_file"):
            out.append(why)
    if z.tls_mtls and not any(ep.startswith("tls/") for ep in (*z.listen, *z.connect)):
        out.append("zenoh.tls_mtls: true without a tls/ listener (or tls/ connect): nobody's certificate "
                   "would be checked")
    if getattr(z, "access_control", False) and not getattr(z, "identity", ""):
        out.append("zenoh.identity: missing; access_control needs the daemon's identity (its certificate's "
                   "common name or its usrpwd user name)")
    return out


def insecure_exposure(z) -> list[str]:
    """The listen endpoints that `allow_insecure` lets through (for the loud warning at start)."""
    if not getattr(z, "allow_insecure", False):
        return []
    exposed = [ep for ep in z.listen if not is_loopback(endpoint_host(ep)[1])]
    return exposed if (clear_links(exposed) or not _authenticated(z) or not getattr(z, "access_control", False)) \
        else []


def main(argv: list[str] | None = None) -> int:
    """``python -m slopemap.daemon.zenoh_auth --site north=slopemap-north --operator alice --commander alice``:
    the ``access_control`` of an office router for those sites, on stdout (merge it into zenohd's config)."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m slopemap.daemon.zenoh_auth", description=main.__doc__)
    ap.add_argument("--site", action="append", required=True, metavar="SITE=IDENTITY",
                    help="a site's name (prefix slopemap/SITE, or a prefix with /) and its daemon's identity")
    ap.add_argument("--operator", action="append", default=[], help="an identity that may subscribe and query")
    ap.add_argument("--commander", action="append", default=[], help="an identity that may also command")
    args = ap.parse_args(argv)
    sites = []
    for item in args.site:
        site, sep, ident = item.partition("=")
        if not sep or not site or not ident:
            ap.error(f"--site {item!r}: expected SITE=IDENTITY")
        prefix = site.strip("/") if "/" in site else f"slopemap/{site}"
        sites.append(SiteRoles(prefix, daemon=(ident,), operators=tuple(args.operator) + tuple(args.commander),
                               commanders=tuple(args.commander)))
    problems = [p for s in sites for p in s.problems()]
    if problems:
        ap.error("; ".join(problems))
    print(access_control_json5(sites), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
