"""Pure, deterministic planning: no I/O, no clock, no randomness of its own (DESIGN.md 8)."""
