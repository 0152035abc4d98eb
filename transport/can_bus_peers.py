"""Who is at the other end of a connection to the rig's loopback CAN bus (``transport.socketcand_server``).

The server knows a client only by its TCP address. On Linux the process behind it is found from
``/proc/net/tcp`` (the socket's inode) and ``/proc/*/fd`` (who holds that inode), also for a client
in another network namespace (through ``/proc/PID/net/tcp`` of a process there); SO_PEERCRED
works on Unix sockets only. A client is one of the run's own processes when its command line is
``python -m <module> --config <run_dir>/config.json`` and it descends from whoever started the
server (the supervisor): a copied command line alone does not make a process one of the rig's.
A process the supervisor forked (``runtime.fork_start``) has the supervisor's command line; it is
one of the run's own when the run's table of processes (``RUN/processes.json``, written by the
supervisor, :func:`forked_processes`) gives its PID, and it descends from the supervisor too.
Anyone else is a stranger, named by PID and command line, or by address when no process is found.
A look-up reads /proc for 10-30 ms, so the server runs it off its bus loop.
"""
from __future__ import annotations

import ipaddress
import json
import os
import struct
from typing import Any

from transport.can_bus_channel import PeerIdentity

# The rig's processes by module, as the supervisor starts them (``python -m <module> --config
# <run_dir>/config.json``, rig/process_table.py). transport/ may not import rig/, so the names are
# repeated here; tests/transport/test_can_bus_members.py checks that the two agree.
RIG_MODULE_NAMES = {
    "plant.main": "plant",
    "ecu.main": "ecu",
    "virtual_env.main": "world",
    "recorder.main": "recorder",
    "gnss_replayer.main": "gnss",
    "gnss_bridge.main": "gnss",
}



# ---------------------------------------------------------------------------- who is at the other end

def _proc_endpoint_forms(ip: str, port: int) -> dict[str, str]:
    """How ``/proc/net/tcp`` and ``/proc/net/tcp6`` write the endpoint ip:port: the address as
    32-bit words in host byte order, hex, then the port in hex. An IPv4 address has a form in both
    (mapped in tcp6); an IPv4-mapped IPv6 address too."""
    addr = ipaddress.ip_address(ip.split("%")[0])
    v4 = addr if addr.version == 4 else addr.ipv4_mapped
    v6 = addr if addr.version == 6 else ipaddress.IPv6Address(b"\0" * 10 + b"\xff\xff" + addr.packed)
    forms = {"tcp6": "".join(f"{w:08X}" for w in struct.unpack("=4I", v6.packed)) + f":{port:04X}"}
    if v4 is not None:
        forms["tcp"] = f"{struct.unpack('=I', v4.packed)[0]:08X}:{port:04X}"
    return forms


def _socket_in_tables(net_dir: str, local: dict[str, str], remote: dict[str, str]) -> tuple[int, int] | None:
    """(inode, uid) of the TCP socket from ``local`` to ``remote`` in the tables of ``net_dir``
    (``/proc/self/net`` or ``/proc/PID/net``, which is that process's network namespace)."""
    for table in ("tcp", "tcp6"):
        if table not in local or table not in remote:
            continue
        try:
            with open(f"{net_dir}/{table}", encoding="ascii") as handle:
                text = handle.read()
        except OSError:
            continue
        needle = f" {local[table]} {remote[table]} "
        at = text.find(needle)
        while at >= 0:
            end = text.find("\n", at)
            fields = text[at:end if end >= 0 else len(text)].split()
            # local rem st tx:rx tr:tm retrnsmt uid timeout inode ...
            try:
                uid, inode = int(fields[6]), int(fields[8])
            except (IndexError, ValueError):
                uid, inode = -1, 0
            if inode:  # 0: a socket no process holds any more (TIME_WAIT, FIN_WAIT2)
                return inode, uid
            at = text.find(needle, at + 1)
    return None


def _pids() -> list[int]:
    """Every process, newest first (a client that just connected is most likely a recent one)."""
    try:
        return sorted((int(n) for n in os.listdir("/proc") if n.isdigit()), reverse=True)
    except OSError:
        return []


