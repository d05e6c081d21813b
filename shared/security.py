"""Secure deployments: mutual TLS, optional user/password, and the router's access control (ACL).

A deployment with a ``security:`` section (``deploy/secure/``) runs one router that listens only
on ``tls/`` endpoints and accepts only clients with a certificate from the deployment's CA
(``ivm certs DIR``).  Every other process (services, ``ivm up``, the command-line clients) is a
TLS client of that router with no listener of its own, so every message crosses the router and
its access control, which matches each client by its certificate's common name (its identity):

* a camera board (``boards``: identity -> its cameras) publishes only its cameras' features,
  status, images and previews, declares only ``alive/encoder/*/<camera>`` tokens of its cameras,
  and asks the memory where its own cameras' streams stand (``memory/*/last/<camera>``);
* the memory and the scorer publish and answer only what they serve;
* a viewer queries ``memory/*/state``, ``scorer/*/top`` and ``scorer/*/window``, subscribes
  to scores, events, camera status and previews, and declares ``alive/web/...`` (``ivm web``);
* an operator may also query every memory and scorer operation (reset, restore, rates,
  snapshot...) and the camera boards' status queryables (``camera/*/status``).

Default permission is deny.  A denied query gets no reply at once; a denied publication or
subscription is dropped silently (Zenoh 1.10).  A Zenoh queryable is not told who asked
(``Query.source_info`` is filled in by the querier, when at all), so the memory's control
operations are guarded here, at the router.

This module is pure: it only builds the values of Zenoh config keys; ``shared/transport.py``
inserts them.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, field_validator

from .keys import Keys, check_name

ROLES = ("router", "memory", "scorer", "encoder", "up", "client", "web", "uplink", "base")
DEFAULT_IDENTITIES = {"router": "router", "memory": "memory", "scorer": "scorer", "encoder": "encoder",
                      "up": "viewer", "client": "viewer", "web": "viewer", "uplink": "uplink", "base": "base"}
VIEWER_QUERIES = ("memory/*/state", "scorer/*/top", "scorer/*/window")
VIEWER_TOPICS = ("camera/*/score", "camera/*/event", "camera/*/status", "camera/*/preview")
CERTS_ENV = "IVM_CERTS"
SERVICE_CONNECT_TIMEOUT_MS = 30_000  # services (and ivm up) wait this long for the router at start


class SecuritySettings(BaseModel):
    """The ``security:`` section of a deploy file (see deploy/secure/)."""

    model_config = ConfigDict(extra="forbid")
    certs: str | None = Field(None, description=f"folder made by `ivm certs` (default: ${CERTS_ENV})")
    identities: dict[str, str] = Field(default_factory=dict, description="role -> identity (certificate name); "
                                       f"roles {', '.join(ROLES)}; defaults {DEFAULT_IDENTITIES}")
    boards: dict[str, list[str]] = Field(default_factory=lambda: {"encoder": ["*"]},
                                         description="router: camera-board identity -> cameras it may publish "
                                         "('*': any)")
    operators: list[str] = Field(default_factory=lambda: ["operator"],
                                 description="router: identities that may query every memory and scorer operation")
    viewers: list[str] = Field(default_factory=lambda: ["viewer"],
                               description="router: identities that may read state, top, window, scores, events")
    passwords: bool = Field(False, description="also Zenoh user/password (identity:password files of `ivm certs "
                            "--passwords`)")
    fleet_robots: list[str] = Field(default_factory=list, description="a fleet's base router: the robots' router "
                                    "identities, each the robot's name; robot R may send only under <prefix>/R/ "
                                    "(and ask peers' memory snapshots, to merge)")
    fleet_base: str | None = Field(None, description="a fleet robot's router: the base router's identity; what it "
                                   "forwards (the base operators' control, peers' snapshot queries, the base's "
                                   "acknowledgements) is let in")

    @field_validator("certs")
    @classmethod
    def _abs(cls, v: str | None) -> str | None:
        return os.path.abspath(os.path.expanduser(v)) if v else v

    @field_validator("identities")
    @classmethod
    def _roles(cls, v: dict[str, str]) -> dict[str, str]:
        for role, ident in v.items():
            if role not in ROLES:
                raise ValueError(f"role {role!r}: one of {', '.join(ROLES)}")
            check_name(ident, "identity")
        return v

    @field_validator("boards")
    @classmethod
    def _boards(cls, v: dict[str, list[str]]) -> dict[str, list[str]]:
        for ident, cams in v.items():
            check_name(ident, "identity")
            for c in cams:
                if c != "*":
                    check_name(c, "camera")
        return v

    @field_validator("operators", "viewers", "fleet_robots")
    @classmethod
    def _names(cls, v: list[str]) -> list[str]:
        return [check_name(n, "identity") for n in v]

    def identity(self, role: str) -> str:
        return {**DEFAULT_IDENTITIES, **self.identities}[role]

    def folder(self) -> Path:
        if not self.certs:
            raise ValueError(f"security: no certificate folder; set {CERTS_ENV}=DIR (made by `ivm certs DIR`) "
                             "or security.certs")
        return Path(self.certs)

    def file(self, name: str) -> str:
        """A file of the certificate folder; a clear error when it is missing."""
        path = self.folder() / name
        if not path.is_file():
            raise ValueError(f"security: {path} is missing (make the files with `ivm certs {self.folder()}`)")
        return str(path)

    def own(self, identity: str, suffix: str) -> str:
        """An identity's own file, ``DIR/<identity>/<identity>.<suffix>``: a process reads only its own folder."""
        return self.file(f"{identity}/{identity}.{suffix}")

    def revoked(self) -> list[str]:
        """The identities of ``DIR/revoked.txt`` (``ivm certs DIR --revoke NAME``): the router refuses them."""
        from .certs import revoked
        return revoked(self.folder())


