"""``rig reproduce [FIGURE ...] --out DIR [--fast] [--retrain]``: the report's figures, made by the rig and checked.

For each figure of the seed report that has a result (figs. 3.10-3.11, 4.9-4.11, 4.15-4.24,
5.12-5.17 and the computation times of sec. 4.3.2) the rig runs what makes it (``rig up`` runs in
lockstep or real time, ``rig sweep``, an in-process simulation, or the shipped agents' artefacts),
draws it into ``DIR/figures/``, and judges it against what the report says: its number, or the shape
it describes as a stated, checkable criterion. One table, ``DIR/table.md`` and ``DIR/results.json``.

The modules: ``criteria`` (the shape criteria, on arrays), ``sources`` (what runs: runs, the sweep,
simulations, artefacts, training), ``context`` (a run read back), ``figures`` (the registry of rows),
``run`` (:func:`reproduce`: plan, run, check, draw, write).
"""
from .figures import FIGURE_IDS, ROWS, SOURCES, Row
from .run import EXIT_AGREE, EXIT_DISAGREE, EXIT_ERROR, ReproduceOptions, reproduce

__all__ = ["EXIT_AGREE", "EXIT_DISAGREE", "EXIT_ERROR", "FIGURE_IDS", "ROWS", "SOURCES", "ReproduceOptions", "Row",
           "reproduce"]
