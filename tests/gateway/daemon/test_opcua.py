"""The OPC UA server's two guards of its Stop, each alone (the daemon's tests show them
together, where either would hide the other's absence): the permission rules let a Call
through only for a logged-in operator, and the Stop method itself refuses a call that did
not come through them. And the login: only the daemon's token is an operator's password."""

from __future__ import annotations

import contextvars
from pathlib import Path

from asyncua import ua
from asyncua.crypto.permission_rules import User, UserRole
from asyncua.ua.object_ids import ObjectIds
from asyncua.ua.status_codes import StatusCodes

from gateway.daemon.opcua import OpcUaServer, Operators, Permissions

TOKEN = "opcua-operator-token-0123456789"
CALL = ua.NodeId(ua.Int32(ObjectIds.CallRequest_Encoding_DefaultBinary))
WRITE = ua.NodeId(ua.Int32(ObjectIds.WriteRequest_Encoding_DefaultBinary))
READ = ua.NodeId(ua.Int32(ObjectIds.ReadRequest_Encoding_DefaultBinary))
BROWSE = ua.NodeId(ua.Int32(ObjectIds.BrowseRequest_Encoding_DefaultBinary))
ADD_NODES = ua.NodeId(ua.Int32(ObjectIds.AddNodesRequest_Encoding_DefaultBinary))


def test_the_permission_rules_let_only_an_operator_call_and_nobody_write() -> None:
    contextvars.copy_context().run(_rules)  # who may call, as the rules set it, stays there


def _rules() -> None:
    rules = Permissions()
    anonymous = User(role=UserRole.Anonymous)
    operator = User(role=UserRole.User, name="alice")
    admin = User(role=UserRole.Admin, name="root")
    for user in (anonymous, operator, admin):
        assert rules.check_validity(user, READ, None) is True
        assert rules.check_validity(user, BROWSE, None) is True
        assert rules.check_validity(user, WRITE, None) is False
        assert rules.check_validity(user, ADD_NODES, None) is False
    assert rules.check_validity(anonymous, CALL, None) is False
    assert rules.check_validity(admin, CALL, None) is False  # no role but an operator's
    assert rules.check_validity(operator, CALL, None) is True


async def test_the_stop_method_refuses_a_call_that_did_not_pass_the_rules(tmp_path: Path) -> None:
    stopped: list[str] = []

    async def stop_all(user: str) -> str:
        stopped.append(user)
        return "stopped"

    async def status() -> dict[str, object]:
        return {}

    server = OpcUaServer("cell", [], status, list, stop=stop_all, token=TOKEN, cert_dir=tmp_path)
    result = await server._stop_called(ua.NodeId(ua.Int32(1)))
    assert isinstance(result, ua.StatusCode)
    assert result.value == StatusCodes.BadUserAccessDenied
    assert stopped == []


def test_only_the_daemons_token_makes_an_operator() -> None:
    users = Operators(TOKEN)
    anonymous = users.get_user(None)
    assert anonymous is not None and anonymous.role is UserRole.Anonymous
    alice = users.get_user(None, username="alice", password=TOKEN)
    assert alice is not None and alice.role is UserRole.User and alice.name == "alice"
    assert users.get_user(None, username="alice", password=TOKEN + "x") is None
    assert users.get_user(None, username="alice", password="") is None
    assert users.get_user(None, username="", password=TOKEN) is None  # no name, no operator
    assert Operators("").get_user(None, username="alice", password="") is None