def find_socket_owner(local: tuple[str, int], remote: tuple[str, int]) -> tuple[int | None, int | None, str]:
    """``(pid, uid, how)`` of the local process that holds the TCP socket whose own end is ``local``
    and whose other end is ``remote`` (for a client of this server: local = the peer address the
    server sees, remote = the server's end of the connection).

    Linux only, from /proc: the socket's inode and owner uid from ``/proc/net/tcp{,6}`` (also in the
    other network namespaces, through ``/proc/PID/net`` of one of their processes), then the
    process with a ``/proc/PID/fd`` link to ``socket:[inode]`` (those of the socket's uid first).
    ``pid`` is None when it cannot be found; ``how`` then says why. SO_PEERCRED would be simpler
    but works on Unix sockets only, not TCP. Costs a few tens of ms on a machine with ~100
    processes: call it off the bus loop.
    """
    if not os.path.isdir("/proc/self/net"):
        return None, None, "no /proc on this system: the process cannot be looked up"
    try:
        local_forms, remote_forms = _proc_endpoint_forms(*local), _proc_endpoint_forms(*remote)
    except ValueError as exc:
        return None, None, f"cannot look up {local}: {exc}"
    hit = _socket_in_tables("/proc/self/net", local_forms, remote_forms)
    candidates: list[int] | None = None
    where = ""
    if hit is None:
        # a process in another network namespace (a deployment's host in a netns)
        try:
            own_ns = os.readlink("/proc/self/ns/net")
        except OSError:
            own_ns = ""
        namespaces: dict[str, list[int]] = {}
        for pid in _pids():
            try:
                ns = os.readlink(f"/proc/{pid}/ns/net")
            except OSError:
                continue
            if ns != own_ns:
                namespaces.setdefault(ns, []).append(pid)
        for ns, pids in namespaces.items():
            hit = _socket_in_tables(f"/proc/{pids[0]}/net", local_forms, remote_forms)
            if hit is not None:
                candidates, where = pids, f" in network namespace {ns}"
                break
    if hit is None:
        return None, None, ("its socket is in no TCP table this server can read (closed already, "
                            "or a process on another machine)")
    inode, uid = hit
    target = f"socket:[{inode}]"
    pids = candidates if candidates is not None else _pids()
    same_uid, other_uid = [], []
    for pid in pids:
        try:
            (same_uid if os.stat(f"/proc/{pid}").st_uid == uid else other_uid).append(pid)
        except OSError:
            continue
    for pid in same_uid + other_uid:
        if _holds(pid, target):
            # a process that forks (a subprocess it starts, between fork and exec) shares the
            # socket with its child, which _pids() lists first: the owner is the eldest holder
            # (an ECU running `gcc --version` was once named a stranger for its child)
            for _ in range(_MAX_ANCESTRY):
                parent = _parent_of(pid)
                if parent is None or parent <= 1 or not _holds(parent, target):
                    break
                pid = parent
            return pid, uid, f"/proc/net/tcp and /proc/{pid}/fd (socket inode {inode}){where}"
    return None, uid, (f"socket inode {inode} (uid {uid}){where} is held by no process this server may "
                       "look into")


def _holds(pid: int, target: str) -> bool:
    """Whether process ``pid`` has a file descriptor on ``target`` (``socket:[INODE]``)."""
    try:
        entries = os.scandir(f"/proc/{pid}/fd")
    except OSError:
        return False
    with entries:
        for entry in entries:
            try:
                if os.readlink(entry.path) == target:
                    return True
            except OSError:
                continue
    return False


def _argv_module(argv: list[str]) -> str | None:
    """The module of ``python -m MODULE`` (also ``-mMODULE``), else a rig module named anywhere."""
    for i, arg in enumerate(argv):
        if arg == "-m" and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith("-m") and not arg.startswith("--") and len(arg) > 2:
            return arg[2:]
    for arg in argv:
        if arg in RIG_MODULE_NAMES:
            return arg
    return None


def _argv_config(argv: list[str]) -> str | None:
    for i, arg in enumerate(argv):
        if arg == "--config" and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith("--config="):
            return arg[len("--config="):]
    return None


def _short(text: str, limit: int) -> str:
    return text if len(text) <= limit else text[:limit - 3] + "..."


# Commands that only start another one (a deployment's ``launch`` prefix, sudo, ...): the process
# that started the rig is the first ancestor of the server that is not one of these.
_LAUNCHERS = frozenset({"sudo", "doas", "ip", "nsenter", "unshare", "env", "nice", "ionice",
                        "taskset", "chrt", "setsid", "timeout", "stdbuf", "firejail"})
_MAX_ANCESTRY = 16


