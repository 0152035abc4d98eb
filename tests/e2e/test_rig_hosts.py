"""Processes on separate hosts, as in the lab (issue 13): the plant, the ECU and the world each in
its own network namespace, on one bridge, over real IP; the supervisor, the recorder and the CAN
bus server (socketcand over IP) in a fourth. The run gets the same verdict and the same counts as
on one host. The namespaces, veth pairs and the bridge (in a namespace of its own, so the machine's
own network is never touched) are made and removed here."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from rig.deployment import DeploymentError, load_deployment

pytestmark = pytest.mark.e2e

IP = shutil.which("ip")
HOSTS = {"sup": ("rig", "supervisor"), "plant": ("scalexio", "plant"), "ecu": ("mabx", "ecu"),
         "world": ("carla", "world")}


def _ip(*args: str) -> None:
    subprocess.run([IP, *args], check=True, capture_output=True, text=True)


def _netns_works() -> str | None:
    if IP is None:
        return "no `ip` command (iproute2)"
    if os.geteuid() != 0:
        return "network namespaces need root"
    probe = f"rigprobe{os.getpid() % 100000}"
    try:
        _ip("netns", "add", probe)
        _ip("netns", "del", probe)
    except subprocess.CalledProcessError as exc:
        return f"`ip netns add` failed here: {exc.stderr.strip()}"
    return None


@pytest.fixture
def lab_network(tmp_path):
    """Four namespaces on a bridge (10.X.Y.1-4/24); yields (prefix, {name: address}, deployment file)."""
    why = _netns_works()
    if why:
        pytest.skip(why)
    prefix = f"r{os.getpid() % 10000}"
    net = f"10.{200 + os.getpid() % 50}.{os.getpid() % 250}"
    made: list[str] = []
    try:
        _ip("netns", "add", f"{prefix}br")
        made.append(f"{prefix}br")
        br = ["netns", "exec", f"{prefix}br", IP]
        _ip(*br, "link", "add", "br0", "type", "bridge")
        _ip(*br, "link", "set", "br0", "up")
        addresses = {}
        for i, name in enumerate(HOSTS, start=1):
            ns = f"{prefix}{name}"
            _ip("netns", "add", ns)
            made.append(ns)
            _ip(*br, "link", "add", f"v{name}", "type", "veth", "peer", "name", "eth0", "netns", ns)
            _ip(*br, "link", "set", f"v{name}", "master", "br0", "up")
            inside = ["netns", "exec", ns, IP]
            _ip(*inside, "addr", "add", f"{net}.{i}/24", "dev", "eth0")
            _ip(*inside, "link", "set", "eth0", "up")
            _ip(*inside, "link", "set", "lo", "up")
            addresses[name] = f"{net}.{i}"
        lines = []
        for name, (host, _proc) in HOSTS.items():
            lines += [f"[hosts.{host}]", f'address = "{addresses[name]}"']
            if name != "sup":
                lines.append(f'launch = ["ip", "netns", "exec", "{prefix}{name}"]')
        lines += ["[processes]"] + [f'{proc} = "{host}"' for host, proc in HOSTS.values()]
        dep = tmp_path / "lab.toml"
        dep.write_text("\n".join(lines) + "\n")
        yield prefix, addresses, dep
    finally:
        for ns in reversed(made):
            subprocess.run([IP, "netns", "del", ns], capture_output=True)


def _pids_in(ns: str) -> list[str]:
    out = subprocess.run([IP, "netns", "pids", ns], capture_output=True, text=True).stdout.split()
    cmds = []
    for pid in out:
        try:
            cmds.append(Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode())
        except OSError:
            pass
    return cmds


STRANGER = """
import json, sys, zenoh
from runtime.control_plane import zenoh_config
ep = json.load(open(sys.argv[1]))["zenoh_endpoint"]
auth = sys.argv[2] if len(sys.argv) > 2 else None
try:
    s = zenoh.open(zenoh_config("client", connect=[ep], allow_network=True, auth_file=auth))
except zenoh.ZError:
    print("REFUSED")
else:
    s.put("rig/not-this-run/probe", b"{}")
    print("OPEN")
    s.close()
"""


def _stranger(ns: str, config: Path, auth: Path | None = None) -> str:
    """A Zenoh client on another host of the lab network: what the run's router lets it do."""
    import sys
    args = [IP, "netns", "exec", ns, sys.executable, "-c", STRANGER, str(config), *([str(auth)] if auth else [])]
    return subprocess.run(args, capture_output=True, text=True, timeout=60,
                          env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}).stdout.strip()


def _link_counts(summary: dict) -> dict:
    return {(kind, msg): (c.get("sent"), c.get("received"), c.get("dropped"))
            for kind, msgs in summary["links"].items() for msg, c in msgs.items()}


