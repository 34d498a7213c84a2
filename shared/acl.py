"""Zenoh access control for a router, derived from the key table.

Identities are certificate common names (mutual TLS); each maps to a role
(router, robot, station, policy, recorder, ui). What a role may do follows from
:mod:`keys`: a key's ``publisher`` names the role that may put on it (or
declare its queryable), a query key's ``callers`` names who may ask it. So a
new key gets its rule where it is declared, and nowhere else.

Everything not allowed is denied (``default_permission = "deny"``): a client
whose CN is unknown, or who has no certificate, can neither publish, query,
subscribe nor see presence. Linked routers trust each other (role ``router``):
each router enforces the rules of its own clients.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from . import keys
from .config import setting
from .errors import ConfigError

ROLES: tuple[str, ...] = ("router", "robot", "station", "policy", "recorder", "ui")
EVERYONE = ("every", "any", "benchmarks")  # publisher words meaning "every known identity"

_ALL_MESSAGES = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
]
_OBSERVE = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "reply"]


@dataclass(frozen=True)
class AccessControlConfig:
    """Which certificate common names hold which role; off means every client may do anything."""

    enabled: bool = setting(
        False, "Enforce access control (needs TLS listeners with mutual authentication): deny all that is not allowed"
    )
    router: tuple[str, ...] = setting(("router",), "CNs of linked routers (trusted: they enforce their own clients)")
    robot: tuple[str, ...] = setting(("robot",), "CNs that may act as the robot (publish state, serve mode)")
    station: tuple[str, ...] = setting(("station",), "CNs that may act as the station (publish commands, cues)")
    policy: tuple[str, ...] = setting(("policy",), "CNs that may act as the policy (publish action chunks)")
    recorder: tuple[str, ...] = setting(("recorder",), "CNs that may act as the recorder")
    ui: tuple[str, ...] = setting(("ui",), "CNs that may act as the dashboard (mode, channels, virtual operator)")

    def names(self) -> dict[str, tuple[str, ...]]:
        return {role: tuple(getattr(self, role)) for role in ROLES}


def writer_roles(spec: keys.KeySpec) -> tuple[str, tuple[str, ...], bool]:
    """(message kind, roles, per-service) for a key: who may put on it / serve it / hold its token.

    ``per-service`` means the key has a ``{service}`` chunk and each role may only use its own.
    """
    word = spec.publisher.split(" ", 1)[0]
    kind = {"query": "declare_queryable", "liveliness": "liveliness_token"}.get(spec.qos, "put")
    roles = ROLES if word in EVERYONE else tuple(r for r in ROLES if r == word)
    per_service = "{service}" in spec.template and word == "every"
    return kind, roles, per_service


def caller_roles(spec: keys.KeySpec) -> tuple[str, ...]:
    """Who may send queries to a queryable key (every known identity unless the key names its callers)."""
    return tuple(spec.callers) if spec.callers else ROLES


def _key(spec: keys.KeySpec, robot_id: str, role: str | None) -> str:
    params: dict[str, str] = {}
    for name in ("service", "camera", "stream", "instance"):
        if "{" + name + "}" in spec.template:
            params[name] = role if (name == "service" and role is not None) else "*"
    key = spec.key(robot_id, **params)
    if spec.qos == "liveliness":  # a token key may carry more chunks (the instance)
        key = key.rsplit("/", 1)[0] + "/**"
    return key


def _rule(rule_id: str, messages: list[str], key_exprs: list[str], flows: list[str]) -> dict[str, Any]:
    return {"id": rule_id, "permission": "allow", "flows": flows, "messages": messages, "key_exprs": key_exprs}


def acl_json(cfg: AccessControlConfig, robot_id: str, specs: tuple[keys.KeySpec, ...] = keys.ALL) -> dict[str, Any]:
    """The ``access_control`` section of a router's Zenoh config."""
    prefix = f"tripilot/{keys.check_robot_id(robot_id)}/**"
    names = cfg.names()
    for role, cns in names.items():
        if role != "router" and not cns:
            raise ConfigError(f"access_control.{role} must name at least one certificate CN", field=role)
    rules: list[dict[str, Any]] = [
        _rule("known-receive", _ALL_MESSAGES, [prefix], ["egress"]),
        _rule("known-observe", _OBSERVE, [prefix], ["ingress"]),
        _rule("router-trust", _ALL_MESSAGES, ["**"], ["ingress", "egress"]),
    ]
    policies: list[dict[str, Any]] = [
        {"id": "known", "rules": ["known-receive", "known-observe"], "subjects": [r for r in ROLES if names[r]]},
    ]
    if names["router"]:
        policies.append({"id": "routers", "rules": ["router-trust"], "subjects": ["router"]})
    for role in ROLES:
        if role == "router" or not names[role]:
            continue
        grants: dict[str, list[str]] = {}
        for spec in specs:
            kind, roles, per_service = writer_roles(spec)
            if role in roles:
                grants.setdefault(kind, []).append(_key(spec, robot_id, role if per_service else None))
                if kind == "put":
                    grants.setdefault("delete", []).append(_key(spec, robot_id, role if per_service else None))
            if spec.qos == "query" and role in caller_roles(spec):
                grants.setdefault("query", []).append(_key(spec, robot_id, None))
        ids = []
        for kind, exprs in grants.items():
            rid = f"{role}-{kind}"
            rules.append(_rule(rid, [kind], sorted(set(exprs)), ["ingress"]))
            ids.append(rid)
        policies.append({"id": role, "rules": ids, "subjects": [role]})
    subjects = [
        {"id": role, "cert_common_names": list(names[role]), "link_protocols": ["tls", "quic"]}
        for role in ROLES
        if names[role]
    ]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def role_of(cn: str, cfg: AccessControlConfig) -> str | None:
    """The role a common name holds (the first, if several), or None for a stranger."""
    for role, cns in cfg.names().items():
        if cn in cns:
            return role
    return None


def summary(cfg: AccessControlConfig) -> Mapping[str, tuple[str, ...]]:
    return {r: c for r, c in cfg.names().items() if c}
