"""Who was on the CAN bus, and whether the actuation commands the plant acted on can be trusted.

The rig's loopback bus server knows its clients (``transport.socketcand_server``, its report
``RUN/canbus.json``): the run's own processes by their command line and ancestry, anyone else as a
stranger, with frames per CAN id. On SocketCAN, where any node may send and no server sees who,
the plant's E2E checks are the evidence. Either makes the run an error when the commands the
plant acted on were not (only) the ECU's:

* a stranger sent frames onto the rig's bus;
* the plant saw actuation frames fail their E2E check (ERROR: a bad CRC, forged or corrupted);
* the plant saw them repeated or out of sequence while no impairment on the ECU-to-plant link
  explains it (a replay).
"""
from __future__ import annotations

import json
from pathlib import Path

ACTUATION = ("SteeringCommand", "LongitudinalCommand")
MAX_NAMED = 5


def bus_members(run_dir: Path) -> dict | None:
    """The bus server's report, cut to what the summary says (None without a loopback bus)."""
    path = Path(run_dir) / "canbus.json"
    try:
        rep = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    clients = rep.get("clients") or []
    strangers = [{k: c.get(k) for k in ("name", "pid", "cmdline", "address", "frames_from", "frames_from_total",
                                          "frames_to", "errors_total", "connected_s")}
                 for c in rep.get("strangers") or []]
    return {"final": bool(rep.get("final")), "own": sorted({c.get("name") for c in clients if c.get("own")}),
            "strangers": strangers, "totals": rep.get("totals") or {},
            "scheduling": (rep.get("server") or {}).get("bus_thread_scheduling")}


def _frames(ids: dict | None) -> str:
    return ", ".join(f"0x{i} x{n}" for i, n in sorted((ids or {}).items()))


def actuation_problems(members: dict | None, e2e: dict, impairment: dict) -> list[str]:
    """What makes the plant's commands untrustworthy (see the module docstring), in words."""
    problems = []
    senders = [s for s in (members or {}).get("strangers", []) if (s.get("frames_from_total") or 0) > 0]
    for s in senders[:MAX_NAMED]:
        problems.append(f"a stranger on the CAN bus, {s['name']}, sent {s['frames_from_total']} frames "
                        f"({_frames(s.get('frames_from'))})")
    if len(senders) > MAX_NAMED:
        problems.append(f"and {len(senders) - MAX_NAMED} more strangers sent frames (all in summary.json)")
    impaired = any(link == "ecu-plant" for link in impairment)
    for msg in ACTUATION:
        counts = (e2e.get(f"plant/{msg}") or {}).get("counts") or {}
        if counts.get("ERROR"):
            problems.append(f"the plant received {counts['ERROR']} {msg} frames that failed their E2E check "
                            "(ERROR: corrupted or forged)")
        # a repeat cannot come from loss; a jump can, when the bus server itself dropped frames
        bus_dropped = ((members or {}).get("totals") or {}).get("frames_dropped", 0)
        odd = counts.get("REPEATED", 0) + (counts.get("WRONG_SEQUENCE", 0) if not bus_dropped else 0)
        if odd and not impaired:
            problems.append(f"the plant received {msg} frames repeated or out of sequence ({odd}) with no "
                            "impairment on the ECU-to-plant link (replayed or injected frames)")
    return problems
