"""Implementations register themselves on import (see pcdet_ev.registry)."""
