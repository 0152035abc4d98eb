"""The ECU runs its controllers and its trained policies in numpy: torch and gymnasium are for
training only (README, "Decision making"). A fresh interpreter imports the ECU process, builds
every controller of every slot, and runs both shipped decision agents once."""
from __future__ import annotations

import json
import subprocess
import sys

TRAINING_ONLY = ("torch", "gymnasium")

PROBE = r"""
import json, sys
import ecu.main
from ecu.controllers import REGISTRY, make_controller
from runtime.scenario import load_scenario
built = []
# every controller the ECU can be given, with the parameters of a scenario that uses it
params_of = {}
for name in ("highway3", "crosswalk_agent", "fig4_17_three_obstacles", "fars145"):
    sc = load_scenario(name)
    for slot in ("decision", "lateral", "longitudinal", "safety"):
        params_of[(slot, getattr(sc.ecu, slot))] = sc.ecu.params.get(slot)
for slot, names in REGISTRY.items():
    for name in names:
        ctl = make_controller(slot, name, params_of.get((slot, name)))
        built.append(f"{slot}:{name}")
        policy = getattr(ctl, "policy", None)
        if policy is not None:
            policy.act([0.0] * policy.obs_dim)
            built.append(f"{slot}:{name}:acted")
print(json.dumps({"built": built, "loaded": sorted(m for m in sys.modules if m.split(".")[0] in %r)}))
""" % (TRAINING_ONLY,)


def test_the_ecu_imports_neither_torch_nor_gymnasium():
    p = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert {"decision:ddqn_lane_change:acted", "decision:ddqn_crosswalk:acted", "safety:hocbf_qp",
            "safety:hoclf_hocbf_qp"} <= set(out["built"]), out["built"]
    assert out["loaded"] == [], f"the ECU imported {out['loaded']}"
