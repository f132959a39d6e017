"""The raw creep CSV format: one row per sample.
"""

from __future__ import annotations

#: Columns of the raw creep CSV format (docs/models.md 3), in file order.
RAW_COLUMNS = ("time_s", "displacement_mm", "load_N", "specimen", "repeat")

