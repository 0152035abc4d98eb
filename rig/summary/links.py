"""The summary's link counts: per message sent, received and dropped; bus load; per-link checks."""
from __future__ import annotations

from transport import udp_codec
from transport.can_codec import VehicleCanCodec
from transport.gnss_link import is_gnss_message
from transport.message_table import message_consumers
from transport.can_bus_timing import DEFAULT_BITRATE_BPS, can_frame_bit_bounds


def link_table(reports: dict) -> dict:
    """Per message: sent (by its sender), received (valid, by its receiver), dropped (the rest)."""
    sent: dict[str, int] = {}
    received: dict[str, int] = {}
    bad: dict[str, int] = {}
    for rep in reports.values():
        for msg, n in rep.get("sent", {}).items():
            sent[msg] = sent.get(msg, 0) + n
        for link in rep.get("links", {}).values():
            for msg, n in link.get("received", {}).items():
                received[msg] = received.get(msg, 0) + n
            for msg, n in link.get("dropped", {}).items():
                bad[msg] = bad.get(msg, 0) + n
    udp_names = {t.NAME for t in udp_codec.DATAGRAM_TYPES.values()}
    table: dict[str, dict] = {"can": {}, "udp": {}}
    for msg in sorted(set(sent) | set(received)):
        s, r = sent.get(msg, 0), received.get(msg, 0)
        kind = "udp" if msg in udp_names else "gnss" if is_gnss_message(msg) else "can"
        # more received than the rig sent: frames from another node (a stranger on the bus); counted
        # as such, so that no count goes negative
        table.setdefault(kind, {})[msg] = {"sent": s, "received": r, "dropped": max(0, s - r),
                                           "invalid": bad.get(msg, 0), "extra": max(0, r - s)}
    return table


def mark_unreceived(links: dict, running: set[str]) -> None:
    """Messages whose receiver is not a process of this run (VVE replay: the ECU's commands go on
    the bus for the real car) are counted as sent only."""
    consumers = message_consumers()
    for msgs in links.values():
        for msg, c in msgs.items():
            if running and consumers.get(msg) not in running:
                c.update(received=0, dropped=0, receiver=None)


def can_bus_load(can_links: dict, sim_s: float, bitrate_bps: int | None = None) -> dict | None:
    """Mean CAN bus load over the simulated time from the frames sent, as a range: without stuff
    bits and with worst-case stuffing (the payloads are not kept to count the real stuff bits)."""
    if sim_s <= 0 or not can_links:
        return None
    bitrate = bitrate_bps or DEFAULT_BITRATE_BPS
    db = VehicleCanCodec().database
    lo = hi = 0
    known = {m.name for m in db.messages}
    for name, c in can_links.items():
        if name not in known:   # not a frame of the DBC: nothing to count on the bus
            continue
        b_lo, b_hi = can_frame_bit_bounds(db.get_message_by_name(name).length)
        lo += c["sent"] * b_lo
        hi += c["sent"] * b_hi
    return {"bitrate_bps": bitrate, "load_min_pct": round(100.0 * lo / (sim_s * bitrate), 1),
            "load_max_pct": round(100.0 * hi / (sim_s * bitrate), 1)}


def _link_ends(reports: dict):
    """(process, link kind, link end report) of every process but the recorder, in name order."""
    for n, r in sorted(reports.items()):
        if n != "recorder":
            for kind, end in r.get("links", {}).items():
                yield n, kind, end


def link_checks(reports: dict, links: dict) -> dict:
    """Impairments, E2E states, saturated and foreign frames per link end, and the totals."""
    ends = list(_link_ends(reports))
    return {
        "impairment": {link: st for _n, _k, end in ends for link, st in end.get("impairment", {}).items()},
        "e2e": {f"{n}/{msg}": st for n, _k, end in ends for msg, st in sorted(end.get("e2e", {}).items())},
        "saturated": {f"{n}/{msg}": c for n, _k, end in ends for msg, c in end.get("saturated", {}).items()},
        "foreign": {f"{n}/{kind}": end.get("foreign", 0) for n, kind, end in ends},
        "totals": {kind: {k: sum(m[k] for m in msgs.values()) for k in ("sent", "received", "dropped")}
                   for kind, msgs in links.items()},
    }