def _parent_of(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/stat", encoding="utf-8", errors="replace") as handle:
            return int(handle.read().rsplit(")", 1)[1].split()[1])
    except (OSError, IndexError, ValueError):
        return None


def _argv0_name(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as handle:
            return os.path.basename(handle.read().split(b"\0", 1)[0].decode("utf-8", "replace"))
    except OSError:
        return ""


def rig_starter_pid(pid: int | None = None) -> int | None:
    """The process that started the server ``pid`` (default: this one), passing over launchers
    such as ``sudo`` or ``ip netns exec``: the supervisor, when the rig runs it. None without /proc."""
    if not os.path.isdir("/proc/self"):
        return None
    parent = _parent_of(os.getpid() if pid is None else pid)
    for _ in range(_MAX_ANCESTRY):
        if parent is None or parent <= 1 or _argv0_name(parent) not in _LAUNCHERS:
            break
        parent = _parent_of(parent)
    return parent


def _descends_from(pid: int, ancestor: int) -> bool:
    for _ in range(_MAX_ANCESTRY):
        if pid == ancestor:
            return True
        parent = _parent_of(pid)
        if parent is None or parent == pid or parent < 1:
            return False
        pid = parent
    return False


def forked_processes(run_dir: str | None) -> dict[int, tuple[str, str]]:
    """PID -> (the rig's name, module) of the processes the supervisor forked, from the run's table
    (``RUN/processes.json``); empty without one or for a table that cannot be read."""
    if run_dir is None:
        return {}
    try:
        with open(os.path.join(run_dir, "processes.json"), encoding="utf-8") as handle:
            table = json.load(handle)
        return {int(e["pid"]): (str(n), str(e.get("module", ""))) for n, e in table["processes"].items()
                if e.get("start") == "fork"}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return {}


def identify_peer(peer: tuple[str, int], server_end: tuple[str, int],
                  run_config: str | None, starter_pid: int | None = None,
                  forked: dict[int, tuple[str, str]] | None = None) -> PeerIdentity:
    """Who is the client connected from ``peer`` to the server's ``server_end``: its process (pid,
    parent, uid, command line) and whether it is one of the rig's own, i.e. its command line has
    ``--config`` pointing (relative to its working directory) at ``run_config``, the real path of
    this run's config.json (None: nobody can be recognised), or ``forked`` (:func:`forked_processes`)
    names its PID, and, given ``starter_pid`` (the process that started the server: the
    supervisor), it descends from that process, so that a command line copied from ``ps`` by an
    outsider does not pass. Never raises for a process that went away or may not be looked into:
    ``how`` says what was found."""
    pid, uid, how = find_socket_owner(peer, server_end)
    ident = PeerIdentity(how=how, pid=pid, uid=uid)
    if pid is not None:
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as handle:
                raw = handle.read()
            ident.cmdline = [a.decode("utf-8", "replace") for a in raw.split(b"\0")]
            while ident.cmdline and not ident.cmdline[-1]:
                ident.cmdline.pop()
        except OSError as exc:
            ident.how += f"; command line unreadable: {exc.strerror}"
        ident.ppid = _parent_of(pid)
        if ident.cmdline:
            ident.module = _argv_module(ident.cmdline)
            config = _argv_config(ident.cmdline)
            if config is not None:
                if not os.path.isabs(config):
                    try:
                        config = os.path.join(os.readlink(f"/proc/{pid}/cwd"), config)
                    except OSError:
                        pass
                ident.config = os.path.realpath(config) if os.path.isabs(config) else config
                ident.own = run_config is not None and ident.config == run_config
        if not ident.own and forked and pid in forked and run_config is not None:
            ident.module = forked[pid][1] or ident.module
            ident.config, ident.own = run_config, True
            ident.how += "; forked by the supervisor (RUN/processes.json)"
    address = f"{peer[0]}:{peer[1]}"
    claims = ""
    if ident.own and pid is not None and starter_pid is not None and not _descends_from(pid, starter_pid):
        ident.own = False
        claims = f" claims {RIG_MODULE_NAMES.get(ident.module or '', ident.module)} but"
        ident.how += (f"; its --config is this run's, but it was not started by the rig (pid "
                      f"{starter_pid} is not among its ancestors)")
    if ident.own:
        module = ident.module or ""
        ident.name = RIG_MODULE_NAMES.get(module) or (forked or {}).get(pid, ("",))[0] or module or f"pid {pid}"
    elif pid is not None:
        ident.name = _short(f"stranger pid {pid}{claims} ({' '.join(ident.cmdline or ['?'])})", 120)
    else:
        ident.name = f"stranger at {address}" + (f" (uid {uid})" if uid is not None else "")
    return ident


def _id_text(key: int) -> str:
    """The CAN id of an arbitration key (:func:`transport.can_bus_timing.arbitration_key`) as the
    protocol writes it: 3 hex digits standard, 8 extended."""
    if key & (1 << 18):
        return f"{((key >> 19) << 18) | (key & 0x3FFFF):08X}"
    return f"{key >> 19:03X}"


def write_report(path: str, report: dict[str, Any]) -> None:
    """Write ``report`` as JSON to ``path`` atomically (a temporary file beside it, then renamed).
    Compact, so that json's C encoder does it (``indent`` or ``json.dump`` would take the pure-Python
    one, holding the GIL the bus loop needs ten times longer); ``jq . FILE`` to read it."""
    text = json.dumps(report, separators=(",", ":"))
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as handle:
        handle.write(text)
        handle.write("\n")
    os.replace(tmp, path)
