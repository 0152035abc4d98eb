"""Classification: an object's kind from its box's footprint and height (rules, no learning).

The first rule that holds gives the kind, from the visible box (``length_m >= width_m``) and the
highest return above the ground (``top_m``):

1. ``top_m < min_height_m``, or ``width_m > vehicle_max_width_m``: "unknown" (kerb-high clutter,
   something wider than a road vehicle);
2. ``length_m > bicyclist_max_length_m`` or ``width_m > bicyclist_max_width_m``: "vehicle" (no
   pedestrian or bicyclist is that large);
3. ``length_m <= pedestrian_max_length_m``: "pedestrian";
4. ``top_m >= bicyclist_min_height_m``: "bicyclist" (a bicycle's rider is taller than a car);
5. else "vehicle" (a car's face seen alone, about as long as a bicycle).

:func:`size_priors` gives each kind's typical footprint (the box completion's prior,
``box_fit.complete_boxes``) and :func:`size_caps` the largest footprint a kind may have (the
tracker's limit on a track's size).

Known limits: a scan shows part of an object, and a partial box is smaller than the object: a
car whose corner alone is seen can be called a pedestrian or a bicyclist, a bicyclist seen from
behind (0.6 m wide) a pedestrian, and a car's rear face and a bicyclist's side have the same
footprint (about 1.8 m x thin), so only the height tells them apart, and the height is what the
16 channels sample: 2 deg between channels is 0.35 m at 10 m, so at most ranges the top return
is below the object's top and a bicyclist beyond about 16 m falls to "vehicle". :func:`ambiguous`
marks these boxes, and the tracker (``tracker.py``) settles them by the direction of motion: a
car's face moves across itself, a bicyclist's side along itself. Its vote over a track's history
smooths single scans; a standing bicyclist seen side-on from afar stays a "vehicle".
"""
from __future__ import annotations

import numpy as np

__all__ = ["KINDS", "classify", "ambiguous", "size_priors", "size_caps"]

KINDS = ("pedestrian", "bicyclist", "vehicle", "unknown")


def _rules(length_m, width_m, top_m, min_height_m, pedestrian_max_length_m, bicyclist_max_length_m,
           bicyclist_max_width_m, vehicle_max_width_m):
    length_m, width_m, top_m = (np.asarray(a, dtype=float) for a in (length_m, width_m, top_m))
    return [(top_m < min_height_m) | (width_m > vehicle_max_width_m),
            (length_m > bicyclist_max_length_m) | (width_m > bicyclist_max_width_m),
            length_m <= pedestrian_max_length_m], top_m


def classify(length_m, width_m, top_m, *, min_height_m: float, pedestrian_max_length_m: float,
             bicyclist_max_length_m: float, bicyclist_max_width_m: float, bicyclist_min_height_m: float,
             vehicle_max_width_m: float) -> np.ndarray:
    """The kind of each box (arrays of equal length; module docstring's rules), a str array."""
    rules, top_m = _rules(length_m, width_m, top_m, min_height_m, pedestrian_max_length_m,
                          bicyclist_max_length_m, bicyclist_max_width_m, vehicle_max_width_m)
    return np.select(rules + [top_m >= bicyclist_min_height_m], ["unknown", "vehicle", "pedestrian", "bicyclist"],
                     "vehicle")


def ambiguous(length_m, width_m, top_m, *, min_height_m: float, pedestrian_max_length_m: float,
              bicyclist_max_length_m: float, bicyclist_max_width_m: float, vehicle_max_width_m: float,
              **_) -> np.ndarray:
    """Per box, whether its footprint is a bicyclist's as much as a car's face (rules 4 and 5:
    only the height decided). The tracker settles these by the direction of motion."""
    rules, _ = _rules(length_m, width_m, top_m, min_height_m, pedestrian_max_length_m,
                      bicyclist_max_length_m, bicyclist_max_width_m, vehicle_max_width_m)
    return ~(rules[0] | rules[1] | rules[2])


def size_priors(kinds, priors_m: dict[str, tuple[float, float]]) -> tuple[np.ndarray, np.ndarray]:
    """Per box, the typical ``(length, width)`` of its kind from ``priors_m`` (0, 0 for a kind not in it)."""
    lw = np.array([priors_m.get(k, (0.0, 0.0)) for k in kinds], dtype=float).reshape(-1, 2)
    return lw[:, 0], lw[:, 1]


def size_caps(*, pedestrian_max_length_m: float, bicyclist_max_length_m: float, bicyclist_max_width_m: float,
              vehicle_max_length_m: float, vehicle_max_width_m: float) -> dict[str, tuple[float, float]]:
    """The largest ``(length, width)`` of each kind: the classification's own bounds."""
    vehicle = (vehicle_max_length_m, vehicle_max_width_m)
    return {"pedestrian": (pedestrian_max_length_m, pedestrian_max_length_m),
            "bicyclist": (bicyclist_max_length_m, bicyclist_max_width_m),
            "vehicle": vehicle, "unknown": vehicle}
