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

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from .keys import Keys, check_name

ROLES = ("router", "memory", "scorer", "encoder", "up", "client", "web", "uplink", "base")
DEFAULT_IDENTITIES = {"router": "router", "memory": "memory", "scorer": "scorer", "encoder": "encoder",
                      "up": "viewer", "client": "viewer", "web": "viewer", "uplink": "uplink", "base": "base"}
VIEWER_QUERIES = ("memory/*/state", "scorer/*/top", "scorer/*/window")
VIEWER_TOPICS = ("camera/*/score", "camera/*/event", "camera/*/status", "camera/*/preview")
CERTS_ENV = "IVM_CERTS"
SERVICE_CONNECT_TIMEOUT_MS = 30_000  # services (and ivm up) wait this long for the router at start, by default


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
    robot: str | None = Field(None, description="a fleet's: the robot (or base) whose identities this board "
                              "uses (`ivm certs --robot NAME`, `--base NAME`); every default identity, board, "
                              "operator and viewer becomes <robot>.<role> (rover1.memory, rover1.operator); names "
                              "given here are used as written; a router serves only this robot's keys")
    fleet_robots: list[str] = Field(default_factory=list, description="a fleet's base router: the robots' names; "
                                    "robot R's router (identity R.router) may send only under <prefix>/R/ (and "
                                    "ask peers' memory snapshots, to merge)")
    fleet_base: str | None = Field(None, description="a fleet robot's router: the base router's identity (e.g. "
                                   "base.router); what it forwards (the base's operators' control, peers' snapshot "
                                   "queries, the base's acknowledgements) is let in")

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

    @field_validator("robot")
    @classmethod
    def _robot(cls, v: str | None) -> str | None:
        return None if v is None else check_name(v, "security.robot")

    @model_validator(mode="after")
    def _robot_defaults(self) -> SecuritySettings:
        """A fleet member's defaults are its own identities: ``<robot>.encoder``, ``<robot>.operator``, ..."""
        if self.robot is not None:
            given = set(self.model_fields_set)
            if "boards" not in given:
                self.boards = {self.qualified("encoder"): ["*"]}
            if "operators" not in given:
                self.operators = [self.qualified("operator")]
            if "viewers" not in given:
                self.viewers = [self.qualified("viewer")]
        return self

    def qualified(self, role: str) -> str:
        """``<robot>.<role>`` in a fleet (``security.robot``), the plain role name otherwise."""
        from .certs import qualified
        return role if self.robot is None else qualified(self.robot, role)

    def identity(self, role: str) -> str:
        """The identity (certificate common name) a process of ``role`` uses: ``identities``, else the default."""
        return self.identities.get(role) or self.qualified(DEFAULT_IDENTITIES[role])

    @staticmethod
    def robot_router(robot: str) -> str:
        """The identity of fleet robot ``robot``'s router, as the base's router knows it (``R.router``)."""
        from .certs import qualified
        return qualified(robot, "router")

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

COMMON_RULES = ("declarations", "alive-watch-in", "alive-watch-out")  # granted to every identity
DECLARATIONS = ["declare_subscriber", "declare_queryable", "declare_liveliness_subscriber"]
Rules = list[dict[str, Any]]
Grants = dict[str, list[str]]


def _common_rules(r: str) -> Rules:
    """What every identity may do: learn which keys are subscribed to or served (publishers only send when they
    know of a subscriber), and watch the liveliness tokens."""
    return [_rule("declarations", "egress", DECLARATIONS, [f"{r}/**"]),
            _rule("alive-watch-in", "ingress", ["declare_liveliness_subscriber", "liveliness_query"],
                  [f"{r}/alive/**"]),
            _rule("alive-watch-out", "egress", ["liveliness_token", "reply"], [f"{r}/alive/**"])]


def _memory_rules(r: str) -> Rules:
    """The memory: takes every camera's features, publishes raw scores, serves ``memory/**``."""
    return [_rule("memory-in", "ingress", ["declare_subscriber"], [f"{r}/camera/*/features"]),
            _rule("memory-in-put", "ingress", ["put"], [f"{r}/camera/*/raw"]),
            _rule("memory-in-serve", "ingress", ["declare_queryable", "reply"], [f"{r}/memory/**"]),
            _rule("memory-in-alive", "ingress", ["liveliness_token"], [f"{r}/alive/memory/**"]),
            _rule("memory-out", "egress", ["put"], [f"{r}/camera/*/features"]),
            _rule("memory-out-query", "egress", ["query"], [f"{r}/memory/**"])]


