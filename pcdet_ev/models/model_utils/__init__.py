"""Building blocks shared by the heads (import the submodules directly)."""
