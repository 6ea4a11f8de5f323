"""Zenoh authentication and access control for skytow, generated in one place.

Every node is a Zenoh user of its own name (``plant``, ``sensor``, ``planner``,
``agent-1..3``, and ``orchestrator`` when it is a client of a router) with a password, and
the node that carries the rules (the orchestrator's listening peer in ``skytow run``, the
router under compose) checks them (``transport/auth/usrpwd``) and enforces an
``access_control`` policy with ``default_permission = "deny"`` that allows exactly:

================  ==========================================  ==============================
who               may put on (``skytow/*/...``)               and is sent (subscribes to)
================  ==========================================  ==============================
a node            its behaviour's publications,               its behaviour's subscriptions,
                  ``clock/done/<node>``,                      ``clock/grant/<node>`` (its
                  ``ctl/final/<node>``; a liveliness token    own grants only), ``ctl/*``
                  ``alive/<node>``
orchestrator      ``clock/grant/*``, ``ctl/start``,           everything under ``skytow/**``
                  ``ctl/stop``                                and the liveliness tokens
================  ==========================================  ==============================

With ``plan_board=True`` (compose: the orchestrator is a client of the router, ``skytow run
--external-nodes``) the rules also allow what :mod:`orchestrator.external` adds: the
orchestrator's queryable and its replies on ``skytow/*/plan`` and its token
``alive/orchestrator``; the nodes' queries on the plan, its replies and that token (their
liveliness subscribers are declarations, allowed to everyone).
:meth:`Access.router_json` is the router's config, :meth:`Access.write_env_file` a
service's credentials (``docker compose`` ``env_file``).

So only the sensor may publish measurements, only the planner the planner's commands, and
only agent i robot i's command: a peer with a wrong password never gets a link, and one
with valid credentials that puts on a key it may not is dropped at the listening node
(ingress), before any subscriber sees it. Declarations (who subscribes to what) reach
everyone; they carry no data.

Zenoh enforces a rule only at the node that carries it (DESIGN.md): in ``skytow run`` all
traffic crosses the orchestrator's peer (the nodes are its clients), under compose the
router. The table of who publishes and subscribes what comes from the caller (the
orchestrator knows the behaviours), so this module stays free of node code.

Passwords are random per run (:func:`Access.generate`) or read from an auth dictionary of
``user:password`` lines (``$SKYTOW_ZENOH_AUTH_FILE``, :func:`Access.from_dictionary`). A node
gets its own from ``$SKYTOW_ZENOH_USER`` / ``$SKYTOW_ZENOH_PASSWORD``, never on its command
line.
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from skytow.transport.control import DONE_KEY, FINAL_KEY, GRANT_KEY
from skytow.transport.session import KEY_ROOT, ZenohEndpoints

USER_ENV = "SKYTOW_ZENOH_USER"
PASSWORD_ENV = "SKYTOW_ZENOH_PASSWORD"
AUTH_FILE_ENV = "SKYTOW_ZENOH_AUTH_FILE"
SECURE_ENV = "SKYTOW_SECURE"
CREDENTIALS_FILE_ENV = "SKYTOW_ZENOH_CREDENTIALS_FILE"
ORCHESTRATOR = "orchestrator"
PASSWORD_BYTES = 18
# The keys every node uses to talk to the clock owner, with {node} for its own name.
NODE_PUTS = (DONE_KEY, FINAL_KEY)
NODE_SUBSCRIPTIONS = (GRANT_KEY, "ctl/*")
ORCHESTRATOR_PUTS = (GRANT_KEY.format(node="*"), "ctl/start", "ctl/stop")
# orchestrator.external: the part under way is queried here, the orchestrator's token there.
PLAN_STREAM = "plan"
ORCHESTRATOR_TOKEN = "alive/orchestrator"
# The router of the compose deployment, as deploy/zenoh-router.json5 has it.
ROUTER_LISTEN = ("tcp/[::]:7447",)


class AccessConfigError(ValueError):
    """Credentials or rules that cannot be used; the message says which and how to fix it."""


def secure_from_env() -> bool:
    """Secure unless ``$SKYTOW_SECURE`` is 0/false/no/off (local runs authenticate by default)."""
    value = os.environ.get(SECURE_ENV, "").strip().lower()
    if value in ("", "1", "true", "yes", "on"):
        return True
    if value in ("0", "false", "no", "off"):
        return False
    raise AccessConfigError(f"${SECURE_ENV}: expected 1/true/yes/on or 0/false/no/off, got {value!r}")


def credentials_from_env() -> tuple[str | None, str | None]:
    """This node's ``(user, password)`` from the environment, or ``(None, None)``.

    ``$SKYTOW_ZENOH_USER`` / ``$SKYTOW_ZENOH_PASSWORD``, or else the ``KEY=value`` file named
    by ``$SKYTOW_ZENOH_CREDENTIALS_FILE`` (what :meth:`Access.write_env_file` writes: under
    compose, the one secret file of this service)."""
    user, password = os.environ.get(USER_ENV) or None, os.environ.get(PASSWORD_ENV) or None
    path = os.environ.get(CREDENTIALS_FILE_ENV, "").strip()
    if user is None and password is None and path:
        try:
            lines = Path(path).read_text().splitlines()
        except OSError as error:
            raise AccessConfigError(f"${CREDENTIALS_FILE_ENV}: cannot read {path}: {error.strerror}") from None
        values = dict(line.split("=", 1) for line in lines if "=" in line and not line.startswith("#"))
        user, password = values.get(USER_ENV) or None, values.get(PASSWORD_ENV) or None
        if user is None or password is None:
            raise AccessConfigError(f"${CREDENTIALS_FILE_ENV}: {path} must hold {USER_ENV}=... and {PASSWORD_ENV}=... lines")
    if (user is None) != (password is None):
        raise AccessConfigError(f"set both ${USER_ENV} and ${PASSWORD_ENV}, or neither")
    return user, password


def _key(run_pattern: str, stream: str) -> str:
    return f"{KEY_ROOT}/{run_pattern}/{stream}"


@dataclass(frozen=True)
class Access:
    """Users, passwords and who may put and receive what.

    Parameters
    ----------
    passwords : Mapping[str, str]
        User (node name, or ``orchestrator``) -> password.
    publications, subscriptions : Mapping[str, Sequence[str]]
        Node -> the streams (keys below ``skytow/<run>/``) it puts on / subscribes to.
    run_pattern : str
        The run-id chunk of the keys the rules cover: ``*`` (any run) or one run id.
    plan_board : bool
        Also allow the plan queries and the orchestrator's token of ``--external-nodes``
        (module docstring), for a router between every node and the orchestrator.
    """

    passwords: Mapping[str, str]
    publications: Mapping[str, Sequence[str]]
    subscriptions: Mapping[str, Sequence[str]]
    run_pattern: str = "*"
    plan_board: bool = False

    def __post_init__(self) -> None:
        missing = sorted(set(self.publications) - set(self.passwords))
        if missing:
            raise AccessConfigError(f"no password for node {missing[0]!r}; the auth dictionary has "
                                    f"{sorted(self.passwords)}: add a '{missing[0]}:<password>' line")
        for user, password in self.passwords.items():
            if not user or ":" in user or not password or "\n" in password or "\n" in user:
                raise AccessConfigError(f"user {user!r}: expected a name without ':' and a non-empty one-line password")

    @classmethod
    def generate(cls, publications: Mapping[str, Sequence[str]], subscriptions: Mapping[str, Sequence[str]],
                 *, run_pattern: str = "*", plan_board: bool = False) -> "Access":
        """Fresh random passwords for every node and the orchestrator."""
        users = [*publications, ORCHESTRATOR]
        return cls({user: secrets.token_urlsafe(PASSWORD_BYTES) for user in users}, publications, subscriptions,
                   run_pattern, plan_board)

    @classmethod
    def from_dictionary(cls, path: str | Path, publications: Mapping[str, Sequence[str]],
                        subscriptions: Mapping[str, Sequence[str]], *, run_pattern: str = "*",
                        plan_board: bool = False) -> "Access":
        """Passwords from an auth dictionary file (``user:password`` lines)."""
        passwords = {}
        for number, line in enumerate(Path(path).read_text().splitlines(), start=1):
            if not line.strip() or line.lstrip().startswith("#"):
                continue
            user, colon, password = line.strip().partition(":")
            if not colon:
                raise AccessConfigError(f"{path}:{number}: expected 'user:password', got {line.strip()[:40]!r}")
            passwords[user] = password
        return cls(passwords, publications, subscriptions, run_pattern, plan_board)

    # -- what a node and the listening node get -----------------------------------------
    def node_env(self, node: str) -> dict[str, str]:
        """The environment that gives ``node`` its credentials."""
        return {USER_ENV: node, PASSWORD_ENV: self.passwords[node]}

    def write_dictionary(self, path: str | Path) -> Path:
        """The ``user:password`` file the listening node checks newcomers against (mode 0600)."""
        return _write_private(path, "".join(f"{user}:{password}\n" for user, password in self.passwords.items()))

    def write_env_file(self, user: str, path: str | Path) -> Path:
        """``user``'s credentials as ``KEY=value`` lines (a compose ``env_file``, mode 0600)."""
        return _write_private(path, "".join(f"{key}={value}\n" for key, value in self.node_env(user).items()))

    def router_json(self, dictionary_file: str | Path, *, listen: Sequence[str] = ROUTER_LISTEN) -> dict[str, Any]:
        """A Zenoh router's config (as JSON) that checks passwords and enforces the rules."""
        return {"mode": "router", "listen": {"endpoints": list(listen)},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True}},
                "transport": {"auth": {"usrpwd": {"dictionary_file": str(dictionary_file)}}},
                "access_control": self.acl_json()}

    def listener_json(self, listen: Sequence[str], dictionary_file: str | Path, *, mode: str = "peer") -> dict[str, Any]:
        """The Zenoh config (as JSON) of the node that checks passwords and enforces the rules."""
        config = ZenohEndpoints(mode=mode, listen=tuple(listen), auth_dictionary_file=str(dictionary_file)).as_json()
        config["access_control"] = self.acl_json()
        return config

    def listener_config(self, listen: Sequence[str], dictionary_file: str | Path):
        import zenoh

        return zenoh.Config.from_json5(json.dumps(self.listener_json(listen, dictionary_file)))

    # -- the rules ------------------------------------------------------------------------
    def acl_json(self) -> dict[str, Any]:
        """The ``access_control`` section: deny by default, allow what the table says."""
        rules, subjects, policies = [], [], []
        for user in [*self.publications, ORCHESTRATOR]:
            user_rules = self._rules(user)
            rules.extend(user_rules)
            subjects.append({"id": f"user {user}", "usernames": [user]})
            policies.append({"id": f"policy {user}", "rules": [rule["id"] for rule in user_rules],
                             "subjects": [f"user {user}"]})
        everyone = {"id": "everyone: declarations", "permission": "allow", "flows": ["egress", "ingress"],
                    "messages": ["declare_subscriber", "declare_liveliness_subscriber"],
                    "key_exprs": [f"{KEY_ROOT}/**"]}
        rules.append(everyone)
        for policy in policies:
            policy["rules"].append(everyone["id"])
        return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
                "policies": policies}

    def _rule(self, rule_id: str, flow: str, messages: Sequence[str], streams: Sequence[str]) -> dict[str, Any]:
        return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": list(messages),
                "key_exprs": [_key(self.run_pattern, stream) for stream in streams]}

    def _plan_board_rules(self, user: str) -> list[dict[str, Any]]:
        """What orchestrator.external adds, seen from the router (ingress: from ``user``).

        Measured with zenoh 1.10.2: a liveliness subscriber with history learns of a token
        declared before it without any ``liveliness_query``, so none is allowed."""
        if user == ORCHESTRATOR:
            return [self._rule(f"{user}: plan board", "ingress", ["declare_queryable", "reply"], [PLAN_STREAM]),
                    self._rule(f"{user}: plan queries", "egress", ["query"], [PLAN_STREAM]),
                    self._rule(f"{user}: own token", "ingress", ["liveliness_token"], [ORCHESTRATOR_TOKEN])]
        return [self._rule(f"{user}: plan query", "ingress", ["query"], [PLAN_STREAM]),
                self._rule(f"{user}: plan", "egress", ["reply"], [PLAN_STREAM]),
                self._rule(f"{user}: orchestrator token", "egress", ["liveliness_token"], [ORCHESTRATOR_TOKEN])]

    def _rules(self, user: str) -> list[dict[str, Any]]:
        if user == ORCHESTRATOR:
            puts, receives = list(ORCHESTRATOR_PUTS), ["**"]
            tokens_out, tokens_in = ["alive/*"], []
        else:
            puts = [*self.publications[user], *(key.format(node=user) for key in NODE_PUTS)]
            receives = [*self.subscriptions.get(user, ()), *(key.format(node=user) for key in NODE_SUBSCRIPTIONS)]
            tokens_out, tokens_in = [], [f"alive/{user}"]
        rules = [
            {"id": f"{user}: put", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
             "key_exprs": [_key(self.run_pattern, key) for key in puts]},
            {"id": f"{user}: receive", "permission": "allow", "flows": ["egress"], "messages": ["put"],
             "key_exprs": [_key(self.run_pattern, key) for key in receives]},
        ]
        if tokens_in:
            rules.append({"id": f"{user}: token", "permission": "allow", "flows": ["ingress"],
                          "messages": ["liveliness_token"], "key_exprs": [_key(self.run_pattern, k) for k in tokens_in]})
        if tokens_out:
            rules.append({"id": f"{user}: tokens", "permission": "allow", "flows": ["egress"],
                          "messages": ["liveliness_token", "liveliness_query", "reply"],
                          "key_exprs": [_key(self.run_pattern, k) for k in tokens_out]})
        return rules + (self._plan_board_rules(user) if self.plan_board else [])


def _write_private(path: str | Path, text: str) -> Path:
    """``text`` to ``path``, readable by its owner only (secrets)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(descriptor, "w") as file:
        file.write(text)
    os.chmod(path, 0o600)  # an existing file keeps its mode through O_CREAT
    return path
