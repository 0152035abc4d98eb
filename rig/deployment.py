"""Where a run's processes run: one host (loopback, the default) or the lab's machines (``--deployment FILE``).

In the lab the plant runs on the Scalexio, the ECU on the MicroAutobox and the world on the CARLA PC,
on one Ethernet. A deployment file says which host each process runs on, the host's address, and
how the supervisor starts a process there (``launch``: a command prefix, such as
``["ip", "netns", "exec", "ecu"]`` for a network namespace, or ``["ssh", "mabx-pc"]`` for a
machine that shares the checkout and the run folder's path):

    [hosts.rig]              # the supervisor's host: control plane (Zenoh router), recorder, CAN bus server
    address = "10.77.0.1"
    [hosts.scalexio]
    address = "10.77.0.2"
    launch = ["ip", "netns", "exec", "rig-plant"]

    [processes]              # process -> host; unnamed processes run on the supervisor's host
    supervisor = "rig"
    plant = "scalexio"

The run's UDP sockets bind on their process's host address and accept only their peer's; the
Zenoh router listens on the supervisor's address; the rig's CAN bus server (socketcand protocol)
listens there too and every process reaches it over IP, unless ``--can-interface`` names a real
medium. Addresses that are not loopback need ``--allow-network`` on the command line: a deployment
file alone never opens the rig to the network.
"""
from __future__ import annotations

import ipaddress
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from runtime.errors import RigError

PROCESS_NAMES = ("supervisor", "recorder", "plant", "ecu", "world", "gnss")
LOOPBACK = "127.0.0.1"


class DeploymentError(RigError):
    """A deployment file that cannot be used; the message names the file and the key."""


@dataclass(frozen=True)
class Host:
    name: str
    address: str
    launch: tuple[str, ...] = ()


@dataclass(frozen=True)
class Deployment:
    hosts: dict[str, Host] = field(default_factory=dict)
    placement: dict[str, str] = field(default_factory=dict)   # process -> host name
    source: str = "loopback (one host)"

    @property
    def supervisor(self) -> Host:
        return self.host_of("supervisor")

    def host_of(self, process: str) -> Host:
        name = self.placement.get(process) or self.placement.get("supervisor")
        return self.hosts[name] if name else Host("this machine", LOOPBACK)

    def address_of(self, process: str) -> str:
        return self.host_of(process).address

    def launch_of(self, process: str) -> tuple[str, ...]:
        return self.host_of(process).launch

    @property
    def leaves_loopback(self) -> bool:
        return any(not ipaddress.ip_address(h.address).is_loopback for h in self.hosts.values())

    def describe(self) -> str:
        if not self.hosts:
            return self.source
        return "; ".join(f"{p} on {self.host_of(p).name} ({self.address_of(p)})"
                         for p in PROCESS_NAMES if p in self.placement or p == "supervisor")


def _fail(path: Path, key: str, problem: str) -> DeploymentError:
    return DeploymentError(f"deployment {path}: {key}: {problem}")


def load_deployment(path: Path, allow_network: bool = False) -> Deployment:
    """The deployment a file describes (see the module docstring), checked key by key."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise DeploymentError(f"deployment {path}: cannot read it: {exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise DeploymentError(f"deployment {path}: not valid TOML: {exc}") from exc
    unknown = set(data) - {"hosts", "processes"}
    if unknown:
        raise _fail(path, ", ".join(sorted(unknown)), "unknown table(s); a deployment has [hosts.NAME] and [processes]")
    hosts: dict[str, Host] = {}
    for name, h in (data.get("hosts") or {}).items():
        if not isinstance(h, dict):
            raise _fail(path, f"hosts.{name}", "must be a table with address (and launch)")
        bad = set(h) - {"address", "launch"}
        if bad:
            raise _fail(path, f"hosts.{name}", f"unknown key(s) {sorted(bad)}")
        try:
            address = str(ipaddress.ip_address(h.get("address", "")))
        except ValueError:
            raise _fail(path, f"hosts.{name}.address", f"must be an IP address, got {h.get('address')!r}") from None
        launch = h.get("launch", [])
        if not isinstance(launch, list) or not all(isinstance(a, str) and a for a in launch):
            raise _fail(path, f"hosts.{name}.launch", "must be a list of strings (a command prefix)")
        hosts[name] = Host(name, address, tuple(launch))
    placement = data.get("processes") or {}
    for proc, host in placement.items():
        if proc not in PROCESS_NAMES:
            raise _fail(path, f"processes.{proc}", f"unknown process; known: {', '.join(PROCESS_NAMES)}")
        if host not in hosts:
            raise _fail(path, f"processes.{proc}", f"host {host!r} is not under [hosts]; known: {sorted(hosts)}")
    if hosts and "supervisor" not in placement:
        raise _fail(path, "processes.supervisor", "say which host the supervisor (this machine) is")
    if placement.get("supervisor") and hosts[placement["supervisor"]].launch:
        raise _fail(path, f"hosts.{placement['supervisor']}.launch", "the supervisor's host is this machine: no launch")
    dep = Deployment(hosts, dict(placement), str(path))
    if dep.leaves_loopback and not allow_network:
        outside = sorted({h.address for h in hosts.values() if not ipaddress.ip_address(h.address).is_loopback})
        raise DeploymentError(f"deployment {path} puts processes on {', '.join(outside)}, off loopback: add "
                              "--allow-network to let the rig's traffic onto the network")
    return dep