def _scorer_rules(r: str) -> Rules:
    """The scorer: takes raw scores, publishes scores and events, serves ``scorer/**``, recovers recent scores."""
    return [_rule("scorer-in", "ingress", ["declare_subscriber"], [f"{r}/camera/*/raw"]),
            _rule("scorer-in-put", "ingress", ["put"], [f"{r}/camera/*/score", f"{r}/camera/*/event"]),
            _rule("scorer-in-serve", "ingress", ["declare_queryable", "reply"], [f"{r}/scorer/**"]),
            _rule("scorer-in-recover", "ingress", ["query"], [f"{r}/memory/*/recent"]),
            _rule("scorer-in-alive", "ingress", ["liveliness_token"], [f"{r}/alive/scorer/**"]),
            _rule("scorer-out", "egress", ["put"], [f"{r}/camera/*/raw"]),
            _rule("scorer-out-query", "egress", ["query"], [f"{r}/scorer/**"]),
            _rule("scorer-out-reply", "egress", ["reply"], [f"{r}/memory/*/recent"])]


def _people_rules(r: str) -> Rules:
    """A viewer reads state, top, window, scores, events, status and previews; an operator also controls."""
    return [_rule("viewer-in", "ingress", ["query"], [f"{r}/{q}" for q in VIEWER_QUERIES]),
            _rule("viewer-in-sub", "ingress", ["declare_subscriber"], [f"{r}/{t}" for t in VIEWER_TOPICS]),
            _rule("viewer-in-alive", "ingress", ["liveliness_token"],  # the tokens of ivm web and ivm foxglove
                  [f"{r}/alive/web/**", f"{r}/alive/foxglove/**"]),
            _rule("viewer-out", "egress", ["reply"], [f"{r}/{q}" for q in VIEWER_QUERIES]),
            _rule("viewer-out-put", "egress", ["put"], [f"{r}/{t}" for t in VIEWER_TOPICS]),
            _rule("operator-in", "ingress", ["query"], [f"{r}/memory/**", f"{r}/scorer/**", f"{r}/camera/*/status"]),
            _rule("operator-out", "egress", ["reply"], [f"{r}/memory/**", f"{r}/scorer/**", f"{r}/camera/*/status"])]


VIEWER_RULES = ("viewer-in", "viewer-in-sub", "viewer-in-alive", "viewer-out", "viewer-out-put")
OPERATOR_RULES = (*VIEWER_RULES, "operator-in", "operator-out")


def _board_rules(board: str, cams: list[str], r: str) -> Rules:
    """A camera board: only its own cameras' features, status, images, previews, tokens and stream positions."""
    cam_keys = [f"{r}/camera/{c}" for c in cams]
    status = [f"{k}/status" for k in cam_keys]
    return [
        _rule(f"board-{board}-in-put", "ingress", ["put"],
              [f"{k}/{t}" for k in cam_keys for t in ("features", "status", "image", "preview")]),
        _rule(f"board-{board}-in-serve", "ingress", ["declare_queryable", "reply"], status),
        _rule(f"board-{board}-in-sub", "ingress", ["declare_subscriber"],
              [f"{k}/{t}" for k in cam_keys for t in ("status", "image", "raw")]),
        # its encoder's tokens, one per camera (alive/encoder/<instance>/<camera>): its own cameras only
        _rule(f"board-{board}-in-alive", "ingress", ["liveliness_token"], [f"{r}/alive/encoder/*/{c}" for c in cams]),
        # raw: its frames' scores, the encoder's flow control (at most encoder.in_flight unscored)
        _rule(f"board-{board}-out-put", "egress", ["put"],
              [f"{k}/{t}" for k in cam_keys for t in ("status", "image", "raw")]),
        _rule(f"board-{board}-out-query", "egress", ["query"], status),
        # where its cameras' streams stand in the memory (an encoder resumes after them)
        _rule(f"board-{board}-in-last", "ingress", ["query"], [f"{r}/memory/*/last/{c}" for c in cams]),
        _rule(f"board-{board}-out-last", "egress", ["reply"], [f"{r}/memory/*/last/{c}" for c in cams]),
    ]


def _ids(rules: Rules) -> list[str]:
    return [x["id"] for x in rules]


def _robot_rules(sec: SecuritySettings, r: str) -> tuple[Rules, Grants]:
    """One robot's (or base's) own rules, all under its root ``r``, and which of its identities has which."""
    memory, scorer, people = _memory_rules(r), _scorer_rules(r), _people_rules(r)
    rules = [*_common_rules(r), *memory, *scorer, *people]
    grants: Grants = {sec.identity("memory"): _ids(memory), sec.identity("scorer"): _ids(scorer)}
    for v in sec.viewers:
        grants.setdefault(v, []).extend(VIEWER_RULES)
    for o in sec.operators:
        grants.setdefault(o, []).extend(OPERATOR_RULES)
    for board, cams in sec.boards.items():
        own = _board_rules(board, cams, r)
        rules += own
        grants.setdefault(board, []).extend(_ids(own))
    return rules, grants


