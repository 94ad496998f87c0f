"""Second-stage RoI heads (ROI_HEAD registry)."""
