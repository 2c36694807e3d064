"""Who may connect to a deployment's Zenoh session and what each identity may do: the user dictionary
(usrpwd) and the access-control file (Zenoh's ``access_control``), read and checked before anything opens
(RUNTIME.md §1: Zenoh accepts some wrong ACLs silently, e.g. a policy naming an unknown rule).

Users file: one ``user:password`` per line, split at the first ``:``, both trimmed and non-empty; blank
lines and lines starting with ``#`` are ignored. The user ``pbvic`` and every ``pbvic-*`` are reserved: the
supervisor gives each of the stack's own processes an identity of its own (:data:`STACK_IDENTITIES`) with a
new password at each start. A password that still starts with ``CHANGE-ME`` (the shipped example's
placeholders) is refused when the session opens (:func:`placeholders`).

ACL file: the JSON5 object of Zenoh's ``access_control`` (``deploy/zenoh/access-control.json5``), checked
here field by field; it must enable access control and says what people's identities may do (operator,
monitor, a remote estimator). The stack's own rules are not the operator's to write: :func:`stack_acl` adds
them, each process scoped to what it publishes (:data:`STACK_PUBLISHES`), over loopback only, none
answering queries (only the supervisor, the router itself, answers ``cmd/**`` and ``clock/now``). A file that
names a reserved user or id is refused.

A users file (like a password file, pbvic/config/deployment.py ``read_password``) is refused when group or
others may read it: ``chmod 600`` (pbvic/config/secret_files.py).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, ValidationError, model_validator

from .base import _Strict, format_validation_error
from .secret_files import check_private_file

__all__ = ["STACK_USER", "STACK_IDENTITIES", "STACK_PUBLISHES", "is_reserved_user", "stack_acl", "PLACEHOLDER",
           "MESSAGES", "read_users", "placeholders", "read_acl", "AccessControl"]

#: the stack's own name: the user ``pbvic`` and every ``pbvic-*`` are reserved for its processes
STACK_USER = "pbvic"
#: the identity of each of the supervisor's own processes (a simulation's cell runs the camera node)
STACK_IDENTITIES = {"control": "pbvic-control", "estimation": "pbvic-estimation", "camera": "pbvic-camera"}
#: what each publishes, under ``pbvic/<robot>/`` (and its liveliness token ``alive/<role>``); nothing else
STACK_PUBLISHES = {
    "control": ("arm/**", "ft/**", "control/**", "timing/control"),
    "estimation": ("estimator/**", "timing/estimation"),
    "camera": ("camera/**",),
}
#: how the shipped example's passwords start: a session never opens with one of them
PLACEHOLDER = "CHANGE-ME"
MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
            "declare_liveliness_subscriber", "liveliness_query")

_NonEmpty = Annotated[str, Field(min_length=1)]


def read_users(path: str | Path, *, private: bool = True) -> dict[str, str]:
    """``{user: password}`` of a users file; ValueError naming the file and line. ``private``: also refuse a
    file that group or others may read (:func:`~pbvic.config.secret_files.check_private_file`), as every use
    does; only a config check of the text (the shipped example's mode is git's) leaves it out."""
    path = Path(path)
    if private:
        check_private_file(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ValueError(f"cannot read {path}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a UTF-8 text file") from None
    users: dict[str, str] = {}
    for i, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        user, sep, password = (p.strip() for p in line.partition(":"))
        where = f"{path} line {i}"
        if not sep:
            raise ValueError(f"{where}: expected user:password")
        if not user or not password:
            raise ValueError(f"{where}: the user and the password must both be non-empty")
        if any(c.isspace() for c in user):
            raise ValueError(f"{where}: user {user!r} contains white space")
        if is_reserved_user(user):
            raise ValueError(f"{where}: user {user!r} is reserved for the stack's own processes (the "
                             "supervisor gives them identities with new passwords at each start)")
        if user in users:
            raise ValueError(f"{where}: user {user!r} is given twice")
        users[user] = password
    if not users:
        raise ValueError(f"{path}: no user:password line (an empty dictionary would refuse everyone)")
    return users


def is_reserved_user(name: str) -> bool:
    """Whether ``name`` is one of the stack's own identities (``pbvic``, ``pbvic-*``)."""
    return name == STACK_USER or name.startswith(STACK_USER + "-")