def _policies(grants: Grants, revoked: list[str] | tuple[str, ...], passwords: bool) -> tuple[Rules, Rules, Rules]:
    """(extra rules, subjects, policies): one subject and policy per identity (its certificate's common name, and
    its user too with ``passwords``), every identity with the common rules; the revoked denied everything."""
    rules, subjects, policies = [], [], []
    if revoked:
        rules.append({"id": "revoked", "permission": "deny", "flows": ["ingress", "egress"],
                      "messages": list(MESSAGES), "key_exprs": ["**"]})
        subjects.append({"id": "revoked", "cert_common_names": sorted(set(revoked))})
        policies.append({"id": "policy-revoked", "rules": ["revoked"], "subjects": ["revoked"]})
    for identity, rule_ids in grants.items():
        if identity in revoked:
            continue
        subject: dict[str, Any] = {"id": f"identity-{identity}", "cert_common_names": [identity]}
        if passwords:
            subject["usernames"] = [identity]  # both must match: the certificate and the user
        subjects.append(subject)
        policies.append({"id": f"policy-{identity}", "rules": list(dict.fromkeys([*COMMON_RULES, *rule_ids])),
                         "subjects": [subject["id"]]})
    return rules, subjects, policies


def access_control(sec: SecuritySettings, keys: Keys, revoked: list[str] | tuple[str, ...] = ()) -> dict[str, Any]:
    """The router's ``access_control``: default deny, and what each identity may send and receive.

    Ingress rules are what an identity sends to the router, egress what the router sends it.  Every
    rule of this robot's own identities is under this robot's root (``keys.root``); in a fleet
    (``security.robot``) those identities are this robot's own (``rover1.memory``, ...), so another
    robot's certificates are granted nothing here.  A ``revoked`` identity (matched by its
    certificate's common name: Zenoh's TLS takes no revocation list) is in no allow rule's subject,
    and an explicit deny rule covers every message of it both ways.
    """
    if sec.robot is not None and sec.robot != keys.robot:
        raise ValueError(f"security.robot {sec.robot!r}: this router serves {keys.root}/ (robot {keys.robot!r}); "
                         "a router grants only its own robot's identities (set robot and security.robot alike)")
    rules, grants = _robot_rules(sec, keys.root)
    if sec.fleet_robots or sec.fleet_base:
        fleet_rules, fleet_grants = fleet_access(sec, keys)
        rules += fleet_rules
        for identity, rule_ids in fleet_grants.items():
            grants.setdefault(identity, []).extend(rule_ids)
    extra, subjects, policies = _policies(grants, revoked, sec.passwords)
    return {"enabled": True, "default_permission": "deny", "rules": rules + extra, "subjects": subjects,
            "policies": policies}


ANY_MESSAGE = ["put", "query", "reply", "declare_subscriber", "declare_queryable", "liveliness_token",
               "declare_liveliness_subscriber", "liveliness_query"]


def _fleet_robot_side(sec: SecuritySettings, keys: Keys) -> tuple[Rules, Grants]:
    """At a robot's router: its uplink, its memory's merges, and the base's router's link (``fleet_base``)."""
    p, r = keys.prefix, keys.root
    snapshots = f"{p}/*/memory/*/snapshot"
    uplink = [
        _rule("fleet-uplink-in", "ingress", ["query"], [f"{r}/uplink/event", f"{r}/scorer/*/interesting"]),
        _rule("fleet-uplink-in-sub", "ingress", ["declare_subscriber"],
              [f"{r}/camera/*/score", f"{r}/camera/*/preview"]),
        _rule("fleet-uplink-in-alive", "ingress", ["liveliness_token"], [f"{r}/alive/uplink/**"]),
        _rule("fleet-uplink-out", "egress", ["reply"], [f"{r}/uplink/event", f"{r}/scorer/*/interesting"]),
        _rule("fleet-uplink-out-put", "egress", ["put"], [f"{r}/camera/*/score", f"{r}/camera/*/preview"])]
    merge = [_rule("fleet-merge-in", "ingress", ["query"], [snapshots]),
             _rule("fleet-merge-out", "egress", ["reply"], [snapshots])]
    rules = [_rule("fleet-declarations", "egress", DECLARATIONS, [f"{p}/**"]), *uplink, *merge]
    grants: Grants = {sec.identity("uplink"): ["fleet-declarations", *_ids(uplink)],
                      sec.identity("memory"): ["fleet-declarations", *_ids(merge)]}
    if sec.fleet_base:
        link = [_rule("fleet-base-link-in", "ingress", ANY_MESSAGE, [f"{r}/**"]),
                _rule("fleet-base-link-in-declare", "ingress", ["reply", *DECLARATIONS, "liveliness_token"],
                      [f"{p}/**"]),
                _rule("fleet-base-link-out", "egress", ANY_MESSAGE, [f"{r}/**"]),
                _rule("fleet-base-link-out-merge", "egress", ["query"], [snapshots])]
        rules += link
        grants[sec.fleet_base] = [*_ids(link), "fleet-declarations"]
    return rules, grants


