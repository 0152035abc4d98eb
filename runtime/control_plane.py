"""The control plane over Zenoh: lifecycle, lockstep ticks and acknowledgements, health, records.

Zenoh's defaults are unsafe on a shared machine, so every session here has multicast and gossip
scouting off and explicit ``tcp/127.0.0.1:PORT`` endpoints. The supervisor's session is the
router; every process connects to it as a client. Messages that must not be lost (ticks, acks,
records) use blocking congestion control. Payloads are JSON (control) or the record batch
framing below; nothing from the wire is unpickled or evaluated.

Key space (one run id per rig, so two rigs on one machine cannot cross-talk)::

    rig/<run>/cmd              supervisor -> all   {"op": "start"|"stop", ...}
    rig/<run>/tick             supervisor -> all   {"k": int, "t_ns": int, "expect": {proc: {msg: count}}}
    rig/<run>/ack/<proc>       proc -> supervisor  {"k": int, "sent": {msg: count}, ...}
    rig/<run>/health/<proc>    proc -> supervisor  {"state": "ready"|"running"|"stopped"|"error", ...}
    rig/<run>/report/<proc>    proc -> supervisor  the process's final counts and findings
    rig/<run>/rec/<proc>       proc -> recorder    batches of records (see encode_records)
"""
from __future__ import annotations

import json
import os
import queue
import secrets
import struct
from pathlib import Path
from typing import Any, Iterator

import zenoh

from runtime.errors import RigInitializationError

_REC = struct.Struct("<HIq")  # topic length, data length, log time ns


# json.dumps(obj, separators=...) builds an encoder at every call; the same bytes from one encoder
_COMPACT_JSON = json.JSONEncoder(separators=(",", ":"))


def encode_json(obj: Any) -> bytes:
    """``obj`` as compact UTF-8 JSON: the payload of commands, health, acknowledgements, ticks and
    records alike."""
    return _COMPACT_JSON.encode(obj).encode()


