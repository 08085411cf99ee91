"""The daemon's OPC UA server (``[daemon] opcua = "127.0.0.1:4840"``): what plant software
(a SCADA, an MES) reads, from asyncua, on the daemon's own event loop. Off unless the cell
file names the address. No node can be written. Read-only unless ``opcua_stop = true``,
which adds one method, ``Stop`` on the motion device system (all motion, as `cellsync stop`:
every arm brakes, a run ends stopped and is journalled so, naming the OPC UA user). Stop is
not a safety function: the hardware e-stop stays what stops a cell safely.

Who may call Stop: a session activated with a user name and, as its password, the daemon's
token (``[daemon] token_file``, the secret that already gates the control API over TCP).
Anonymous sessions still read everything and call nothing; a wrong password is refused at
activation (BadUserAccessDenied), a call without the login at the call (the permission
rules below). With Stop on, the server has a certificate of its own (self-signed, made at
the first start in the state directory, its key readable by the daemon only) and also
offers Basic256Sha256 SignAndEncrypt, so the password is encrypted with the server's key
even on the unencrypted endpoint (asyncua's client does so unasked).

The address space follows OPC 40010 (Robotics) where it fits, without loading its
nodeset: under Objects, ``DeviceSet/<cell>`` is the motion device system, with
``MotionDevices/<robot>`` (each arm: its mode, pose, joints, arm configuration) and
``Controllers/<robot>`` (each SmartController: its link's state and why it is down, its
latched error), and cellsync's own ``Run`` (the run in progress: id, mode, segment of
total, start skew, strain, pauses) and ``Journal`` (the last runs, one line each).

Values are refreshed every UPDATE_S from the daemon's status (the same the CLI shows:
one STATE request per controller), and at once on every published event.
"""

from __future__ import annotations

import asyncio
import contextlib
import contextvars
import hmac
import ipaddress
import os
from collections.abc import Awaitable, Callable
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import structlog
from asyncua import ua
from asyncua.common.node import Node
from asyncua.crypto import cert_gen
from asyncua.crypto.permission_rules import USER_TYPES, SimpleRoleRuleset, User, UserRole
from asyncua.server.server import Server
from asyncua.server.user_managers import UserManager
from asyncua.ua.object_ids import ObjectIds
from asyncua.ua.status_codes import StatusCodes
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import ExtendedKeyUsageOID

log = structlog.get_logger("cellsync.opcua")

# The values' refresh period: a SCADA polls at about a second; faster costs the links a
# STATE request per controller each time.
UPDATE_S = 1.0
NAMESPACE = "urn:cellsync"
LAST_RUNS = 10  # runs the Journal node lists
STOP_S = 2.0  # the server's stop waits at most this long for its clients' connections
CERT_DAYS = 365  # the server certificate's validity (asyncua's own helper's choice)
CERT_RENEW_DAYS = 30  # renewed at a start this close to its end: never expires mid-shift

Status = Callable[[], Awaitable[dict[str, Any]]]
LastRuns = Callable[[], list[str]]
StopAll = Callable[[str], Awaitable[str]]  # the operator's name -> what stopped, one line

_CALL = ua.NodeId(ua.Int32(ObjectIds.CallRequest_Encoding_DefaultBinary))
_WRITE = ua.NodeId(ua.Int32(ObjectIds.WriteRequest_Encoding_DefaultBinary))
# What every session may do: the read side of a session (browse, read, subscribe). Writes
# are never allowed (no node is writable anyway); calls only to a logged-in operator.
_READ_SIDE = frozenset(ua.NodeId(ua.Int32(t)) for t in USER_TYPES) - {_CALL, _WRITE}
# The operator whose session's call is being served: set by the permission check and read
# by the method in the same task (asyncua runs a connection's request in one task, the
# check and then the call, so the value cannot belong to another connection).
_CALLER: contextvars.ContextVar[str] = contextvars.ContextVar("opcua_caller", default="")


def _host_name(host: str) -> x509.GeneralName:
    """The listen address as the certificate's subject alternative name."""
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


class Operators(UserManager):
    """Sessions: anonymous ones read; a user name with the daemon's token as password is an
    operator (may call Stop); a wrong password is refused."""

    def __init__(self, token: str) -> None:
        self.token = token

    def get_user(
        self,
        iserver: Any,
        username: str | None = None,
        password: str | None = None,
        certificate: Any = None,
    ) -> User | None:
        if username is None:  # an anonymous token (the only other kind offered)
            return User(role=UserRole.Anonymous)
        good = bool(self.token) and hmac.compare_digest(
            (password or "").encode(), self.token.encode()
        )
        if username and good:
            return User(role=UserRole.User, name=username)
        log.warning("OPC UA login refused", user=username or "")
        return None