def placeholders(users: dict[str, str]) -> list[str]:
    """The users whose password is still the example's placeholder."""
    return [u for u, p in users.items() if p.startswith(PLACEHOLDER)]


# --- the ACL -----------------------------------------------------------------------------------------------
class _Rule(_Strict):
    id: _NonEmpty
    messages: Annotated[list[Literal[MESSAGES]], Field(min_length=1)]  # type: ignore[valid-type]
    flows: Annotated[list[Literal["ingress", "egress"]], Field(min_length=1)] = ["ingress", "egress"]
    permission: Literal["allow", "deny"]
    key_exprs: Annotated[list[_NonEmpty], Field(min_length=1)]


class _Subject(_Strict):
    id: _NonEmpty
    # each property optional; a given one must not be empty (Zenoh refuses that)
    usernames: Annotated[list[_NonEmpty], Field(min_length=1)] | None = None
    interfaces: Annotated[list[_NonEmpty], Field(min_length=1)] | None = None
    cert_common_names: Annotated[list[_NonEmpty], Field(min_length=1)] | None = None
    link_protocols: Annotated[list[_NonEmpty], Field(min_length=1)] | None = None
    zids: Annotated[list[_NonEmpty], Field(min_length=1)] | None = None


class _Policy(_Strict):
    id: str | None = None
    rules: Annotated[list[_NonEmpty], Field(min_length=1)]
    subjects: Annotated[list[_NonEmpty], Field(min_length=1)]


class AccessControl(_Strict):
    enabled: bool
    default_permission: Literal["allow", "deny"]
    rules: list[_Rule]
    subjects: list[_Subject]
    policies: list[_Policy]

    @model_validator(mode="after")
    def _consistent(self):
        if not self.enabled:
            raise ValueError("enabled: expected true (remove zenoh.acl_file to run without access control)")
        for what, items in (("rules", self.rules), ("subjects", self.subjects), ("policies", self.policies)):
            for i, x in enumerate(items):
                if x.id is not None and x.id.startswith(_STACK_ID):
                    raise ValueError(f"{what}[{i}].id: {x.id!r}: ids starting with {_STACK_ID!r} are the stack's own")
        for what, items in (("rules", self.rules), ("subjects", self.subjects)):
            ids = [x.id for x in items]
            dup = sorted({i for i in ids if ids.count(i) > 1})
            if dup:
                raise ValueError(f"{what}: id {dup[0]!r} is given twice")
        rule_ids, subject_ids = {r.id for r in self.rules}, {s.id for s in self.subjects}
        for i, p in enumerate(self.policies):
            for r in p.rules:
                if r not in rule_ids:
                    raise ValueError(f"policies[{i}].rules: no rule has the id {r!r}")
            for s in p.subjects:
                if s not in subject_ids:
                    raise ValueError(f"policies[{i}].subjects: no subject has the id {s!r}")
        for i, subject in enumerate(self.subjects):
            reserved = [u for u in subject.usernames or () if is_reserved_user(u)]
            if reserved:
                raise ValueError(f"subjects[{i}].usernames: {reserved[0]!r} is the stack's own: the supervisor adds "
                                 "its processes' rules itself, each scoped to what it publishes (remove this "
                                 "subject and its policy)")
        return self


_STACK_ID = "pbvic-"


