"""``python -m drivers.opencr``: print the MWOR control table (docs/opencr_control_table.md)."""

from drivers.opencr.control_table import markdown_table

print(markdown_table(), end="")