def _fleet_base_side(sec: SecuritySettings, keys: Keys) -> tuple[Rules, Grants]:
    """At the base's router: the base service, each robot's router (its own keys only), the base's people."""
    p, r = keys.prefix, keys.root
    snapshots, uplinks = f"{p}/*/memory/*/snapshot", f"{p}/*/uplink/event"
    base = [_rule("fleet-base-in", "ingress", ["declare_queryable", "reply"], [uplinks, f"{r}/fleet/*/events"]),
            _rule("fleet-base-in-put", "ingress", ["put"], [f"{r}/fleet/*/event"]),
            _rule("fleet-base-in-alive", "ingress", ["liveliness_token"], [f"{r}/alive/base/**"]),
            _rule("fleet-base-out", "egress", ["query"], [uplinks, f"{r}/fleet/*/events"])]
    people = [
        _rule("fleet-operator-in", "ingress", ["query"], [f"{p}/*/memory/**", f"{p}/*/scorer/**"]),
        _rule("fleet-operator-out", "egress", ["reply"], [f"{p}/*/memory/**", f"{p}/*/scorer/**"]),
        _rule("fleet-viewer-in", "ingress", ["declare_subscriber", "query"],
              [f"{r}/fleet/*/event", f"{r}/fleet/*/events"]),
        _rule("fleet-viewer-out", "egress", ["put", "reply"], [f"{r}/fleet/*/event", f"{r}/fleet/*/events"])]
    merge = [_rule("fleet-merge-in", "ingress", ["query"], [snapshots]),
             _rule("fleet-merge-out", "egress", ["reply"], [snapshots])]
    rules = [_rule("fleet-declarations", "egress", DECLARATIONS, [f"{p}/**"]), *base, *people, *merge]
    watch = ["fleet-declarations", "fleet-viewer-in", "fleet-viewer-out"]
    grants: Grants = {sec.identity("base"): ["fleet-declarations", *_ids(base)]}
    for v in sec.viewers:
        grants.setdefault(v, []).extend(watch)
    for o in sec.operators:
        grants.setdefault(o, []).extend([*watch, "fleet-operator-in", "fleet-operator-out"])
    for robot in sec.fleet_robots:
        own = [_rule(f"fleet-robot-{robot}-in", "ingress", ANY_MESSAGE, [f"{p}/{robot}/**"]),
               _rule(f"fleet-robot-{robot}-out", "egress", ANY_MESSAGE, [f"{p}/{robot}/**"])]
        rules += own
        grants[sec.robot_router(robot)] = [*_ids(own), "fleet-declarations", *_ids(merge)]
    return rules, grants


def fleet_access(sec: SecuritySettings, keys: Keys) -> tuple[Rules, Grants]:
    """A fleet's rules (deploy/fleet/secure/), added to a router's: (rules, identity -> rule ids).

    * At the base's router (``fleet_robots``): robot R's router (identity ``R.router``) may send and
      receive anything under ``<prefix>/R/``, and ask for (and receive) memory snapshots of any robot (a
      merge), nothing else: no robot publishes under another's key, answers for another or resets
      another's memory.  The base's operators may query every robot's memory and scorer; the base
      service serves every robot's ``uplink/event``.
    * At a robot's router (``fleet_base``): the base's router may send and receive anything under this
      robot's key (what the base's operators and the peers' merges ask), its replies to this robot's
      snapshot queries, and the base's declarations; this robot's uplink queries its ``uplink/event``
      and ``scorer/*/interesting`` (what it missed while down) and subscribes to its scores and
      previews; this robot's memory may ask peers' snapshots.  Its operators control this robot only.
    """
    rules: Rules = []
    grants: Grants = {}
    for side, on in ((_fleet_robot_side, sec.fleet_base), (_fleet_base_side, sec.fleet_robots)):
        if on:
            more, more_grants = side(sec, keys)
            rules += [x for x in more if x["id"] not in {y["id"] for y in rules}]
            for identity, rule_ids in more_grants.items():
                grants.setdefault(identity, []).extend(rule_ids)
    return rules, grants


def zenoh_entries(sec: SecuritySettings, keys: Keys, role: str, identity: str | None = None,
                  wait_ms: int = SERVICE_CONNECT_TIMEOUT_MS) -> dict[str, Any]:
    """Zenoh config keys and values for a process of a secure deployment.

    The router (``role == "router"``) gets its certificate for listening, the user dictionary and
    the access control; any other role is a client with no listener, under ``identity`` (default:
    the role's identity); a service (not a command-line client) waits ``wait_ms`` for its router.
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
            out["connect/timeout_ms"] = wait_ms
    return out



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