def zenoh_config(mode: str, *, listen: list[str] | None = None, connect: list[str] | None = None,
                 allow_network: bool = False, auth_file: str | None = None) -> zenoh.Config:
    """``allow_network``: a deployment across hosts (``--allow-network``) puts the router on the
    supervisor's host address; otherwise only loopback endpoints are accepted. ``auth_file``: the
    run's credentials (``user:password``, see :func:`write_credentials`): the router admits only
    sessions that prove them (Zenoh's user-password authentication, a challenge, no password on
    the wire), and a client presents them."""
    for ep in (listen or []) + (connect or []):
        if not allow_network and not (ep.startswith("tcp/127.") or ep.startswith("tcp/[::1]")):
            raise ValueError(f"Zenoh endpoint {ep!r} is not on loopback; the rig keeps its control plane on this "
                             "machine unless a deployment across hosts is allowed (--allow-network)")
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    # open() would wait this long (500 ms by default, a quarter of the rig's start-up) for peers
    # found by scouting, which is off
    c.insert_json5("scouting/delay", "0")
    # Zenoh's shared-memory transport (on by default) maps a 16 MB pool the first time a process
    # puts more than 3 KB, which is a record batch: 8-9 ms of CPU inside that put, about 0.2 s
    # into a run, a missed real-time deadline in every process, and 28-76 MB more resident memory
    # each (fars145: 563 MB for the six processes with it, 343 MB without).
    # The rig's largest messages are a few tens of KB, which loopback TCP carries in microseconds.
    c.insert_json5("transport/shared_memory/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps(listen or []))
    c.insert_json5("connect/endpoints", json.dumps(connect or []))
    if auth_file:
        user, _, password = Path(auth_file).read_text().strip().partition(":")
        auth = {"user": user, "password": password}
        if mode == "router":
            auth["dictionary_file"] = str(auth_file)
        c.insert_json5("transport/auth/usrpwd", json.dumps(auth))
    return c


def write_credentials(path: Path) -> Path:
    """A new random ``user:password`` for one run, readable by this user only."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(f"rig:{secrets.token_urlsafe(24)}\n")
    return path


def open_session(mode: str, endpoint: str, allow_network: bool = False, auth_file: str | None = None) -> zenoh.Session:
    """The supervisor's router (``mode='router'``, listening) or a process's client session."""
    try:
        if mode == "router":
            return zenoh.open(zenoh_config("router", listen=[endpoint], allow_network=allow_network,
                                           auth_file=auth_file))
        return zenoh.open(zenoh_config("client", connect=[endpoint], allow_network=allow_network,
                                       auth_file=auth_file))
    except zenoh.ZError as exc:
        raise RigInitializationError(f"cannot open the Zenoh {mode} session on {endpoint}: {exc} "
                                     + ("(wrong or missing credentials?)" if auth_file else "(is the port in use?)")) from exc


class ControlPlane:
    """One process's view of the control plane: JSON messages on the run's keys."""

    def __init__(self, session: zenoh.Session, run_id: str) -> None:
        self.session = session
        self.prefix = f"rig/{run_id}"
        self._pubs: dict[str, Any] = {}
        self._subs: list = []

    def key(self, *parts: str) -> str:
        return "/".join((self.prefix, *parts))

    def publisher(self, *parts: str):
        k = self.key(*parts)
        pub = self._pubs.get(k)
        if pub is None:
            pub = self.session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK,
                                                 express=True)
            self._pubs[k] = pub
        return pub

    def put_json(self, obj: Any, *parts: str) -> None:
        self.publisher(*parts).put(encode_json(obj))

    def put_bytes(self, payload: bytes, *parts: str) -> None:
        self.publisher(*parts).put(payload)

    def subscribe(self, *parts: str, capacity: int = 100_000):
        """A FIFO subscriber: ``sub.recv()`` blocks, ``sub.try_recv()`` does not."""
        return self.session.declare_subscriber(self.key(*parts), zenoh.handlers.FifoChannel(capacity))

    def subscribe_queue(self, *parts: str) -> "queue.SimpleQueue[tuple[str, bytes]]":
        """Samples as (key, payload bytes) in a queue, so that a loop can wait with a timeout."""
        q: queue.SimpleQueue = queue.SimpleQueue()
        sub = self.session.declare_subscriber(
            self.key(*parts), lambda s: q.put((str(s.key_expr), s.payload.to_bytes())))
        self._subs.append(sub)
        return q

    def close(self) -> None:
        for sub in self._subs:
            try:
                sub.undeclare()
            except zenoh.ZError:
                pass
        self._subs.clear()
        for pub in self._pubs.values():
            try:
                pub.undeclare()
            except zenoh.ZError:
                pass
        self._pubs.clear()
        self.session.close()


def key_source(key: str) -> str:
    """Last key segment: the process a health, ack, report or record sample came from."""
    return key.rsplit("/", 1)[-1]


# In lockstep, each tick's records in a batch are led by a record of this (empty) topic whose time
# field is the tick k they were made in (a batch holds one or more ticks): the recorder merges the
# processes' records tick by tick (recorder.main).
TICK_TOPIC = ""


def encode_records(records: list[tuple[str, int, bytes]], tick: int | None = None) -> bytes:
    """Frame (topic, log_time_ns, json_bytes) records into one batch (lockstep: led by ``tick``)."""
    out = bytearray()
    if tick is not None:
        out += _REC.pack(0, 0, tick)
    for topic, t_ns, data in records:
        tb = topic.encode()
        out += _REC.pack(len(tb), len(data), t_ns)
        out += tb
        out += data
    return bytes(out)


def split_ticks(records: list[tuple[str, int, bytes]]) -> list[tuple[int | None, list[tuple[str, int, bytes]]]]:
    """A decoded batch as (tick, its records) in order; records before any tick marker (real time)
    have tick None."""
    out: list[tuple[int | None, list]] = []
    for rec in records:
        if rec[0] == TICK_TOPIC:
            out.append((rec[1], []))
        else:
            if not out:
                out.append((None, []))
            out[-1][1].append(rec)
    return out


def decode_records(batch: bytes) -> Iterator[tuple[str, int, bytes]]:
    off, n = 0, len(batch)
    while off < n:
        if off + _REC.size > n:
            raise ValueError(f"record batch truncated at byte {off} of {n}")
        tl, dl, t_ns = _REC.unpack_from(batch, off)
        off += _REC.size
        if off + tl + dl > n:
            raise ValueError(f"record batch truncated at byte {off} of {n}")
        topic = batch[off:off + tl].decode()
        off += tl
        yield topic, t_ns, batch[off:off + dl]
        off += dl
