"""Visualisation (needs the `viz` extra, matplotlib, imported only when a plot is drawn)."""

from .sample_plots import BOX_EDGES, event_overlay, plot_bev, plot_image_overlay, project_box_edges

__all__ = ["BOX_EDGES", "event_overlay", "plot_bev", "plot_image_overlay", "project_box_edges"]