def check_endpoints(endpoints: list[str], what: str) -> None:
    """A secure deployment talks TLS only."""
    for e in endpoints:
        if not e.startswith("tls/"):
            raise ValueError(f"{what} endpoint {e!r}: a secure deployment uses tls/HOST:PORT endpoints only")


def tls(sec: SecuritySettings, identity: str, listening: bool) -> dict[str, Any]:
    """``transport/link/tls``: the CA, this identity's certificate and key, mutual TLS on."""
    conf: dict[str, Any] = {"root_ca_certificate": sec.file("ca.pem"), "enable_mtls": True,
                            # the router's certificate must name the address dialled (only its has addresses)
                            "verify_name_on_connect": True,
                            "connect_certificate": sec.own(identity, "pem"),
                            "connect_private_key": sec.own(identity, "key")}
    if listening:
        conf.update(listen_certificate=conf["connect_certificate"], listen_private_key=conf["connect_private_key"])
    return conf


def usrpwd(sec: SecuritySettings, identity: str, listening: bool) -> dict[str, Any]:
    """``transport/auth/usrpwd``: the router checks the dictionary, a client sends its name and password."""
    if listening:
        return {"dictionary_file": sec.file(f"{identity}/users.txt")}
    password = Path(sec.own(identity, "password")).read_text().strip()
    return {"user": identity, "password": password}


MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
            "declare_liveliness_subscriber", "liveliness_query")  # every message kind Zenoh 1.10's ACL knows