class Permissions(SimpleRoleRuleset):
    """The read side to every session; Call to an operator only; Write to nobody. (A
    SimpleRoleRuleset because asyncua's server is typed for one; its table is unused.)"""

    def __init__(self) -> None:
        super().__init__()  # type: ignore[no-untyped-call]

    def check_validity(self, user: User | None, action_type: ua.NodeId, body: Any) -> bool:
        operator: str | None = None  # the user's name, if the user is an operator
        if user is not None and user.role is UserRole.User:
            operator = user.name or ""
        calling = operator is not None and action_type == _CALL
        # Every request sets who may call now, so a value never outlives its request
        # (a session re-activated as anonymous on the same connection calls nothing).
        _CALLER.set(operator if calling and operator is not None else "")
        return action_type in _READ_SIDE or calling


class OpcUaServer:
    def __init__(
        self,
        cell: str,
        robots: list[str],
        status: Status,
        last_runs: LastRuns,
        stop: StopAll | None = None,
        token: str = "",
        cert_dir: Path | None = None,
    ) -> None:
        """``stop`` (with the ``token`` operators log in with, and ``cert_dir`` where the
        server's certificate is kept): offer the Stop method; None: read-only."""
        if stop is not None and not (token and cert_dir is not None):
            raise ValueError("an OPC UA Stop needs the operators' token and a certificate dir")
        self.cell, self.robots = cell, robots
        self.status, self.last_runs = status, last_runs
        self.stop_all, self.token, self.cert_dir = stop, token, cert_dir
        self.server = Server(user_manager=Operators(token))
        self._vars: dict[str, Node] = {}
        self._task: asyncio.Task[None] | None = None
        self._changed = asyncio.Event()
        self._last_event: dict[str, Any] = {}
        self.port: int | None = None

    async def start(self, host: str, port: int) -> None:
        await self.server.init()
        self.server.set_server_name(f"cellsync {self.cell}")
        self.server.set_endpoint(f"opc.tcp://{host}:{port}/cellsync/")
        await self.server.set_application_uri(f"{NAMESPACE}:{self.cell}")
        policies = [ua.SecurityPolicyType.NoSecurity]
        tokens: list[type] = [ua.AnonymousIdentityToken]
        if self.stop_all is not None:
            await self._certificate(host)
            policies.append(ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt)
            tokens.append(ua.UserNameIdentityToken)
        self.server.set_security_policy(policies, permission_ruleset=Permissions())
        self.server.set_identity_tokens(tokens)
        idx = await self.server.register_namespace(NAMESPACE)
        objects = self.server.nodes.objects
        device_set = await objects.add_object(idx, "DeviceSet")
        system = await device_set.add_object(idx, self.cell)
        devices = await system.add_object(idx, "MotionDevices")
        controllers = await system.add_object(idx, "Controllers")
        await self._var(system, idx, "Ready", False)
        if self.stop_all is not None:
            await system.add_method(idx, "Stop", self._stop_called, [], [ua.VariantType.String])
        for robot in self.robots:
            arm = await devices.add_object(idx, robot)
            await self._var(arm, idx, "Mode", "", f"{robot}.mode")
            await self._var(arm, idx, "ArmConfiguration", "", f"{robot}.arm")
            await self._var(arm, idx, "Pose", [0.0] * 4, f"{robot}.pose")  # x y z yaw
            await self._var(arm, idx, "Joints", [0.0] * 4, f"{robot}.joints")
            ctl = await controllers.add_object(idx, robot)
            await self._var(ctl, idx, "LinkState", "", f"{robot}.link")
            await self._var(ctl, idx, "LinkError", "", f"{robot}.link_error")
            await self._var(ctl, idx, "Error", 0, f"{robot}.error")
        run = await system.add_object(idx, "Run")
        for name, value in (
            ("InProgress", False),
            ("Id", 0),
            ("Mode", ""),
            ("Segment", 0),
            ("Of", 0),
            ("SkewMs", 0.0),
            ("StrainMm", 0.0),
            ("Pauses", 0),
        ):
            await self._var(run, idx, name, value, f"run.{name}")
        journal = await system.add_object(idx, "Journal")
        await self._var(journal, idx, "LastRuns", [""], "journal.last")
        await self.server.start()
        self.port = port
        await self.refresh()
        self._task = asyncio.create_task(self._refresher(), name="opcua")

    async def _certificate(self, host: str) -> None:
        """The server's own key and self-signed certificate, made once and kept (renewed
        when it is past or near its end), for the encrypted endpoint and the password's
        encryption. Files are read and written here, not through asyncua's helpers: those
        go through anyio's worker threads, which the daemon's tests' virtual clock cannot
        see (it would jump while they work)."""
        assert self.cert_dir is not None
        self.cert_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
        key_file, cert_file = self.cert_dir / "opcua-key.pem", self.cert_dir / "opcua-cert.der"
        uri = f"{NAMESPACE}:{self.cell}"
        if key_file.is_file():
            key = serialization.load_pem_private_key(key_file.read_bytes(), password=None)
        else:
            key = cert_gen.generate_private_key()
            fd = os.open(key_file, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            with os.fdopen(fd, "wb") as f:  # the daemon's own: the password's decryption key
                f.write(cert_gen.dump_private_key_as_pem(key))
        cert = None
        if cert_file.is_file():
            cert = x509.load_der_x509_certificate(cert_file.read_bytes())
            renew_after = datetime.now(UTC) + timedelta(days=CERT_RENEW_DAYS)
            if cert.not_valid_after_utc < renew_after or cert.public_key() != key.public_key():
                cert = None
        if cert is None:
            cert = cert_gen.generate_self_signed_app_certificate(
                key,  # type: ignore[arg-type]
                uri,
                {"organizationName": "cellsync"},
                [x509.UniformResourceIdentifier(uri), _host_name(host)],
                extended=[ExtendedKeyUsageOID.SERVER_AUTH],
                days=CERT_DAYS,
            )
            cert_file.write_bytes(cert.public_bytes(serialization.Encoding.DER))
        self.server.iserver.certificate = cert
        self.server.iserver.private_key = key

    async def _stop_called(self, parent: ua.NodeId) -> list[ua.Variant]:
        """The Stop method: all motion, by the logged-in operator (the permission check
        let only an operator's call through)."""
        assert self.stop_all is not None
        user = _CALLER.get()
        _CALLER.set("")  # one call, one stop
        if not user:  # not through Permissions: refuse rather than stop anonymously
            return ua.StatusCode(ua.UInt32(StatusCodes.BadUserAccessDenied))  # type: ignore[return-value]
        log.warning("stop over OPC UA", user=user)
        return [ua.Variant(await self.stop_all(user), ua.VariantType.String)]

    async def _var(self, parent: Node, idx: int, name: str, value: Any, key: str = "") -> None:
        node = await parent.add_variable(idx, name, value)  # read-only: never set writable
        self._vars[key or name] = node

    def on_event(self, event: dict[str, Any]) -> None:
        """A published daemon event: the values are refreshed now, not at the next tick."""
        self._last_event = event
        self._changed.set()

    async def _refresher(self) -> None:
        while True:
            # asyncio.timeout, not wait_for: 3.11's wait_for can swallow the task's cancel
            # when its timeout fires in the same iteration, and this loop then never ends
            # (the daemon's stop hung on it).
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(UPDATE_S):  # the refresh period
                    await self._changed.wait()
            self._changed.clear()
            try:
                await self.refresh()
            except Exception as exc:  # noqa: BLE001 - a value not refreshed is logged, not fatal
                log.warning("OPC UA values not refreshed", error=str(exc))

    async def refresh(self) -> None:
        """Every value, from the daemon's status now."""
        st = await self.status()
        v = self._vars
        await v["Ready"].write_value(bool(st.get("ready")))
        for r in st.get("robots", []):
            name = r["name"]
            arm = r.get("arm") or ""
            await v[f"{name}.mode"].write_value(r.get("mode") or "")
            await v[f"{name}.arm"].write_value(arm)
            if r.get("pose") is not None:
                await v[f"{name}.pose"].write_value([float(x) for x in r["pose"]])
                await v[f"{name}.joints"].write_value([float(x) for x in r["joints"]])
            await v[f"{name}.link"].write_value(r["link"])
            await v[f"{name}.link_error"].write_value(r.get("link_error") or "")
            await v[f"{name}.error"].write_value(int(r.get("error") or 0))
        run = st.get("run")
        event = self._last_event
        await v["run.InProgress"].write_value(run is not None)
        if run is not None:
            await v["run.Id"].write_value(int(run["run"]))
            await v["run.Mode"].write_value(str(run["mode"]))
            await v["run.Segment"].write_value(int(run["segment"]))
            await v["run.Of"].write_value(int(run["of"]))
            if event.get("event") == "run.segment":
                for key, name, kind in (
                    ("skew_ms", "SkewMs", float),
                    ("strain_mm", "StrainMm", float),
                    ("pauses", "Pauses", int),
                ):
                    if event.get(key) is not None:
                        await v[f"run.{name}"].write_value(kind(event[key]))
        await v["journal.last"].write_value(self.last_runs() or [""])

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        try:  # a client that never closes its connection must not hold the daemon's stop
            await asyncio.wait_for(self.server.stop(), STOP_S)
        except TimeoutError:
            log.warning("OPC UA server stopped with clients still connected", within_s=STOP_S)