def test_fars145_across_four_network_namespaces_matches_one_host(lab_network, fars145_safe, rig, tmp_path):
    prefix, addresses, dep = lab_network
    out = tmp_path / "run"
    p = subprocess.Popen([IP, "netns", "exec", f"{prefix}sup", *rig.command(), "up", "--scenario", "fars145",
                          "--deployment", str(dep), "--allow-network", "--out", str(out), "--quiet"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL)
    seen: dict[str, str] = {}
    strangers: dict[str, str] = {}
    while p.poll() is None:   # each process really runs in its host's namespace
        for name, module in (("plant", "plant.main"), ("ecu", "ecu.main"), ("world", "virtual_env.main")):
            if name not in seen and any(module in c for c in _pids_in(f"{prefix}{name}")):
                seen[name] = f"{prefix}{name}"
        if len(seen) == 3 and not strangers and (out / "zenoh.credentials").exists():
            # the control plane off loopback: a session without the run's credentials is shut out
            wrong = tmp_path / "wrong.credentials"
            wrong.write_text("rig:not-the-password\n")
            strangers = {"none": _stranger(f"{prefix}world", out / "config.json"),
                         "wrong": _stranger(f"{prefix}world", out / "config.json", wrong),
                         # the control: with the run's own credentials the same client gets in
                         "right": _stranger(f"{prefix}world", out / "config.json", out / "zenoh.credentials")}
        time.sleep(0.1)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 0, stderr[-3000:] + stdout[-3000:]
    assert set(seen) == {"plant", "ecu", "world"}, seen
    assert strangers == {"none": "REFUSED", "wrong": "REFUSED", "right": "OPEN"}, strangers
    assert not (out / "zenoh.credentials").exists()   # good for that run only
    s = json.loads((out / "summary.json").read_text())
    one = fars145_safe.summary
    assert (s["verdict"], s["min_distance_m"]) == (one["verdict"], one["min_distance_m"])
    assert _link_counts(s) == _link_counts(one)
    assert s["foreign"] == one["foreign"]
    hosts = s["deployment"]["hosts"]
    assert {p: h["address"] for p, h in hosts.items() if p in ("plant", "ecu", "world", "supervisor")} == {
        "supervisor": addresses["sup"], "plant": addresses["plant"], "ecu": addresses["ecu"],
        "world": addresses["world"]}
    assert s["can_bus"].endswith(f"(socketcand protocol on {addresses['sup']}:{s['can_bus'].rsplit(':', 1)[1]}")
    total = s["links"]["can"]
    print(f"\n[hosts] fars145 across namespaces: {s['verdict']}, {s['min_distance_m']:.2f} m, "
          f"{sum(c['sent'] for c in total.values())} CAN frames; one host: {one['verdict']}, "
          f"{one['min_distance_m']:.2f} m; real-time factor {s['realtime_factor']} (one host {one['realtime_factor']})")


def test_a_deployment_off_loopback_needs_allow_network(tmp_path, rig):
    dep = tmp_path / "lab.toml"
    dep.write_text('[hosts.rig]\naddress = "10.1.2.3"\n[processes]\nsupervisor = "rig"\n')
    run = rig.up(tmp_path / "run", "--scenario", "fars145", "--deployment", str(dep), "--quiet", timeout_s=60)
    assert run.returncode == 2
    assert "off loopback: add --allow-network" in run.stderr, run.stderr
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("text, message", [
    ('[hosts.a]\naddress = "not-an-ip"\n', "hosts.a.address: must be an IP address"),
    ('[hosts.a]\naddress = "127.0.0.1"\n[processes]\necu = "b"\nsupervisor = "a"\n',
     "processes.ecu: host 'b' is not under [hosts]"),
    ('[hosts.a]\naddress = "127.0.0.1"\n[processes]\nplanet = "a"\n', "processes.planet: unknown process"),
    ('[hosts.a]\naddress = "127.0.0.1"\n[processes]\necu = "a"\n', "processes.supervisor: say which host"),
    ('[hosts.a]\naddress = "127.0.0.1"\nlaunch = "ssh a"\n', "hosts.a.launch: must be a list"),
    ('[hosts.a]\naddress = "127.0.0.1"\nport = 1\n', "hosts.a: unknown key(s) ['port']"),
    ('[host]\n', "host: unknown table(s)"),
    ("[hosts\n", "not valid TOML"),
])
def test_a_broken_deployment_file_names_its_key(tmp_path, text, message):
    path = tmp_path / "d.toml"
    path.write_text(text)
    with pytest.raises(DeploymentError) as err:
        load_deployment(path)
    assert message in str(err.value), str(err.value)