def _rule(rid: str, flow: str, messages: list[str], keys: list[str]) -> dict[str, Any]:
    return {"id": rid, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": sorted(set(keys))}


def access_control(sec: SecuritySettings, keys: Keys, revoked: list[str] | tuple[str, ...] = ()) -> dict[str, Any]:
    """The router's ``access_control``: default deny, and what each identity may send and receive.

    Ingress rules are what an identity sends to the router, egress what the router sends it.
    Every identity may learn which keys are subscribed to or served (publishers only send when
    they know of a subscriber) and may watch the liveliness tokens.  A ``revoked`` identity
    (matched by its certificate's common name: Zenoh's TLS takes no revocation list) is in no
    allow rule's subject, and an explicit deny rule covers every message of it both ways.
    """
    r = keys.root
    rules: list[dict[str, Any]] = [
        _rule("declarations", "egress", ["declare_subscriber", "declare_queryable", "declare_liveliness_subscriber"],
              [f"{r}/**"]),
        _rule("alive-watch-in", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], [f"{r}/alive/**"]),
        _rule("alive-watch-out", "egress", ["liveliness_token", "reply"], [f"{r}/alive/**"]),
        _rule("memory-in", "ingress", ["declare_subscriber"], [f"{r}/camera/*/features"]),
        _rule("memory-in-put", "ingress", ["put"], [f"{r}/camera/*/raw"]),
        _rule("memory-in-serve", "ingress", ["declare_queryable", "reply"], [f"{r}/memory/**"]),
        _rule("memory-in-alive", "ingress", ["liveliness_token"], [f"{r}/alive/memory/**"]),
        _rule("memory-out", "egress", ["put"], [f"{r}/camera/*/features"]),
        _rule("memory-out-query", "egress", ["query"], [f"{r}/memory/**"]),
        _rule("scorer-in", "ingress", ["declare_subscriber"], [f"{r}/camera/*/raw"]),
        _rule("scorer-in-put", "ingress", ["put"], [f"{r}/camera/*/score", f"{r}/camera/*/event"]),
        _rule("scorer-in-serve", "ingress", ["declare_queryable", "reply"], [f"{r}/scorer/**"]),
        _rule("scorer-in-recover", "ingress", ["query"], [f"{r}/memory/*/recent"]),
        _rule("scorer-in-alive", "ingress", ["liveliness_token"], [f"{r}/alive/scorer/**"]),
        _rule("scorer-out", "egress", ["put"], [f"{r}/camera/*/raw"]),
        _rule("scorer-out-query", "egress", ["query"], [f"{r}/scorer/**"]),
        _rule("scorer-out-reply", "egress", ["reply"], [f"{r}/memory/*/recent"]),
        _rule("viewer-in", "ingress", ["query"], [f"{r}/{q}" for q in VIEWER_QUERIES]),
        _rule("viewer-in-sub", "ingress", ["declare_subscriber"], [f"{r}/{t}" for t in VIEWER_TOPICS]),
        _rule("viewer-in-alive", "ingress", ["liveliness_token"],  # the tokens of ivm web and ivm foxglove
              [f"{r}/alive/web/**", f"{r}/alive/foxglove/**"]),
        _rule("viewer-out", "egress", ["reply"], [f"{r}/{q}" for q in VIEWER_QUERIES]),
        _rule("viewer-out-put", "egress", ["put"], [f"{r}/{t}" for t in VIEWER_TOPICS]),
        _rule("operator-in", "ingress", ["query"], [f"{r}/memory/**", f"{r}/scorer/**", f"{r}/camera/*/status"]),
        _rule("operator-out", "egress", ["reply"], [f"{r}/memory/**", f"{r}/scorer/**", f"{r}/camera/*/status"]),
    ]
    grants: dict[str, list[str]] = {}

    def grant(identity: str, *rule_ids: str) -> None:
        grants.setdefault(identity, ["declarations", "alive-watch-in", "alive-watch-out"]).extend(rule_ids)

    grant(sec.identity("memory"), *(x["id"] for x in rules if x["id"].startswith("memory-")))
    grant(sec.identity("scorer"), *(x["id"] for x in rules if x["id"].startswith("scorer-")))
    for v in sec.viewers:
        grant(v, "viewer-in", "viewer-in-sub", "viewer-in-alive", "viewer-out", "viewer-out-put")
    for o in sec.operators:
        grant(o, "viewer-in", "viewer-in-sub", "viewer-in-alive", "viewer-out", "viewer-out-put", "operator-in",
              "operator-out")
    for board, cams in sec.boards.items():
        cam_keys = [f"{r}/camera/{c}" for c in cams]
        status = [f"{k}/status" for k in cam_keys]
        own = [
            _rule(f"board-{board}-in-put", "ingress", ["put"],
                  [f"{k}/{t}" for k in cam_keys for t in ("features", "status", "image", "preview")]),
            _rule(f"board-{board}-in-serve", "ingress", ["declare_queryable", "reply"], status),
            _rule(f"board-{board}-in-sub", "ingress", ["declare_subscriber"],
                  [f"{k}/{t}" for k in cam_keys for t in ("status", "image", "raw")]),
            # its encoder's tokens, one per camera (alive/encoder/<instance>/<camera>): its own cameras only
            _rule(f"board-{board}-in-alive", "ingress", ["liveliness_token"],
                  [f"{r}/alive/encoder/*/{c}" for c in cams]),
            # raw: its frames' scores, the encoder's flow control (at most encoder.in_flight unscored)
            _rule(f"board-{board}-out-put", "egress", ["put"],
                  [f"{k}/{t}" for k in cam_keys for t in ("status", "image", "raw")]),
            _rule(f"board-{board}-out-query", "egress", ["query"], status),
            # where its cameras' streams stand in the memory (an encoder resumes after them)
            _rule(f"board-{board}-in-last", "ingress", ["query"], [f"{r}/memory/*/last/{c}" for c in cams]),
            _rule(f"board-{board}-out-last", "egress", ["reply"], [f"{r}/memory/*/last/{c}" for c in cams]),
        ]
        rules += own
        grant(board, *(x["id"] for x in own))
    if sec.fleet_robots or sec.fleet_base:
        fleet_rules, fleet_grants = fleet_access(sec, keys)
        rules += fleet_rules
        for identity, rule_ids in fleet_grants.items():
            grant(identity, *rule_ids)
    subjects, policies = [], []
    if revoked:
        rules.append({"id": "revoked", "permission": "deny", "flows": ["ingress", "egress"],
                      "messages": list(MESSAGES), "key_exprs": ["**"]})
        subjects.append({"id": "revoked", "cert_common_names": sorted(set(revoked))})
        policies.append({"id": "policy-revoked", "rules": ["revoked"], "subjects": ["revoked"]})
    for identity, rule_ids in grants.items():
        if identity in revoked:
            continue
        subject: dict[str, Any] = {"id": f"identity-{identity}", "cert_common_names": [identity]}
        if sec.passwords:
            subject["usernames"] = [identity]  # both must match: the certificate and the user
        subjects.append(subject)
        policies.append({"id": f"policy-{identity}", "rules": list(dict.fromkeys(rule_ids)),
                         "subjects": [subject["id"]]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


ANY_MESSAGE = ["put", "query", "reply", "declare_subscriber", "declare_queryable", "liveliness_token",
               "declare_liveliness_subscriber", "liveliness_query"]
DECLARATIONS = ["declare_subscriber", "declare_queryable", "declare_liveliness_subscriber"]


def fleet_access(sec: SecuritySettings, keys: Keys) -> tuple[list[dict[str, Any]], dict[str, list[str]]]:
    """A fleet's rules (deploy/fleet/secure/), added to a router's: (rules, identity -> rule ids).

    * At the base's router: robot R's router (``fleet_robots``) may send and receive anything under
      ``<prefix>/R/``, and ask for (and answer) memory snapshots of any robot (a merge), nothing else:
      no robot publishes under another's key or resets another's memory.  The operators may query
      every robot's memory and scorer; the base service serves every robot's ``uplink/event``.
    * At a robot's router: the base's router (``fleet_base``) may send and receive anything under this
      robot's key (what the base's operators and the peers' merges ask), its replies to this robot's
      snapshot queries, and the base's declarations; the uplink queries this robot's
      ``uplink/event`` and ``scorer/*/interesting`` (what it missed while down) and subscribes to its
      scores and previews; the memory may ask peers' snapshots.
    """
    p, r = keys.prefix, keys.root
    snapshots, uplinks = f"{p}/*/memory/*/snapshot", f"{p}/*/uplink/event"
    rules = [
        _rule("fleet-declarations", "egress", DECLARATIONS, [f"{p}/**"]),
        _rule("fleet-uplink-in", "ingress", ["query"], [f"{r}/uplink/event", f"{r}/scorer/*/interesting"]),
        _rule("fleet-uplink-in-sub", "ingress", ["declare_subscriber"],
              [f"{r}/camera/*/score", f"{r}/camera/*/preview"]),
        _rule("fleet-uplink-in-alive", "ingress", ["liveliness_token"], [f"{r}/alive/uplink/**"]),
        _rule("fleet-uplink-out", "egress", ["reply"], [f"{r}/uplink/event", f"{r}/scorer/*/interesting"]),
        _rule("fleet-uplink-out-put", "egress", ["put"], [f"{r}/camera/*/score", f"{r}/camera/*/preview"]),
        _rule("fleet-base-in", "ingress", ["declare_queryable", "reply"], [uplinks, f"{r}/fleet/*/events"]),
        _rule("fleet-base-in-put", "ingress", ["put"], [f"{r}/fleet/*/event"]),
        _rule("fleet-base-in-alive", "ingress", ["liveliness_token"], [f"{r}/alive/base/**"]),
        _rule("fleet-base-out", "egress", ["query"], [uplinks, f"{r}/fleet/*/events"]),
        _rule("fleet-merge-in", "ingress", ["query"], [snapshots]),
        _rule("fleet-merge-out", "egress", ["reply"], [snapshots]),
        _rule("fleet-operator-in", "ingress", ["query"], [f"{p}/*/memory/**", f"{p}/*/scorer/**"]),
        _rule("fleet-operator-out", "egress", ["reply"], [f"{p}/*/memory/**", f"{p}/*/scorer/**"]),
        _rule("fleet-viewer-in", "ingress", ["declare_subscriber", "query"], [f"{r}/fleet/*/event",
                                                                              f"{r}/fleet/*/events"]),
        _rule("fleet-viewer-out", "egress", ["put", "reply"], [f"{r}/fleet/*/event", f"{r}/fleet/*/events"]),
    ]
    watch = ["fleet-declarations", "fleet-viewer-in", "fleet-viewer-out"]
    grants: dict[str, list[str]] = {
        sec.identity("uplink"): ["fleet-declarations", "fleet-uplink-in", "fleet-uplink-in-sub",
                                 "fleet-uplink-in-alive", "fleet-uplink-out", "fleet-uplink-out-put"],
        sec.identity("base"): ["fleet-declarations", "fleet-base-in", "fleet-base-in-put", "fleet-base-in-alive",
                               "fleet-base-out"],
        sec.identity("memory"): ["fleet-declarations", "fleet-merge-in", "fleet-merge-out"],
    }
    for v in sec.viewers:
        grants.setdefault(v, []).extend(watch)
    for o in sec.operators:
        grants.setdefault(o, []).extend([*watch, "fleet-operator-in", "fleet-operator-out"])
    for robot in sec.fleet_robots:
        own = [_rule(f"fleet-robot-{robot}-in", "ingress", ANY_MESSAGE, [f"{p}/{robot}/**"]),
               _rule(f"fleet-robot-{robot}-out", "egress", ANY_MESSAGE, [f"{p}/{robot}/**"])]
        rules += own
        grants[robot] = [x["id"] for x in own] + ["fleet-declarations", "fleet-merge-in", "fleet-merge-out"]
    if sec.fleet_base:
        link = [_rule("fleet-base-link-in", "ingress", ANY_MESSAGE, [f"{r}/**"]),
                _rule("fleet-base-link-in-declare", "ingress", ["reply", *DECLARATIONS, "liveliness_token"],
                      [f"{p}/**"]),
                _rule("fleet-base-link-out", "egress", ANY_MESSAGE, [f"{r}/**"]),
                _rule("fleet-base-link-out-merge", "egress", ["query"], [snapshots])]
        rules += link
        grants[sec.fleet_base] = [x["id"] for x in link] + ["fleet-declarations"]
    return rules, grants


def zenoh_entries(sec: SecuritySettings, keys: Keys, role: str, identity: str | None = None) -> dict[str, Any]:
    """Zenoh config keys and values for a process of a secure deployment.

    The router (``role == "router"``) gets its certificate for listening, the user dictionary and
    the access control; any other role is a client with no listener, under ``identity`` (default:
    the role's identity).
    """
    listening = role == "router"
    identity = check_name(identity or sec.identity(role), "identity")
    out: dict[str, Any] = {"transport/link/tls": tls(sec, identity, listening)}
    if sec.passwords:
        out["transport/auth/usrpwd"] = usrpwd(sec, identity, listening)
    if listening:
        out["access_control"] = access_control(sec, keys, sec.revoked())
    else:
        out.update({"mode": "client", "listen/endpoints": []})
        if role != "client":  # a service may start before its router: keep trying; a command-line client fails at once
            out["connect/timeout_ms"] = SERVICE_CONNECT_TIMEOUT_MS
    return out


COMMON_RULES = ("declarations", "alive-watch-in", "alive-watch-out")  # granted to every identity


def _summary(rules: list[dict[str, Any]], flow: str, root: str) -> str:
    """``put camera/front/features, ...; query memory/*/last`` for the rules of one flow (keys without the root)."""
    by_kind: dict[str, list[str]] = {}
    for rule in rules:
        if flow in rule["flows"] and rule["permission"] == "allow":
            for m in rule["messages"]:
                by_kind.setdefault(m, [])
                by_kind[m] += [k.removeprefix(f"{root}/") for k in rule["key_exprs"]]
    return "; ".join(f"`{m}` {_braced(k)}" for m, k in by_kind.items()) or "nothing"


def _braced(keys: list[str]) -> str:
    """``camera/front/{features,image}, memory/**``: keys that differ only in their last chunk, together."""
    heads: dict[str, list[str]] = {}
    for k in sorted(set(keys)):
        head, _, last = k.rpartition("/")
        heads.setdefault(head, []).append(last)
    return ", ".join(f"{h + '/' if h else ''}{t[0] if len(t) == 1 else '{' + ','.join(t) + '}'}"
                     for h, t in heads.items())


def access_rows(acl: dict[str, Any], root: str) -> list[tuple[str, str, str]]:
    """(who, what it may send to the router, what the router may send it) for every policy of an
    ``access_control`` value, rendered from its rules; the rules every identity has come first, as "every identity"."""
    rules = {r["id"]: r for r in acl["rules"]}
    subjects = {s["id"]: s for s in acl["subjects"]}
    rows = [("every identity", _summary([rules[r] for r in COMMON_RULES], "ingress", root),
             _summary([rules[r] for r in COMMON_RULES], "egress", root))]
    for policy in acl["policies"]:
        who = ", ".join(n for s in policy["subjects"] for n in subjects[s]["cert_common_names"])
        own = [rules[r] for r in policy["rules"] if r not in COMMON_RULES]
        if any(r["permission"] == "deny" for r in own):
            rows.append((f"{who} (revoked)", "nothing: every message denied", "nothing: every message denied"))
        else:
            rows.append((who, _summary(own, "ingress", root), _summary(own, "egress", root)))
    return rows


def access_table(sec: SecuritySettings, keys: Keys, revoked: list[str] | tuple[str, ...] = ()) -> str:
    """The markdown table of who may do what: the router's own access rules (``access_control``), rendered."""
    rows = access_rows(access_control(sec, keys, revoked), keys.root)
    return "\n".join(["| identity | may send (ingress) | may receive (egress) |", "|---|---|---|",
                      *(f"| {who} | {send} | {receive} |" for who, send, receive in rows)]) + "\n"