def stack_acl(acl: dict, robot: str) -> dict:
    """``acl`` (an operator's ``access_control``, as :func:`read_acl` returns it) with the rules of the stack's
    own processes added: each identity of :data:`STACK_IDENTITIES`, from this host's loopback only, may put on
    the keys of :data:`STACK_PUBLISHES` and declare its liveliness token, subscribe to and receive every key
    of ``pbvic/<robot>/``, and query the supervisor's clock; nothing else (with the operator's
    ``default_permission = "deny"``): no queryable (the supervisor alone answers ``cmd/**``), no command."""
    base = f"pbvic/{robot}/"

    def rule(name, messages, flows, keys):
        return {"id": _STACK_ID + name, "messages": list(messages), "flows": list(flows), "permission": "allow",
                "key_exprs": [base + k for k in keys]}

    rules = [rule("read", ("declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"), ("ingress",),
                  ("**",)),
             # what the router sends it: samples, tokens, and the others' declarations (a publisher knows it is
             # matched, a query where to go)
             rule("receive", ("put", "delete", "liveliness_token", "declare_subscriber", "declare_queryable",
                              "declare_liveliness_subscriber"), ("egress",), ("**",)),
             rule("clock", ("query",), ("ingress",), ("clock/now",)),
             rule("clock-reply", ("reply",), ("egress",), ("clock/now",))]
    subjects, policies = [], []
    for role, user in STACK_IDENTITIES.items():
        rules.append(rule(f"{role}-publish", ("put", "delete"), ("ingress",), STACK_PUBLISHES[role]))
        rules.append(rule(f"{role}-alive", ("liveliness_token",), ("ingress",), (f"alive/{role}",)))
        subjects.append({"id": _STACK_ID + role, "usernames": [user], "interfaces": ["lo"]})
        policies.append({"id": _STACK_ID + role, "subjects": [_STACK_ID + role],
                         "rules": [_STACK_ID + r for r in ("read", "receive", "clock", "clock-reply", f"{role}-publish",
                                                           f"{role}-alive")]})
    return {**acl, "rules": [*acl["rules"], *rules], "subjects": [*acl["subjects"], *subjects],
            "policies": [*acl["policies"], *policies]}


_WRAP = "{plugins: {pbvic_acl: "


def _json5_error(msg: str) -> str:
    """Zenoh's JSON5 parse error as ``line L, column C: what was expected`` in the file's own coordinates."""
    m = re.search(r"--> (\d+):(\d+)", msg)
    what = msg.rsplit("= ", 1)[-1].strip() if "= " in msg else " ".join(msg.split())
    if not m:
        return what
    line, col = int(m.group(1)), int(m.group(2))
    return f"line {line}, column {col - len(_WRAP) if line == 1 else col}: {what}"


def _zerror(exc: Exception) -> str:
    return " ".join(str(exc).split(" at /", 1)[0].split())


def read_acl(path: str | Path) -> dict:
    """The ``access_control`` object of an ACL file, checked; ValueError naming the file and field."""
    import zenoh

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ValueError(f"cannot read {path}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a UTF-8 text file") from None
    try:  # Zenoh's own JSON5 parser (a plugin's section is kept as written), so the file means what it means to Zenoh
        data = json.loads(zenoh.Config.from_json5(_WRAP + text + "\n}}").get_json("plugins/pbvic_acl"))
    except Exception as exc:  # noqa: BLE001 - zenoh.ZError
        raise ValueError(f"{path}: not valid JSON5: {_json5_error(str(exc))}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON5 object {{ enabled, default_permission, rules, subjects, "
                         "policies }")
    try:
        acl = AccessControl.model_validate(data)
    except ValidationError as exc:
        raise ValueError(format_validation_error(exc, str(path))) from None
    out = acl.model_dump(exclude_none=True)
    try:  # and what Zenoh itself checks of an access_control section
        zenoh.Config.from_json5(json.dumps({"access_control": out}))
    except Exception as exc:  # noqa: BLE001
        raise ValueError(f"{path}: Zenoh refuses it: {_zerror(exc)}") from None
    return out
