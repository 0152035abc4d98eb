"""``rig report RUN_DIR``: plots and one HTML page of a run, read back from its ``run.mcap``.

The report folder (default ``RUN_DIR/report/``) gets the PNGs (the seed thesis's figs. 4.16-4.21 and
5.12-5.13): ``trajectories.png`` (bird's-eye view with a zoom on the closest approach), ``speed.png``,
``steering.png``, ``acceleration.png``, ``distance.png`` (footprint distance to each VRU) and
``time_to_zone.png``, with ``time_to_zone_classes.png`` beside it (the report's TTZ classes,
figs. 5.13 and 5.15: each tick in the plane of the ego's and the VRU's TTZ, red / orange / blue when
both are below 2 / 4 / 6 s); a VVE replay run also ``vve_paths.png`` (fig. 5.16), ``vve_yaw.png`` (fig. 5.17)
and ``vve_reaction.png``. Besides them ``report.html`` (self-contained), ``report.json`` (the key
moments and figures, for scripts) and ``foxglove_layout.json`` (checked against the recording).

The modules: ``recording`` (run.mcap, read without seeking, so a recording cut short still reports),
``read_run`` (the run folder into arrays), ``trajectories``, ``time_series``, ``vru_metrics``,
``vve_run`` and ``vve_plots`` (the figures), ``foxglove``, ``key_moments``, ``tables`` and ``html_page``
(the page), ``compose`` (:func:`report`, the command).
"""
from .compose import main, report
from .foxglove import (DOCS_LAYOUT, DOCS_LAYOUT_VRU_IDS, check_layout, foxglove_layout, layout_message_paths,
                       layout_topics, split_message_path, write_docs_layout)
from .html_page import key_figures, render_html
from .read_run import (MAX_VRUS_PLOTTED, Actor, Moment, RunView, Track, VruCurves, computed_vru_curves,
                       conflict_zones, load_run)
from .recording import Recording, ReportError, Series, message_path_values, read_recording
from .time_series import plot_signals
from .trajectories import plot_trajectories
from .vru_metrics import plot_distance, plot_time_to_zone, plot_time_to_zone_classes
from .vve_plots import VVE_PNGS, plot_vve_paths, plot_vve_reaction, plot_vve_yaw
from .vve_run import FixTrack, VveView, load_vve, vve_figures

__all__ = ["DOCS_LAYOUT", "DOCS_LAYOUT_VRU_IDS", "MAX_VRUS_PLOTTED", "VVE_PNGS", "Actor", "FixTrack", "Moment",
           "Recording", "ReportError", "RunView", "Series", "Track", "VruCurves", "VveView", "check_layout",
           "computed_vru_curves", "conflict_zones", "foxglove_layout", "key_figures", "layout_message_paths",
           "layout_topics",
           "load_run", "load_vve", "main", "message_path_values", "plot_distance", "plot_signals",
           "plot_time_to_zone", "plot_time_to_zone_classes", "plot_trajectories", "plot_vve_paths",
           "plot_vve_reaction", "plot_vve_yaw",
           "read_recording", "render_html", "report", "split_message_path", "vve_figures", "write_docs_layout"]
