"""The access keys of a deployment ([zenoh] users_file, acl_file, user, password_file) and [lifecycle]:
every malformed file or combination is a configuration error naming the key, exit status 2, no traceback,
nothing started; the shipped example's placeholder passwords are refused before anything starts; pbvic
ctl's own usage errors."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pbvic.cli import main
from pbvic.config.access import read_acl, read_users
from pbvic.config.deployment import load_deployment

from conftest import CELL_WITHOUT_ZENOH

ROOT = Path(__file__).resolve().parents[1]
SHIPPED_ACL = (ROOT / "deploy/zenoh/access-control.json5").read_text()

BASE = CELL_WITHOUT_ZENOH
ZENOH = '[zenoh]\nlisten = ["tcp/127.0.0.1:0"]\nusers_file = "users.txt"\nacl_file = "acl.json5"\n'
USERS = "operator:a-real-secret\nmonitor:another-one\n"


def _acl(old: str, new: str) -> str:
    assert old in SHIPPED_ACL, old
    return SHIPPED_ACL.replace(old, new, 1)


# name: (the deployment's [zenoh] and later sections, users file, ACL file, what the error must contain)
CASES = {
    "acl_without_users": ('[zenoh]\nlisten = ["tcp/127.0.0.1:0"]\nacl_file = "acl.json5"\n', USERS, SHIPPED_ACL,
                          "acl_file needs users_file"),
    "users_without_listen": ('[zenoh]\nlisten = []\nconnect = ["tcp/127.0.0.1:7447"]\nusers_file = "users.txt"\n',
                             USERS, SHIPPED_ACL, "users_file needs listen"),
    "missing_users_file": (ZENOH.replace("users.txt", "none.txt"), USERS, SHIPPED_ACL,
                           "zenoh.users_file: file not found"),
    "missing_acl_file": (ZENOH.replace("acl.json5", "none.json5"), USERS, SHIPPED_ACL, "zenoh.acl_file: file not found"),
    "user_without_password_file": (ZENOH + 'user = "operator"\n', USERS, SHIPPED_ACL, "user and password_file"),
    "user_with_a_colon": (ZENOH + 'user = "a:b"\npassword_file = "users.txt"\n', USERS, SHIPPED_ACL, "zenoh.user"),
    "empty_password_file": (ZENOH + 'user = "op"\npassword_file = "empty.pw"\n', USERS, SHIPPED_ACL,
                            "zenoh.password_file:"),
    "users_line_without_colon": (ZENOH, "operator\n", SHIPPED_ACL, "line 1: expected user:password"),
    "users_empty_password": (ZENOH, "operator:\n", SHIPPED_ACL, "both be non-empty"),
    "users_reserved_user": (ZENOH, "pbvic:secret\n", SHIPPED_ACL, "'pbvic' is reserved"),
    "users_twice": (ZENOH, USERS + "operator:x\n", SHIPPED_ACL, "'operator' is given twice"),
    "users_only_comments": (ZENOH, "# nobody\n\n", SHIPPED_ACL, "no user:password line"),
    "users_placeholder": (ZENOH, "operator:CHANGE-ME-operator\nmonitor:fine\n", SHIPPED_ACL, "placeholder password"),
    "acl_not_json5": (ZENOH, USERS, "{ enabled: tru", "not valid JSON5"),
    "acl_not_an_object": (ZENOH, USERS, "[1, 2]", "expected a JSON5 object"),
    "acl_disabled": (ZENOH, USERS, _acl("enabled: true", "enabled: false"), "enabled: expected true"),
    "acl_unknown_message": (ZENOH, USERS, _acl('messages: ["query"] }', 'messages: ["get"] }'), "messages"),
    "acl_unknown_flow": (ZENOH, USERS, _acl('flows: ["ingress"]', 'flows: ["inbound"]'), "flows"),
    "acl_empty_key_exprs": (ZENOH, USERS, _acl('key_exprs: ["pbvic/*/cmd/status"]', "key_exprs: []"), "key_exprs"),
    "acl_unknown_key": (ZENOH, USERS, _acl("enabled: true,", "enabled: true, defaults: 1,"), "defaults: unknown key"),
    "acl_policy_unknown_rule": (ZENOH, USERS, _acl('rules: ["subscribe", "receive", "status", "status_reply"]',
                                                   'rules: ["all"]'),
                                "no rule has the id 'all'"),
    "acl_policy_unknown_subject": (ZENOH, USERS, _acl('subjects: ["monitor"] }', 'subjects: ["monitors"] }'),
                                   "no subject has the id 'monitors'"),
    "acl_duplicate_rule_id": (ZENOH, USERS, _acl('{ id: "receive"', '{ id: "subscribe"'), "given twice"),
    "acl_empty_subject_list": (ZENOH, USERS, _acl('usernames: ["monitor"]', "usernames: []"), "usernames"),
    "users_reserved_stack_identity": (ZENOH, USERS + "pbvic-control:secret\n", SHIPPED_ACL,
                                      "'pbvic-control' is reserved"),
    "acl_names_the_stack": (ZENOH, USERS, _acl('{ id: "monitor", usernames: ["monitor"] },',
                                               '{ id: "monitor", usernames: ["monitor"] },\n'
                                               '    { id: "stack", usernames: ["pbvic-estimation"] },'),
                            "'pbvic-estimation' is the stack's own: the supervisor adds its processes' rules"),
    "acl_reserved_rule_id": (ZENOH, USERS, _acl('{ id: "receive"', '{ id: "pbvic-receive"'),
                             "ids starting with 'pbvic-' are the stack's own"),
    "lifecycle_unknown_mode": (ZENOH + '[lifecycle]\nmode = "daemon"\n', USERS, SHIPPED_ACL, "lifecycle.mode"),
    "lifecycle_start_for_a_run": (ZENOH + '[lifecycle]\nstart = "active"\n', USERS, SHIPPED_ACL,
                                  "start: only for mode = 'service'"),
    "lifecycle_unknown_start": (ZENOH + '[lifecycle]\nmode = "service"\nstart = "running"\n', USERS, SHIPPED_ACL,
                                "lifecycle.start"),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_bad_access_config_names_the_key_and_exits_2(name, tmp_path, capsys):
    zenoh, users, acl, expected = CASES[name]
    (tmp_path / "users.txt").write_text(users)
    (tmp_path / "acl.json5").write_text(acl)
    (tmp_path / "empty.pw").write_text("\n")
    for name in ("users.txt", "empty.pw"):  # private, as secret files must be
        os.chmod(tmp_path / name, 0o600)
    path = tmp_path / "robot.toml"
    path.write_text(BASE + zenoh)
    rc = main(["run", "--config", str(path), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "configuration error" in err and expected in err, err
    assert "Traceback" not in err
    assert not (tmp_path / "out").exists()  # nothing started


def test_a_good_access_config_loads_with_its_paths_resolved(tmp_path):
    (tmp_path / "users.txt").write_text("# comment\n\n operator : a secret with spaces \nmonitor:x\n")
    (tmp_path / "acl.json5").write_text(SHIPPED_ACL)
    (tmp_path / "op.pw").write_text("pw\n")
    for name in ("users.txt", "op.pw"):
        os.chmod(tmp_path / name, 0o600)
    path = tmp_path / "robot.toml"
    path.write_text(BASE + ZENOH + 'user = "operator"\npassword_file = "op.pw"\n[lifecycle]\nmode = "service"\n')
    dep = load_deployment(path)
    assert dep.zenoh.users_file == str(tmp_path / "users.txt") and dep.zenoh.acl_file == str(tmp_path / "acl.json5")
    assert dep.lifecycle.start_state == "inactive"
    assert read_users(dep.zenoh.users_file) == {"operator": "a secret with spaces", "monitor": "x"}
    acl = read_acl(dep.zenoh.acl_file)
    assert acl["default_permission"] == "deny" and {s["id"] for s in acl["subjects"]} == {"operator", "monitor"}
    json.dumps(acl)  # what goes into the Zenoh config


def test_the_shipped_robot_config_refuses_the_example_passwords(tmp_path, capsys):
    # the shipped tree as installed: the example users file private (git keeps no modes but x)
    shutil.copytree(ROOT / "deploy/zenoh", tmp_path / "zenoh")
    (tmp_path / "config").mkdir()
    shutil.copy(ROOT / "deploy/config/robot-c4g.toml", tmp_path / "config")
    os.chmod(tmp_path / "zenoh/users.example.txt", 0o600)
    rc = main(["run", "--config", str(tmp_path / "config/robot-c4g.toml"), "--out", "/nonexistent/never"])
    err = capsys.readouterr().err
    assert rc == 2 and "placeholder password" in err and "users.example.txt" in err, err
    os.chmod(tmp_path / "zenoh/users.example.txt", 0o644)  # and readable by others: refused for that first
    rc = main(["run", "--config", str(tmp_path / "config/robot-c4g.toml"), "--out", "/nonexistent/never"])
    err = capsys.readouterr().err
    assert rc == 2 and "zenoh.users_file" in err and "chmod 600" in err and "Traceback" not in err, err


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=200))
def test_users_files_of_any_text_are_read_or_refused_with_a_reason(tmp_path_factory, text):
    path = tmp_path_factory.mktemp("u") / "users.txt"
    path.write_text(text, encoding="utf-8")
    os.chmod(path, 0o600)
    try:
        users = read_users(path)
    except ValueError as exc:
        assert str(path) in str(exc)
        return
    assert users and all(u and p and ":" not in u for u, p in users.items())


@settings(max_examples=100, deadline=None)
@given(st.text(max_size=200))
def test_acl_files_of_any_text_are_read_or_refused_with_a_reason(tmp_path_factory, text):
    path = tmp_path_factory.mktemp("a") / "acl.json5"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ValueError, match=str(path).replace("/", ".")):
        read_acl(path)  # no random text is a valid ACL that names the stack's user


@pytest.mark.parametrize("argv, expected", [
    (["ctl", "status", "--user", "operator"], "--user and --password-file go together"),
    (["ctl", "status", "--password-file", "x"], "--user and --password-file go together"),
    (["ctl", "status", "--user", "op", "--password-file", "/nonexistent/pw"], "--password-file: cannot read"),
    (["ctl", "a/b"], "command 'a/b'"),
    (["ctl", "**"], "command '**'"),
    (["ctl", "status", "--timeout", "0"], "--timeout"),
])
def test_ctl_usage_errors_exit_2(argv, expected, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert expected in err and "Traceback" not in err, err
